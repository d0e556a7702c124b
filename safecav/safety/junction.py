"""Rows of crossing traffic at a junction, [G, B, A, J] blocks, and what they share with the
rows of its hidden (phantom) vehicles (`phantoms.py`).

- crossing, N rows per block: every known vehicle on a road perpendicular to the ego's,
  mapped onto the ego's path as a virtual vehicle at the conflict point of the two paths. Its
  role is the one whose barrier is larger now: enforcing the discrete CBF condition on the
  larger of the two keeps their maximum >= 0 invariant, i.e. the ego either yields or goes
  first, whichever it is currently consistent with; a fixed order (by distance) would leave
  dead zones where neither barrier holds. A vehicle's row applies in the block of its role.
  Yielding (front role) is the paper's h_f against the virtual vehicle. Going first (rear
  role) is, by default (`crossing_rear="clear"`), a clearing condition: the ego, keeping at
  least its backup acceleration, leaves the other's path before the other, at full throttle
  and never braking, could reach it (`clearing_rows`). The paper's h_b = gap - D_l assumes
  the other brakes behind the ego, which a car running its red light never does: with it, a
  CAV let through first and then slowed in the conflict zone was hit (about one shielded
  random episode in a hundred at `intersection`).
- hidden (phantom) vehicles of the crossing lanes: see `phantoms.py`.

Clearing rows (`clearing_rows`) fit the rear block's linear rows: the ego's one-step progress
v dt + kappa u dt^2 grows with u as its next speed does, so "the ego clears in time from its
next state" is equivalent to a least progress this step, which a rear row's gap barrier
expresses exactly (gap = h + D, the other standing, travel = that progress + h). Its paper
barrier then holds whenever its gap barrier does, so exits, fallback and export treat these
rows like any other.
"""

from __future__ import annotations

import torch

from safecav.safety.barriers import BIG, BarrierParams, Rows, barrier
from safecav.safety.context import (
    Setting,
    as_index,
    cross2,
    ego,
    from_packet,
    linked,
    predict,
    trusted,
    veh,
    worst_accels,
    worst_throttle,
)
from safecav.sim.features import MAP
from safecav.sim.vehicle import resistance


def ego_lateral_margin(obs, st: Setting) -> torch.Tensor:
    """How far the ego may still move sideways under each group's action, [G, B, A, 1] [m]."""
    target = ego(obs, "target_lane") + st.geometry.delta  # [G, B, A]
    return (target * st.road.lane_width - ego(obs, "d")).abs().unsqueeze(-1)


def split_roles(
    front: Rows, rear: Rows, v: torch.Tensor, p: BarrierParams, h_rear: torch.Tensor | None = None
) -> tuple[Rows, Rows]:
    """Keep each row in the block of the candidate role with the larger barrier now (the rear
    role's barrier `h_rear` [m], or its paper barrier)."""
    if h_rear is None:
        h_rear = barrier(rear, v, rear.v_other, rear.gap, p)
    take_front = barrier(front, v, front.v_other, front.gap, p) >= h_rear
    take = take_front.to(front.gap.dtype)
    front.pen = front.pen + BIG * (1.0 - take)
    rear.pen = rear.pen + BIG * take
    return front, rear


def conflict_distances(
    rel: torch.Tensor, dir_e: torch.Tensor, dir_o: torch.Tensor, crossing: torch.Tensor
):
    """Distances of ego and other to the crossing point of their paths [m] (`rel` = other - ego)."""
    den = cross2(dir_e, dir_o)
    den = torch.where(crossing, den, torch.ones_like(den))
    return cross2(rel, dir_o) / den, cross2(rel, dir_e) / den


def _arrival(dist: torch.Tensor, v: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Earliest time [s] to cover `dist` [m] (none: 0) from speed `v` [m/s] at a constant
    acceleration `a` [m/s^2] >= 0 (never later than a car whose acceleration stays below)."""
    d = dist.clamp(min=0.0)
    return 2.0 * d / (v + torch.sqrt(v * v + (2.0 * a) * d) + 1e-9)


def clearing_rows(
    remaining: torch.Tensor,
    reach_now: torch.Tensor,
    reach_next: torch.Tensor,
    v_other: torch.Tensor,
    v_other_next: torch.Tensor,
    pen: torch.Tensor,
    obs,
    st: Setting,
    phantom: float = 0.0,
    received: torch.Tensor | bool = False,
) -> tuple[Rows, torch.Tensor]:
    """Rear rows of "the ego goes first": the ego, from its state after this step and keeping
    at least its backup acceleration a_e (`Setting.clear_accel`), leaves the other's path
    before the other, from its worst state after the step at full throttle and never
    braking (with no speed limit), could reach it. Returns the rows and their barrier now,
    h [m]: how much further than `remaining` the ego gets under the backup before the other's
    earliest arrival.

    `remaining` [m]: ego path left until its rear has left the other's path; `reach_now`,
    `reach_next` [m]: how far the other's front is from the ego's path now and after its worst
    step; `v_other`, `v_other_next` [m/s]: its speed then; `received`: known from a packet
    (its acceleration bound is then `reach`'s, see `worst_throttle`). Broadcast to
    [G, B, A, J].

    The ego travels v dt + kappa u dt^2 in a step of the simulator (Euler sub-steps), so over
    a time t at a constant a_e it covers v t + a_e (t^2 / 2 - (1/2 - kappa) dt t). Holding
    the backup keeps the row: the other's earliest arrival comes at most one step nearer per
    step, and the ego's lead under a_e only grows with a stronger control.
    """
    p = st.params
    assert st.clear_accel is not None
    v = ego(obs, "speed").unsqueeze(-1).unsqueeze(0)  # [1, B, A, 1]
    a_e = st.clear_accel[as_index(ego(obs, "road"))].unsqueeze(-1).unsqueeze(0)
    euler = (0.5 - p.kappa) * p.dt

    def lead(t: torch.Tensor) -> torch.Tensor:  # what the backup adds to v t by time t [m]
        return a_e * (0.5 * t * t - euler * t).clamp(min=0.0)

    # Full throttle only weakens as a car speeds up, so its value at a speed bounds the
    # acceleration from then on (as does `reach`'s constant bound).
    a_now = worst_throttle(st, v_other, received).clamp(min=0.0)
    a_next = worst_throttle(st, v_other_next, received).clamp(min=0.0)
    t_now = _arrival(reach_now, v_other, a_now)
    t_next = _arrival(reach_next, v_other_next, a_next)
    h = v * t_now + lead(t_now) - remaining
    # Least progress this step: with u from progress = v dt + kappa u dt^2, the next speed is
    # v + (progress - v dt) / (kappa dt); solving progress + v_next t_next + lead(t_next) =
    # remaining for the progress gives:
    k = p.kappa
    need = (k * (remaining - lead(t_next) - v * t_next) + v * t_next) / (k + t_next / p.dt)
    zero = torch.zeros_like(h)
    rows = Rows(
        pen=pen,
        front=torch.zeros_like(pen, dtype=torch.bool),
        gap=h + p.buffer,
        half=zero,
        v_other=zero,
        v_next=zero,
        travel=need + h,
        gdt=1.0,
        phantom=phantom,
    )
    return rows, h


def crossing_rows(obs, st: Setting) -> tuple[Rows, Rows]:
    """One row per known vehicle on a crossing road (virtual vehicles), [G, B, A, N] blocks."""
    road, vp, p = st.road, st.vehicle, st.params
    known = obs["known"]
    road_e = as_index(ego(obs, "road"))
    alive = ego(obs, "alive") > 0.5
    # Rows of unknown vehicles hold no information (zeros); index with a valid road anyway.
    road_o = torch.where(known, as_index(veh(obs, "road")), 0).clamp(0, road.num_roads - 1)
    dir_e = road.direction[road_e].unsqueeze(2)  # [B, A, 1, 2]
    dir_o = road.direction[road_o]  # [B, A, N, 2]
    crossing = known & ((dir_e * dir_o).sum(-1).abs() < 0.5) & alive.unsqueeze(-1)
    pos_e = torch.stack([ego(obs, "x"), ego(obs, "y")], -1).unsqueeze(2)
    pos_o = torch.stack([veh(obs, "x"), veh(obs, "y")], -1)
    dist_e, dist_o = conflict_distances(pos_o - pos_e, dir_e, dir_o, crossing)
    # As the vehicle the ego follows through the conflict, the other is at its rearmost and
    # slowest; as the one that must not reach the ego, at its foremost and fastest (the same
    # without a V2X channel).
    tr = trusted(obs, st)
    s_o = veh(obs, "s")
    dist_of, dist_or = dist_o + (s_o - tr.s_front), dist_o - (tr.s_rear - s_o)
    len_o, wid_o = veh(obs, "length"), veh(obs, "width")
    # The other's remaining sideways motion shifts the conflict point along the ego's path.
    m_o = (road.lane_offset(as_index(veh(obs, "target_lane"))) - veh(obs, "d")).abs() + tr.lateral
    if st.trust_red_stop:
        crossing = crossing & ~waiting_at_red(obs, st, tr.own)
    m_e = ego_lateral_margin(obs, st)  # [G, B, A, 1]

    def exp(x: torch.Tensor) -> torch.Tensor:  # [B, A, N] -> [1, B, A, N]
        return x.unsqueeze(0)

    passed_o = exp(dist_of) < -(exp(0.5 * len_o) + 0.5 * vp.width + m_e)
    passed_e = exp(dist_e) < -(0.5 * vp.length + exp(0.5 * wid_o + m_o))
    pen = BIG * (~(exp(crossing) & ~passed_o & ~passed_e)).to(dist_e.dtype)
    # Bodies cross at right angles: each needs its half length plus the other's half width.
    half = exp(0.5 * (len_o + wid_o) + m_o) + 0.5 * (vp.length + vp.width) + m_e
    a_front, a_rear = worst_accels(obs, st, tr.v_front, tr.v_rear)
    tr_f, vn_f = predict(tr.v_front, a_front, p.dt, st.substeps)
    tr_r, vn_r = predict(tr.v_rear, a_rear, p.dt, st.substeps)
    ones = torch.ones_like(pen, dtype=torch.bool)
    common = dict(half=half, gdt=st.gamma_dt)
    front = Rows(
        pen=pen,
        front=ones,
        gap=exp(dist_e - dist_of),
        v_other=exp(tr.v_front),
        v_next=exp(vn_f),
        travel=exp(tr_f),
        **common,
    )
    rear = Rows(
        pen=pen,
        front=~ones,
        gap=-exp(dist_e - dist_or),
        v_other=exp(tr.v_rear),
        v_next=exp(vn_r),
        travel=exp(tr_r),
        **common,
    )
    v = ego(obs, "speed").unsqueeze(-1).unsqueeze(0)
    respond = st.cav_protocol == "responsibility" and st.channel is None
    if st.crossing_rear == "brake":
        front, rear = split_roles(front, rear, v, p)
        if respond:
            rear.pen = rear.pen + BIG * (exp(linked(obs, st)) & _keeping(st))
        return front, rear
    # Yielding to a vehicle that may never brake: follow it through the conflict (the paper's
    # row) or stop before its path, whichever holds better now. Going first: the ego's rear
    # leaves the other's lane strip (its half width and sideways motion) before the other's
    # front, at its foremost and fastest, reaches the ego's (with the buffer D).
    stand = Rows(
        pen=pen,
        front=ones,
        gap=exp(dist_e),
        half=exp(0.5 * wid_o + m_o) + 0.5 * vp.length,
        v_other=torch.zeros_like(pen),
        v_next=torch.zeros_like(pen),
        travel=torch.zeros_like(pen),
        gdt=st.gamma_dt,
    )
    follow_better = barrier(front, v, front.v_other, front.gap, p) >= barrier(
        stand, v, stand.v_other, stand.gap, p
    )
    yield_row = _choose(follow_better, front, stand)
    remaining = exp(dist_e + 0.5 * wid_o + m_o) + 0.5 * vp.length
    reach = exp(dist_or - 0.5 * len_o) - (0.5 * vp.width + p.buffer) - m_e
    received = from_packet(obs, st)  # [B, A, N] or False, broadcasts over the groups
    clear, h_clear = clearing_rows(
        remaining,
        reach,
        reach - exp(tr_r),
        exp(tr.v_rear),
        exp(vn_r),
        pen,
        obs,
        st,
        received=received,
    )
    # Do not block the box: go first only with room to clear beyond the crossing, even if the
    # vehicle ahead stops.
    h_clear = torch.where(remaining > exp(exit_room(obs, st)).unsqueeze(-1), -BIG, h_clear)
    yield_row, clear = split_roles(yield_row, clear, v, p, h_clear)
    if not respond:
        return yield_row, clear
    # Both sides of a V2V link pick their roles by the same barriers of the same shared states
    # (the paper's pair, whose h_f of one is the other's h_b), so a linked vehicle that yields
    # to the ego checks it as its front vehicle, and will brake: the ego keeps the paper's
    # roles with it and drops its rear row while keeping its lane (a lane change moves the
    # conflict point further than the other's rows allow for).
    front, rear = split_roles(front, rear, v, p)
    rear.pen = rear.pen + BIG * _keeping(st)
    link = exp(linked(obs, st))
    return _choose(link, front, yield_row), _choose(link, rear, clear)


def waiting_at_red(obs, st: Setting, own: torch.Tensor | bool) -> torch.Tensor:
    """Unconnected vehicles the ego's own sensors see (`own`) standing before their stop line
    at a red signal, which `trust_red_stop` trusts to stay, [B, A, N] bool."""
    road = st.road
    road_o = torch.where(obs["known"], as_index(veh(obs, "road")), 0).clamp(0, road.num_roads - 1)
    node = st.geometry.first_node[road_o]
    green = obs["map"][..., MAP["signal_green"]].gather(2, node) > 0.5
    before = veh(obs, "s") + 0.5 * veh(obs, "length") <= road.stop_line_s[road_o] + 0.5
    unconnected = veh(obs, "accel_known") < 0.5
    standing = veh(obs, "speed") <= st.stopped_speed
    return obs["known"] & unconnected & standing & before & ~green & own


def exit_room(obs, st: Setting) -> torch.Tensor:
    """How far along its road each ego can still drive whatever the vehicle ahead of it does,
    [B, A] [m] (inf: none known): to the bumper gap `buffer` behind the nearest known vehicle
    ahead in the ego's lane (or its target lane) where it would stand after its firmest
    brake. That stop is its worst case, so the room only grows as the vehicle drives on: a
    commitment to go first at a crossing that fits in it stays kept (the rule "do not block
    the box"; without it a car in front that brakes leaves a car that went first in the
    other's path)."""
    vp = st.vehicle
    tr = trusted(obs, st)
    lane_e, tgt_e = ego(obs, "lane"), ego(obs, "target_lane")
    lane_o, tgt_o = veh(obs, "lane"), veh(obs, "target_lane")

    def meets(x: torch.Tensor) -> torch.Tensor:
        return (x == lane_e.unsqueeze(-1)) | (x == tgt_e.unsqueeze(-1))

    same = obs["known"] & (veh(obs, "road") == ego(obs, "road").unsqueeze(-1))
    ahead = same & (tr.s_front > ego(obs, "s").unsqueeze(-1)) & (meets(lane_o) | meets(tgt_o))
    v = tr.v_front
    brake = vp.max_brake_decel + resistance(vp, v)  # firmest, so the shortest stop
    stop = tr.s_front + v * v / (2.0 * brake) - 0.5 * (veh(obs, "length") + vp.length)
    room = stop - st.params.buffer - ego(obs, "s").unsqueeze(-1)
    return torch.where(ahead, room, torch.inf).amin(-1).clamp(min=0.0)


def _keeping(st: Setting) -> torch.Tensor:
    """The keep-lane group, [G, 1, 1, 1] bool."""
    return (st.geometry.delta == 0).unsqueeze(-1)


def _choose(mask: torch.Tensor, a: Rows, b: Rows) -> Rows:
    """Row by row `a` where `mask`, else `b` (fields broadcast)."""
    out = {}
    for k, x in a.__dict__.items():
        y = getattr(b, k)
        if not isinstance(x, torch.Tensor) and not isinstance(y, torch.Tensor) and x == y:
            out[k] = x
        else:
            out[k] = torch.where(mask, torch.as_tensor(x), torch.as_tensor(y))
    return Rows(**out)

"""Rows of crossing traffic and hidden (phantom) vehicles at a junction, [G, B, A, J] blocks.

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
- phantoms, M rows per block: for every crossing approach lane, a vehicle at the nearest point
  of the lane the ego cannot see (sensor range, buildings; with communication also the roadside
  radar; other vehicles hide what lies behind them), moving at the fastest speed a vehicle can
  have there (`phantom_speed`). Against a hidden vehicle the ego must either be able to stop
  before the crossing (front role: a standing obstacle at the conflict point) or go first
  (rear role): by default so far ahead of it that it could brake behind the ego (the paper's
  h_b; a hidden car is assumed to be one that brakes for the CAV once it sees it), or, with
  `phantom_rear="clear"`, clearing its path as against a known car. A phantom is placed afresh
  at the edge of what is seen every step, so its rear row asks only h(x_{t+1}) >= 0
  (gamma dt = 1).

Clearing rows (`clearing_rows`) fit the rear block's linear rows: the ego's one-step progress
v dt + kappa u dt^2 grows with u as its next speed does, so "the ego clears in time from its
next state" is equivalent to a least progress this step, which a rear row's gap barrier
expresses exactly (gap = h + D, the other standing, travel = that progress + h). Its paper
barrier then holds whenever its gap barrier does, so exits, fallback and export treat these
rows like any other.
"""

from __future__ import annotations

from typing import NamedTuple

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
from safecav.sim.observation import MAP
from safecav.sim.sensing import _segment_hits_boxes
from safecav.sim.vehicle import powertrain_accel, resistance


def _ego_lateral_margin(obs, st: Setting) -> torch.Tensor:
    """How far the ego may still move sideways under each group's action, [G, B, A, 1] [m]."""
    target = ego(obs, "target_lane") + st.geometry.delta  # [G, B, A]
    return (target * st.road.lane_width - ego(obs, "d")).abs().unsqueeze(-1)


def _split_roles(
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


def _conflict(rel: torch.Tensor, dir_e: torch.Tensor, dir_o: torch.Tensor, crossing: torch.Tensor):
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
    dist_e, dist_o = _conflict(pos_o - pos_e, dir_e, dir_o, crossing)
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
    m_e = _ego_lateral_margin(obs, st)  # [G, B, A, 1]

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
        front, rear = _split_roles(front, rear, v, p)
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
    yield_row, clear = _split_roles(yield_row, clear, v, p, h_clear)
    if not respond:
        return yield_row, clear
    # Both sides of a V2V link pick their roles by the same barriers of the same shared states
    # (the paper's pair, whose h_f of one is the other's h_b), so a linked vehicle that yields
    # to the ego checks it as its front vehicle, and will brake: the ego keeps the paper's
    # roles with it and drops its rear row while keeping its lane (a lane change moves the
    # conflict point further than the other's rows allow for).
    front, rear = _split_roles(front, rear, v, p)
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


def radar_edge_now(obs, st: Setting) -> tuple[torch.Tensor, torch.Tensor]:
    """How far from its junction entry the radar's newest packet still vouches for each lane
    being empty, [B, A, M] [m] (below 0: not at all; see `RadarView`), and how fast the
    vehicle that may have come that far since drives, [B, A, M] [m/s]."""
    view = st.radar_view
    assert view is not None and st.channel is not None
    steps = torch.round(obs["radar_age"] / st.channel.dt).long()  # [B, A]
    known = steps < view.edge.shape[0]
    k = steps.clamp(max=view.edge.shape[0] - 1)
    edge = torch.where(known.unsqueeze(-1), view.edge.to(obs["radar_age"].dtype)[k], -torch.inf)
    return edge, view.speed.to(edge.dtype)[k]


def _coverage(obs, st: Setting, lanes: torch.Tensor) -> torch.Tensor:
    """Which phantom sample points the ego can see, [B, A, M, P] bool (only `lanes` [B, A, M]).

    Own sensors: in range, and neither a building nor a known vehicle on the sight line (the
    sensors' own occlusion model: a vehicle hides what lies behind it within
    `occluder_radius_factor` of its width of its centre); with communication also the radar's
    disc when the ego is within radio range of it. Relayed detections are left out: fewer
    covered points put the phantoms nearer, which is safe. Occluders are widened for the
    unknown vehicles they may hide (below). The sight-line tests run only where they decide
    the answer (in range, outside the radar).
    """
    road, geo = st.road, st.geometry
    pos_e = torch.stack([ego(obs, "x"), ego(obs, "y")], -1)  # [B, A, 2]
    pts = geo.points.to(pos_e.dtype)  # [M, P, 2]
    rel = pts - pos_e.unsqueeze(2).unsqueeze(2)  # [B, A, M, P, 2]
    seen = ((rel * rel).sum(-1) <= st.sensor_range**2) & lanes.unsqueeze(-1) & geo.point_ok
    radar_seen = torch.zeros_like(seen)
    if st.comm and road.radar_position is not None and st.channel is None:
        radar = torch.tensor(road.radar_position, dtype=pos_e.dtype, device=pos_e.device)
        in_disc = ((pts - radar) ** 2).sum(-1) <= road.radar_range**2  # [M, P]
        served = ((pos_e - radar) ** 2).sum(-1) <= st.comm_range**2  # [B, A]
        radar_seen = in_disc & served.unsqueeze(-1).unsqueeze(-1)
    elif st.radar_view is not None:
        edge, _ = radar_edge_now(obs, st)
        radar_seen = geo.radar_inside & (geo.point_t <= edge.unsqueeze(-1))
    has_buildings = road.buildings is not None and road.buildings.numel() > 0
    if not (has_buildings or st.vehicle_occlusion):
        return seen | radar_seen
    ib, ia, im, ip = (seen & ~radar_seen).nonzero(as_tuple=True)
    p0, p1 = pos_e[ib, ia], pts[im, ip]  # [Q, 2]
    blocked = torch.zeros(ib.shape, dtype=torch.bool, device=pos_e.device)
    # An unknown vehicle can hide a point too. It is unknown because a building or another
    # vehicle hides it, and a sight line that passes within its radius of it passes within
    # that radius of what hides it (the lines from the ego only converge towards it): widen
    # every occluder by the largest vehicle's radius.
    margin = st.occluder_radius_factor * st.vehicle.width if st.vehicle_occlusion else 0.0
    if has_buildings:
        grow = torch.tensor([-margin, -margin, margin, margin], dtype=pos_e.dtype)
        blocked = _segment_hits_boxes(p0, p1, road.buildings.to(pos_e.dtype) + grow)
    if st.vehicle_occlusion:
        # Occluder k hides the point when its projection on the sight line falls strictly
        # between ego and point and it passes within its radius of the line (as in sensing).
        occ = torch.stack([veh(obs, "x"), veh(obs, "y")], -1)[ib, ia] - p0.unsqueeze(1)
        line = (p1 - p0).unsqueeze(1)  # [Q, 1, 2]
        len2 = (line * line).sum(-1)
        dot = (occ * line).sum(-1)  # [Q, N]
        cross = cross2(occ, line)
        radius = st.occluder_radius_factor * veh(obs, "width")[ib, ia] + margin
        hides = obs["known"][ib, ia] & (dot > 0) & (dot < len2)
        hides = hides & (cross * cross < radius * radius * len2)
        blocked = blocked | hides.any(-1)
    seen = seen.index_put((ib, ia, im, ip), ~blocked)
    return seen | radar_seen


NO_MEMORY = -1.0e6
"""`SightMemory.edge` of a lane about which nothing is remembered [m]."""


class SightMemory(NamedTuple):
    """What each agent remembers of every junction lane from its last step, [B, A, M] each:
    no vehicle it does not know now can be nearer the junction than `edge` (the distance of a
    vehicle's centre from the lane's junction entry, outwards [m]; `NO_MEMORY`: nothing
    remembered), and none beyond it drives faster than `speed` [m/s]."""

    edge: torch.Tensor
    speed: torch.Tensor


def empty_sight(batch: int, agents: int, lanes: int, device) -> SightMemory:
    """The memory at the start of an episode: nothing remembered."""
    edge = torch.full((batch, agents, lanes), NO_MEMORY, device=device)
    return SightMemory(edge=edge, speed=torch.zeros_like(edge))


def phantom_motion(vp, v: torch.Tensor, dt: float, substeps: int):
    """One step of an assumed hidden vehicle at speed `v` [m/s]: full throttle, never slower
    (as `RadarView` follows the radar's edge); its travel [m] and next speed [m/s]. The rows
    predict the phantom with it and the sight memory moves it with it, so that a lane that
    stays hidden brings its phantom exactly where its row assumed."""
    accel = powertrain_accel(vp, v, torch.ones_like(v), torch.zeros_like(v)).clamp(min=0.0)
    return predict(v, accel, dt, substeps)


class Phantoms(NamedTuple):
    """The nearest vehicle the ego might not see on every lane, [B, A, M] (see `phantoms`)."""

    pos: torch.Tensor  # [B, A, M, 2] where it stands [m]
    speed: torch.Tensor  # [B, A, M] how fast it may drive [m/s]
    has: torch.Tensor  # bool, a crossing approach lane with a part the ego cannot see
    by_radar: torch.Tensor  # bool, it stands at the retreating edge of the radar's last view
    crossing: torch.Tensor  # bool, the lane crosses the ego's road (and the ego is alive)
    t: torch.Tensor  # [B, A, M] its distance from the lane's junction entry, outwards [m]
    blocked: torch.Tensor  # bool, a car trusted to wait at its red light stands between it and
    # the junction (`trust_red_stop`): the lane has no phantom
    memory: SightMemory  # what to remember for the next step


class SightPhantoms(NamedTuple):
    """The phantoms of sight alone, [B, A, M] (see `sight_phantoms`)."""

    t: torch.Tensor  # distance from the lane's junction entry, outwards [m]
    speed: torch.Tensor  # how fast it may drive [m/s]
    has: torch.Tensor  # bool, a crossing approach lane with a part the ego cannot see
    by_radar: torch.Tensor  # bool, it stands at the retreating edge of the radar's last view
    crossing: torch.Tensor  # bool, the lane crosses the ego's road (and the ego is alive)


def sight_phantoms(obs, st: Setting) -> SightPhantoms:
    """Where sight alone puts each lane's phantom: at the nearest point the ego cannot see
    (`_coverage`, points every `phantom_spacing` from the junction entry outwards), at the
    fastest speed a vehicle can have there, or at the retreating edge of the radar's last view
    (with a channel). A lane seen whole has none (`has`), and stands for nothing unknown up to
    the lane's start."""
    road, geo = st.road, st.geometry
    road_e = as_index(ego(obs, "road"))
    alive = ego(obs, "alive") > 0.5
    dir_e = road.direction[road_e].unsqueeze(2)  # [B, A, 1, 2]
    dir_m = road.direction[geo.lane_road].to(dir_e.dtype)  # [M, 2]
    crossing = ((dir_e * dir_m).sum(-1).abs() < 0.5) & alive.unsqueeze(-1)  # [B, A, M]
    hidden = ~_coverage(obs, st, crossing) & geo.point_ok  # [B, A, M, P]
    has = hidden.any(-1) & crossing
    first = hidden.to(torch.uint8).argmax(-1)  # nearest hidden point towards the junction
    lane_ids = torch.arange(geo.points.shape[0], device=first.device)
    point_t = geo.point_t.to(dir_e.dtype)
    t_ph = point_t[lane_ids, first]  # [B, A, M]
    speed_ph = geo.point_speed.to(dir_e.dtype)[lane_ids, first]  # [B, A, M]
    # A lane seen whole: nothing unknown up to its start (the memory remembers that much).
    count = geo.point_ok.sum(-1)  # [M]
    last = (count - 1).clamp(min=0)
    t_end = (count.to(t_ph.dtype) * geo.spacing).expand_as(t_ph)
    t_ph = torch.where(has, t_ph, t_end)
    speed_ph = torch.where(has, speed_ph, geo.point_speed.to(t_ph.dtype)[lane_ids, last])
    by_radar = torch.zeros_like(has)
    if st.radar_view is not None:
        # Where the point before the first hidden one is the radar's, the hidden part begins
        # at the radar's retreating edge: the phantom stands there, as fast as the vehicle
        # that may have come that far, so that a packet that does not come moves it exactly
        # as its row predicts (a grid point, or a point's own speed, would let it jump nearer).
        edge, speed = radar_edge_now(obs, st)  # [B, A, M]
        prev = (first - 1).clamp(min=0)
        by_radar = (first > 0) & geo.radar_inside[lane_ids, prev] & (edge >= t_ph - geo.spacing)
        by_radar = by_radar & has
        back = (t_ph - edge).clamp(0.0, geo.spacing)
        t_ph = torch.where(by_radar, t_ph - back, t_ph)
        speed_ph = torch.where(by_radar, speed, speed_ph)
    return SightPhantoms(t_ph, speed_ph, has, by_radar, crossing)


def phantoms(obs, st: Setting, memory: SightMemory | None = None) -> Phantoms:
    """Where each crossing approach lane's phantom stands, and how fast it may drive.

    From sight: the nearest point the ego cannot see (`_coverage`, points every
    `phantom_spacing` from the junction entry outwards), at the fastest speed a vehicle can
    have there. With `memory` (the last step's): what was seen empty stays empty but for its
    worst-case refill, the last phantom driven on one step (`phantom_motion`), so the phantom
    stands at the further of the two, a continuous frontier that never comes nearer than its
    row predicted; its speed is the lower of the two bounds where sight places it (both bound
    every vehicle beyond it). Known vehicles: no hidden vehicle overlaps one (the phantom stands
    behind a known car's body, never in it), and none passes a car trusted to wait at its red
    light (`trust_red_stop`), so a lane with such a car at or before the phantom has none: the
    assumptions that vehicles do not drive through each other, and that a car behind a waiting
    car stays behind it. The memory handed on is the phantom, but no further out than any
    known vehicle of the lane (at the fastest speed a vehicle can have there), so that a known
    vehicle that is hidden next step stays covered.
    """
    road, geo, vp, p = st.road, st.geometry, st.vehicle, st.params
    t_ph, speed_ph, has, by_radar, crossing = sight_phantoms(obs, st)
    lane_ids = torch.arange(geo.points.shape[0], device=t_ph.device)
    last = (geo.point_ok.sum(-1) - 1).clamp(min=0)  # [M]
    if memory is not None:
        remembered = memory.edge > 0.5 * NO_MEMORY
        travel, v_next = phantom_motion(vp, memory.speed, p.dt, st.substeps)
        t_kept = torch.where(remembered, memory.edge - travel, NO_MEMORY)
        kept = t_kept > t_ph
        bound = torch.where(remembered, torch.minimum(speed_ph, v_next), speed_ph)
        speed_ph = torch.where(kept, v_next, bound)
        t_ph = torch.where(kept, t_kept, t_ph)
    # Known vehicles of each lane [B, A, N, M]: centre distance from the entry, at the
    # vehicle's foremost (a stale one may have come nearer), and half length.
    tr = trusted(obs, st)
    road_o = torch.where(obs["known"], as_index(veh(obs, "road")), 0).clamp(0, road.num_roads - 1)
    t_o = (road.junction_entry_s[road_o] - tr.s_rear).unsqueeze(-1)
    d_o = veh(obs, "d").unsqueeze(-1)
    offset = road.lane_offset(geo.lane_index).to(d_o.dtype)  # [M]
    reach = 0.5 * (road.lane_width + veh(obs, "width")).unsqueeze(-1) + tr_lateral(tr)
    in_lane = obs["known"].unsqueeze(-1) & (road_o.unsqueeze(-1) == geo.lane_road)
    in_lane = in_lane & ((d_o - offset).abs() < reach)
    half = 0.5 * (veh(obs, "length").unsqueeze(-1) + vp.length)  # bodies touch within this
    # No hidden vehicle inside a known one: twice, for a queue of two.
    for _ in range(2):  # a fixed count, not a loop over vehicles
        inside = in_lane & ((t_o - t_ph.unsqueeze(2)).abs() < half)
        t_ph = torch.maximum(t_ph, torch.where(inside, t_o + half, -torch.inf).amax(2))
    blocked = torch.zeros_like(has)
    if st.trust_red_stop:
        waiting = waiting_at_red(obs, st, tr.own).unsqueeze(-1) & in_lane
        blocked = (waiting & (t_o - half <= t_ph.unsqueeze(2))).any(2) & has
    # The memory: no further out than a known vehicle of the lane, at the fastest speed a
    # vehicle can have there (it may be hidden next step).
    # (Vehicles already past the entry are in the junction box, which no phantom covers.)
    t_known = torch.where(in_lane & (t_o >= 0.0), t_o, torch.inf).amin(2)  # [B, A, M]
    capped = t_known < t_ph
    index = (torch.where(capped, t_known, 0.0) / geo.spacing).floor().long()
    index = torch.minimum(index, last)
    v_known = geo.point_speed.to(t_ph.dtype)[lane_ids, index]
    memory_next = SightMemory(
        edge=torch.where(capped, t_known, t_ph), speed=torch.where(capped, v_known, speed_ph)
    )
    outward = ((geo.points[:, 1] - geo.points[:, 0]) / geo.spacing).to(t_ph.dtype)  # [M, 2]
    pos_ph = geo.points[:, 0].to(t_ph.dtype) + t_ph.unsqueeze(-1) * outward
    has = has & ~blocked
    return Phantoms(pos_ph, speed_ph, has, by_radar, crossing, t_ph, blocked, memory_next)


def tr_lateral(tr) -> torch.Tensor | float:
    """How far a known vehicle's lateral offset may be from the one reported [m], [B, A, N, 1]
    (or a number)."""
    lateral = tr.lateral
    return lateral.unsqueeze(-1) if isinstance(lateral, torch.Tensor) else lateral


def phantom_rows(
    obs, st: Setting, memory: SightMemory | None = None
) -> tuple[Rows, Rows, SightMemory]:
    """One row per crossing approach lane for the nearest vehicle the ego might not see, and
    the sight memory for the next step (`phantoms`)."""
    road, vp, p, geo = st.road, st.vehicle, st.params, st.geometry
    ph = phantoms(obs, st, memory)
    pos_ph, speed_ph, has, crossing = ph.pos, ph.speed, ph.has, ph.crossing
    dir_e = road.direction[as_index(ego(obs, "road"))].unsqueeze(2)  # [B, A, 1, 2]
    dir_m = road.direction[geo.lane_road].to(dir_e.dtype)  # [M, 2]
    pos_e = torch.stack([ego(obs, "x"), ego(obs, "y")], -1).unsqueeze(2)
    dist_e, dist_o = _conflict(pos_ph - pos_e, dir_e, dir_m, crossing)
    m_e = _ego_lateral_margin(obs, st)  # [G, B, A, 1]

    def exp(x: torch.Tensor) -> torch.Tensor:  # [B, A, M] -> [1, B, A, M]
        return x.unsqueeze(0)

    passed_e = exp(dist_e) < -0.5 * (vp.length + vp.width)
    valid = exp(has) & ~passed_e
    zero = torch.zeros(valid.shape, dtype=dir_e.dtype, device=dir_e.device)
    pen = BIG * (~valid).to(zero.dtype)
    ones = torch.ones_like(valid)
    # Front role: a hidden vehicle may stand anywhere across the ego's path; stop before it.
    stand = Rows(
        pen=pen,
        front=ones,
        gap=exp(dist_e),
        half=zero + 0.5 * (vp.length + vp.width),
        v_other=zero,
        v_next=zero,
        travel=zero,
        gdt=zero + st.gamma_dt,
        phantom=zero + 1.0,
    )
    v_ph = zero + exp(speed_ph)
    travel, v_next = phantom_motion(vp, v_ph, p.dt, st.substeps)
    ahead = Rows(
        pen=pen,
        front=~ones,
        gap=exp(dist_o - dist_e),
        half=zero + vp.length + vp.width + m_e,
        v_other=v_ph,
        v_next=v_next,
        travel=travel,
        gdt=zero + 1.0,
        phantom=zero + 1.0,
    )
    v = ego(obs, "speed").unsqueeze(-1).unsqueeze(0)
    if st.phantom_rear != "clear":
        return (*_split_roles(stand, ahead, v, p), ph.memory)
    # A hidden vehicle is as long and wide as the ego's model of a vehicle.
    remaining = exp(dist_e) + 0.5 * (vp.length + vp.width)
    reach = exp(dist_o) - (0.5 * (vp.length + vp.width) + p.buffer) - m_e
    ahead, h_rear = clearing_rows(remaining, reach, reach - travel, v_ph, v_next, pen, obs, st, 1.0)
    h_rear = torch.where(remaining > exp(exit_room(obs, st)).unsqueeze(-1), -BIG, h_rear)
    return (*_split_roles(stand, ahead, v, p, h_rear), ph.memory)

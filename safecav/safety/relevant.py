"""The relevant vehicles of each action, as barrier rows, from the agent's observation only.

Rows are built per lane-change group g (0: keep lane, 1: change left, 2: change right; every
action shares its group's rows), as a front block (rows that bound u from above) and a rear
block (from below) of J rows each, laid out [G, B, A, J]: the group first, because broadcasting
over a leading dimension is cheap on a CPU. J = N, plus N + M at a junction (`junction.py`):

- same road, N rows per block: every known vehicle on the ego's road, in the front block when
  ahead of the ego and in the rear block when behind, checked by a group if it occupies one of
  the group's lanes. A vehicle occupies its lane, its target lane when known (V2V) and every
  lane its body reaches `drift_offset` into over its lateral sweep in the next `drift_time`
  (seen without V2V too). Keeping the lane (also brake, throttle): the ego's lanes (its lane,
  its target lane, and any lane its body comes within `drift_offset` of). A lane change to T:
  also T and the far lane beyond T (the paper's vehicles that may enter T; `far_lane`); the
  vehicles this adds are `fresh`: they must be safe after the step, not just approached at the
  CBF's rate. This is a superset of the paper's nearest neighbours (a nearer car that is only
  partly in a lane does not hide the ones behind it), and unlike the paper a lane change also
  checks the rear of the lane it leaves, which the car occupies until the change is over.
- crossing traffic and hidden vehicles at a junction: see `junction.py`.

Accelerations are worst cases: a front vehicle brakes fully, a rear vehicle accelerates fully,
both through the powertrain at its speed (at speed, full brake decelerates a little more than
`max_decel` because of drag). Connected vehicles decide at the same moment as the ego, so what
they shared in the last step says nothing certain about this one (`cav_protocol`): by default
a connected vehicle in front may make its emergency stop, and one behind in the ego's lanes
keeps the pair's barrier itself (its own shield checks the ego as its front vehicle, at full
brake, in every action), so the ego drops that rear row; a lane change that brings a connected
vehicle in keeps its row at full throttle, because that vehicle does not know of the change
yet. Unconnected crossing vehicles that stand before their stop line at a red signal are
trusted to stay with `trust_red_stop`.
"""

from __future__ import annotations

import dataclasses

import torch

from safecav.safety.barriers import BIG, Rows
from safecav.safety.context import (
    GROUP_DELTAS,
    Geometry,
    Setting,
    as_index,
    ego,
    flag,
    from_packet,
    full_brake,
    full_throttle,
    linked,
    predict,
    trusted,
    veh,
    worst_brake,
    worst_throttle,
)
from safecav.safety.hidden import hidden_rear_rows
from safecav.safety.junction import crossing_rows
from safecav.safety.phantoms import SightMemory, phantom_rows
from safecav.safety.pullout import pull_out_rows
from safecav.sim.sensing import SOURCE_OWN

__all__ = ["GROUP_DELTAS", "Geometry", "Setting", "all_rows", "follower_keeps", "same_road_rows"]


def _lane_span(
    d: torch.Tensor,
    d_next: torch.Tensor,
    rel_heading: torch.Tensor,
    length: torch.Tensor | float,
    width: torch.Tensor | float,
    margin: float,
    lane_width: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """First and last lane (float indices) a body reaches into over its lateral sweep from
    offset `d` to `d_next`, by at least -`margin` (margin > 0 widens, < 0 narrows) [m].

    The half lateral extent of a box turned by psi is (L |sin psi| + W |cos psi|) / 2, bounded
    here by (L |psi| + W) / 2 (never smaller, and two transcendental ops fewer).
    """
    reach = 0.5 * (length * rel_heading.abs() + width) + margin
    lo = torch.floor((torch.minimum(d, d_next) - reach) * (1.0 / lane_width) + 0.5)
    hi = torch.floor((torch.maximum(d, d_next) + reach) * (1.0 / lane_width) + 0.5)
    return lo, hi


def _occupied(lane, target, d, d_next, rel_heading, length, width, margin, lane_width):
    """First and last lane a vehicle occupies: from its lane to its target lane, and every lane
    its body reaches by `margin` over its sweep from `d` to `d_next` (see `_lane_span`)."""
    lo, hi = _lane_span(d, d_next, rel_heading, length, width, margin, lane_width)
    return (
        torch.minimum(torch.minimum(lane, target), lo),
        torch.maximum(torch.maximum(lane, target), hi),
    )


def _drift(d, lane, speed, rel_heading, st: Setting):
    """Lateral offset after the `drift_time` sweep [m]. Only a car moving away from its lane
    centre sweeps further out; one heading back (after a lane change) stays where it is."""
    step = st.drift_time * speed * rel_heading.sin()
    away = ((d - lane * st.road.lane_width) * step >= 0).to(d.dtype)
    return d + away * step


def same_road_rows(obs, st: Setting) -> tuple[Rows, Rows]:
    """One row per known vehicle on the ego's road, [G, B, A, N] blocks (front: ahead of the
    ego, rear: behind), checked by the groups whose lanes the vehicle occupies."""
    road, vp, geo = st.road, st.vehicle, st.geometry
    known = obs["known"]
    w = road.lane_width
    # Road and lane indices are exact small integers stored as floats: compare them as floats.
    road_e, lane_e, tgt_e = ego(obs, "road"), ego(obs, "lane"), ego(obs, "target_lane")
    alive = ego(obs, "alive") > 0.5
    lane_o, tgt_o = veh(obs, "lane"), veh(obs, "target_lane")
    # Where each vehicle may be now: as a front vehicle its rearmost, as a rear vehicle its
    # foremost position (the same without a V2X channel).
    tr = trusted(obs, st)
    s_e = ego(obs, "s").unsqueeze(-1)
    ds_f, ds_r = tr.s_front - s_e, tr.s_rear - s_e
    same = known & (veh(obs, "road") == road_e.unsqueeze(-1)) & alive.unsqueeze(-1)
    psi_road = road.heading[as_index(road_e)]
    # Lanes the other vehicles occupy: from the lane to the known target lane, and every lane
    # the body reaches into over its lateral sweep in the next `drift_time` (so a lane change
    # shows without V2V too, while a car settling back to its lane centre does not). Any reach
    # counts: a corner 0.2 m over the line is hit by a car passing in that lane, and a CAV
    # behind checks the ego so exactly where the ego's rear rows expect it to (`follower_keeps`).
    d = veh(obs, "d")
    rel = veh(obs, "heading") - psi_road.unsqueeze(-1)
    d_next = _drift(d, lane_o, veh(obs, "speed"), rel, st)
    margin = tr.lateral  # a stale or noisy d may be off by `lateral`
    lo_occ, hi_occ = _occupied(
        lane_o, tgt_o, d, d_next, rel, veh(obs, "length"), veh(obs, "width"), margin, w
    )
    lo_occ, hi_occ = lo_occ.unsqueeze(0), hi_occ.unsqueeze(0)  # [1, B, A, N]
    # Lanes the ego occupies: its lane, its target lane and every lane its body comes within
    # `drift_offset` of (an unconnected follower goes by the lane of the centre only, so a
    # slow lane change must keep checking the lane it leaves).
    d_e = ego(obs, "d")
    rel_e = torch.atan2(ego(obs, "sin_heading"), ego(obs, "cos_heading")) - psi_road
    e_lo, e_hi = _occupied(lane_e, tgt_e, d_e, d_e, rel_e, vp.length, vp.width, st.drift_offset, w)
    e_lo, e_hi = e_lo.unsqueeze(0), e_hi.unsqueeze(0)  # [1, B, A]
    # Lanes each group checks, as intervals [G, B, A, 1]: keeping the lane, the ego's lanes; a
    # change to T also T and the far lane beyond it (unlike the paper, the rear of the lane
    # it leaves too: the car is in both lanes until the change is over).
    delta = geo.delta  # [G, 1, 1]
    target = tgt_e.unsqueeze(0) + delta
    far_end = target + delta * float(st.far_lane)
    g_lo = torch.minimum(e_lo, torch.minimum(target, far_end)).unsqueeze(-1)
    g_hi = torch.maximum(e_hi, torch.maximum(target, far_end)).unsqueeze(-1)
    # Behind the ego only the lanes its body reaches into count (no `drift_offset` margin): a
    # vehicle there can reach it only by driving into its lane, and the ego moves no nearer
    # to a lane it does not steer for.
    r_lo, r_hi = _occupied(lane_e, tgt_e, d_e, d_e, rel_e, vp.length, vp.width, 0.0, w)
    r_lo, r_hi = r_lo.unsqueeze(0), r_hi.unsqueeze(0)  # [1, B, A]
    gr_lo = torch.minimum(r_lo, torch.minimum(target, far_end)).unsqueeze(-1)
    gr_hi = torch.maximum(r_hi, torch.maximum(target, far_end)).unsqueeze(-1)
    # Penalties: off the road or on the wrong side of the ego, and lanes that do not meet.
    # A vehicle that may be ahead is in the front block, one that may be behind in the rear
    # block (both while its position is uncertain across the ego's).
    ahead = (ds_r > 0).to(ds_r.dtype)
    behind = (ds_f <= 0).to(ds_r.dtype)
    off = BIG * (1.0 - same.to(ds_r.dtype))
    apart = BIG * ((lo_occ - g_hi).clamp(min=0.0) + (g_lo - hi_occ).clamp(min=0.0))
    apart_r = BIG * ((lo_occ - gr_hi).clamp(min=0.0) + (gr_lo - hi_occ).clamp(min=0.0))
    pen_f = (off + BIG * (1.0 - ahead)).unsqueeze(0) + apart
    pen_r = (off + BIG * (1.0 - behind)).unsqueeze(0) + apart_r
    # A lane change brings in every vehicle it checks except those already in the ego's lanes.
    mine = ((lo_occ <= e_hi.unsqueeze(-1)) & (hi_occ >= e_lo.unsqueeze(-1))).to(ds_r.dtype)
    fresh = (delta != 0).to(ds_r.dtype).unsqueeze(-1) * (1.0 - mine) * float(st.fresh_rows)
    half = 0.5 * (veh(obs, "length") + vp.length).unsqueeze(0)
    if st.cav_protocol == "responsibility":
        # Strictly behind: at ds = 0 both would see the other in the rear block.
        keeps = follower_keeps(obs, st) & (ds_f < 0)
        pen_r = pen_r + BIG * (keeps.unsqueeze(0) & (mine > 0.5))
    if st.rear_vehicles == "responsible":
        # RSS: an unconnected vehicle wholly behind the ego in its lanes keeps the gap itself
        # (CAVs behind: `cav_protocol`). Rows a lane change brings in (not `mine`) stay: there
        # the ego cuts in.
        unconnected = veh(obs, "connected") < 0.5
        wholly_behind = (unconnected & (ds_f < 0)).unsqueeze(0) & (ds_f.unsqueeze(0) < -half)
        pen_r = pen_r + BIG * (wholly_behind & (mine > 0.5))
    known_a = (veh(obs, "accel_known").unsqueeze(0) > 0.5) & (st.cav_protocol == "last-shared")
    shared = veh(obs, "accel").unsqueeze(0)

    received = from_packet(obs, st)  # [B, A, N] or False, broadcasts over the groups

    def block(pen, is_front: bool) -> Rows:
        v_o = (tr.v_front if is_front else tr.v_rear).unsqueeze(0)
        gap = (ds_f if is_front else -ds_r).unsqueeze(0)
        worst = worst_brake(st, v_o, received) if is_front else worst_throttle(st, v_o, received)
        accel = torch.where(known_a, shared, worst)
        travel, v_next = predict(v_o, accel, st.params.dt, st.substeps)
        return Rows(
            pen=pen,
            front=flag(is_front, gap),
            gap=gap,
            half=half,
            v_other=v_o,
            v_next=v_next,
            travel=travel,
            gdt=st.gamma_dt,
            fresh=fresh,
        )

    front, rear = block(pen_f, True), block(pen_r, False)
    if st.pull_out:
        front = pull_out_rows(obs, st, front, tr, same, ds_f, ds_r, half, lo_occ, hi_occ, mine)
    if st.range_phantoms:
        extra = range_phantom_rows(
            obs, st, g_lo, g_hi, e_lo, e_hi, lo_occ, hi_occ, same, ds_f, tr.s_rear
        )
        front = _cat([front, extra])
        # The rear block has the same columns: the vehicle that may be hidden behind the ego in
        # the lane a lane change goes to (or nothing, switched off).
        if st.hidden_speed is None:
            behind_rows = dataclasses.replace(extra, pen=extra.pen + BIG, front=~extra.front)
        else:
            behind_rows = hidden_rear_rows(obs, st, r_lo, r_hi, lo_occ, hi_occ, same, ds_r)
        rear = _cat([rear, behind_rows])
    return front, rear


def chain_end(start: torch.Tensor, end: torch.Tensor, on: torch.Tensor) -> torch.Tensor:
    """The end of the chain of stretches [start, end] that starts with stretch 0, [C, ...] ->
    [...]: the largest end reachable from stretch 0's through stretches that start at or before
    the chain's end so far (those with `on` False do not count; +inf where stretch 0 is off:
    there is no chain, and every stretch would be "reached", so nothing grows).

    A fixed point, grown a stretch at a time and stopped where it no longer grows (at most C
    rounds), over C in the leading dimension: sorting the stretches by their start and a running
    maximum over a short last dimension cost several times more on a CPU. The edge is always one
    of the ends (reached stretches' ends pass through unchanged), so it is exact.
    """
    edge = torch.where(on[0], end[0], torch.inf)
    off = BIG * 1.0e3  # farther than any two ends on a road lie apart [m]: lowers the unreached
    for _ in range(start.shape[0]):
        reached = on & (start <= edge)
        grown = torch.maximum(edge, (end - off * ~reached).amax(0))
        if not torch.compiler.is_compiling() and torch.equal(grown, edge):
            break
        edge = grown
    return edge


def coverage_edge(obs, st: Setting, lanes: torch.Tensor) -> torch.Tensor:
    """How far ahead along each lane of its road the ego knows the road, [B, A, L] [m] (an s).

    Sensors: the ego's own, and with communication those of the linked CAVs on its road (their
    detections reach the ego). Each covers the lane where its range disc crosses the lane's
    centre line; the edge is the end of the chain of covered stretches that starts at the ego
    (`chain_end`). The sensors are laid out first, [C, B, A, L].
    """
    w, r = st.road.lane_width, st.sensor_range
    s_e, d_e = ego(obs, "s"), ego(obs, "d")

    def sensors(own: torch.Tensor, others: torch.Tensor) -> torch.Tensor:  # -> [C, B, A]
        return torch.cat([own.unsqueeze(0), others.movedim(-1, 0)], 0)

    # Sensors: the ego first, then every vehicle (linked CAVs on its road only).
    sens = linked(obs, st) & (veh(obs, "road") == ego(obs, "road").unsqueeze(-1))
    s_c = sensors(s_e, veh(obs, "s"))
    d_c = sensors(d_e, veh(obs, "d"))
    use = sensors(torch.ones_like(sens[..., 0]), sens)
    off = lanes.to(d_c.dtype) * w  # [L]
    lat2 = (off - d_c.unsqueeze(-1)).square()  # [C, B, A, L]
    half = (r * r - lat2).clamp(min=0.0).sqrt()
    on = use.unsqueeze(-1) & (lat2 < r * r)
    start = s_c.unsqueeze(-1) - half
    end = s_c.unsqueeze(-1) + half
    if st.channel is not None:
        # A linked CAV's stretch is what it saw when it sent its packet, tau ago, where it
        # reported itself: an unseen vehicle behind the stretch may have driven tau * v_top
        # into it since (nothing leaves a stretch backwards), and the position may be off by
        # the noise bound.
        # Seen by the ego's own sensors, a CAV is where it is now, up to (v + b tau) tau ahead
        # of where it sent from.
        ch, vp = st.channel, st.vehicle
        zero = torch.zeros_like(s_e)
        age_o = obs["shared_age"]  # linked CAVs: the age of the packet of their stretch
        decel = vp.max_decel + vp.air_drag * vp.engine_top_speed**2
        own = obs["source"] == SOURCE_OWN
        moved_o = torch.where(own, (veh(obs, "speed") + decel * age_o) * age_o, ch.position_bound)
        age = sensors(zero, age_o)
        moved = sensors(zero, moved_o)
        start = start + (vp.engine_top_speed * age + moved).unsqueeze(-1)
        end = end - moved.unsqueeze(-1)
        on = on & (end > start)
    edge = chain_end(start, end, on)
    # Where the ego's own disc misses the lane (a lane further than the sensor range away),
    # the lane is unknown right in front of it.
    return torch.where(on[0], edge, s_e.unsqueeze(-1))


def range_phantom_rows(
    obs, st: Setting, g_lo, g_hi, e_lo, e_hi, lo_occ, hi_occ, same, ds, s_far
) -> Rows:
    """A standing vehicle just beyond the edge of what the ego knows of each lane of its road
    (`coverage_edge`), [G, B, A, L] front rows, checked by the groups whose lanes include it;
    none where a known vehicle ahead in that lane stands between (its own row covers what lies
    behind it: the barrier lets it brake no harder than the ego can; `ds` [m] is its nearest
    possible distance ahead, `s_far` its furthest possible progress). A lane change brings the
    phantoms of lanes outside the ego's in as fresh rows. A phantom is placed afresh at the
    edge every step and the edge only moves on, so its row asks h(x_{t+1}) >= 0 (gamma dt = 1):
    the ego can always still stop before it."""
    road, vp = st.road, st.vehicle
    num = road.max_lanes
    lanes = torch.arange(num, device=ds.device)
    edge = coverage_edge(obs, st, lanes)  # [B, A, L]
    s_e = ego(obs, "s")
    lane_f = lanes.to(ds.dtype).view(1, 1, 1, -1)  # [1, 1, 1, L]
    # Known vehicles ahead on the road occupying each lane before the edge: [B, A, L].
    occ = (lo_occ.squeeze(0).unsqueeze(-1) <= lane_f) & (
        hi_occ.squeeze(0).unsqueeze(-1) >= lane_f
    )  # [B, A, N, L]
    before = same & (ds > 0)
    covered = occ & before.unsqueeze(-1) & (s_far.unsqueeze(-1) < edge.unsqueeze(2))
    covered = covered.any(2)
    road_e = as_index(ego(obs, "road"))
    exists = lanes.view(1, 1, -1) < road.num_lanes[road_e].unsqueeze(-1)
    inside = edge < road.length[road_e].unsqueeze(-1)
    alive = (ego(obs, "alive") > 0.5).unsqueeze(-1)
    valid = (exists & inside & ~covered & alive).unsqueeze(0)  # [1, B, A, L]
    in_group = (lane_f >= g_lo) & (lane_f <= g_hi)  # [G, B, A, L]
    pen = BIG * (~(valid & in_group)).to(ds.dtype)
    mine = ((lane_f >= e_lo.unsqueeze(-1)) & (lane_f <= e_hi.unsqueeze(-1))).to(ds.dtype)
    fresh = (st.geometry.delta != 0).to(ds.dtype).unsqueeze(-1) * (1.0 - mine)
    # Only the penalty and the fresh flag depend on the group: the rest stays [1, B, A, L].
    gap = (edge - s_e.unsqueeze(-1)).unsqueeze(0) + 0.5 * vp.length
    zero = torch.zeros_like(gap)
    return Rows(
        pen=pen,
        front=torch.ones_like(gap, dtype=torch.bool),
        gap=gap,
        half=zero + vp.length,
        v_other=zero,
        v_next=zero,
        travel=zero,
        gdt=zero + 1.0,
        fresh=fresh * float(st.fresh_rows) + torch.zeros_like(pen),
        phantom=zero + 1.0,
    )


def follower_keeps(obs, st: Setting) -> torch.Tensor:
    """Connected vehicles whose own shield checks the ego as a front vehicle on their road in
    every action, [B, A, N] bool: the lanes the ego occupies as they see it (its lane, its
    target lane, its lateral sweep) meet the lanes they occupy themselves (the same formulas as
    `same_road_rows` with the roles swapped). Which of the two is behind is left to the
    caller's rear block.

    Perfect channel: every linked vehicle knows the ego exactly, target lane included. Over an
    impaired channel, or without communication, the ego cannot tell what the other received,
    but it can tell what the other sees: own detection is symmetric (one sight line, one range,
    the same occluders from either end; tests/sim/test_sensing_collision.py), so a CAV the ego's
    own sensors detect now detects the ego now, exactly, and a CAV (known as one by sight, the
    `connected` feature) runs the same shield, which checks the ego as its front vehicle at
    full brake, the worst case of an unconnected one (a sender flagged for a wrong position
    too: the fault is in what it shares, and the handover uses nothing it shares; refusing it
    would put a leader spawned in its follower's handover outside its own safe set, which the
    fallback cannot always leave safely). Target lanes travel by packet, which may be late,
    lost or not sent, so there neither side's lanes include its target lane; and a channel
    that loses every packet is no communication, exactly (tests/sim/test_channel.py).
    """
    w, vp = st.road.lane_width, st.vehicle
    # Without communication nothing travels by packet: as over an impaired channel, neither
    # side's lanes include a target lane.
    impaired = st.channel is not None or not st.comm
    psi_road = st.road.heading[as_index(ego(obs, "road"))]
    # The other's own lanes: lane, target lane, and every lane its body comes within reach of.
    lane_o = veh(obs, "lane")
    tgt_o = lane_o if impaired else veh(obs, "target_lane")
    rel = veh(obs, "heading") - psi_road.unsqueeze(-1)
    d = veh(obs, "d")
    length, width = veh(obs, "length"), veh(obs, "width")
    own_lo, own_hi = _occupied(lane_o, tgt_o, d, d, rel, length, width, st.drift_offset, w)
    # The ego as the other sees it: lane (to target lane) and every lane its body reaches into
    # over its lateral sweep.
    lane_e, d_e = ego(obs, "lane"), ego(obs, "d")
    tgt_e = lane_e if impaired else ego(obs, "target_lane")
    rel_e = torch.atan2(ego(obs, "sin_heading"), ego(obs, "cos_heading")) - psi_road
    d_next = _drift(d_e, lane_e, ego(obs, "speed"), rel_e, st)
    occ_lo, occ_hi = _occupied(lane_e, tgt_e, d_e, d_next, rel_e, vp.length, vp.width, 0.0, w)
    meet = (occ_lo.unsqueeze(-1) <= own_hi) & (occ_hi.unsqueeze(-1) >= own_lo)
    if impaired:
        # A CAV is known as one by sight (`connected`) and runs the same shield.
        own = obs["source"] == SOURCE_OWN
        return own & (veh(obs, "connected") > 0.5) & meet
    return linked(obs, st) & meet


def _cat(parts: list[Rows]) -> Rows:
    """Blocks side by side along J. Each field is broadcast only as far as its parts need (a
    field that is [1, B, A, J] in every part stays so), so the row terms are not computed
    once per lane-change group where they do not depend on it."""

    def field(k: str) -> torch.Tensor:
        xs = []
        for r in parts:
            x = getattr(r, k)
            j = r.pen.shape[-1]
            if not isinstance(x, torch.Tensor) or x.dim() == 0:
                x = torch.as_tensor(x, dtype=r.gap.dtype, device=r.gap.device)
                x = x.reshape([1] * r.pen.dim())
            xs.append(x if x.shape[-1] == j else x.expand(*x.shape[:-1], j))
        prefix = torch.broadcast_shapes(*(x.shape[:-1] for x in xs))
        return torch.cat([x.expand(*prefix, x.shape[-1]) for x in xs], -1)

    return Rows(**{k: field(k) for k in parts[0].__dict__})


def all_rows(
    obs, st: Setting, sight: SightMemory | None = None
) -> tuple[Rows, Rows, SightMemory | None]:
    """The front and the rear block, each broadcastable to [G, B, A, J] (J = L, plus N + M at
    a junction, in that order), and with phantoms at a junction the sight memory to hand on
    (`phantoms.phantoms`; `sight` is the last step's, None: nothing remembered)."""
    blocks = [same_road_rows(obs, st)]
    memory = None
    if st.road.has_junction:
        blocks.append(crossing_rows(obs, st))
        if st.phantoms:
            f_ph, r_ph, memory = phantom_rows(obs, st, sight)
            blocks.append((f_ph, r_ph))
    if len(blocks) == 1:
        front, rear = blocks[0]
    else:
        front, rear = _cat([f for f, _ in blocks]), _cat([r for _, r in blocks])
    rear.shortfall = progress_deficit(obs, st)
    return front, rear, memory


def progress_deficit(obs, st: Setting) -> torch.Tensor:
    """How much less than its travel the ego may progress along its road in one step, per group,
    [G, B, A, 1] [m]: the rows predict progress = travel, but a car turned by psi against its
    road progresses travel * cos(psi). The path tracker turns the car at most towards its look-
    ahead point on the group's target lane (pure pursuit), so over the step |psi| stays within
    the larger of its present value and that point's bearing. A rear vehicle gains what the ego
    loses, so the rear rows carry it (found by the safe-set exit count, which measures the
    ego's real progress).
    """
    road, vp, p = st.road, st.vehicle, st.params
    v = ego(obs, "speed")
    psi_road = road.heading[as_index(ego(obs, "road"))]
    psi = (torch.atan2(ego(obs, "sin_heading"), ego(obs, "cos_heading")) - psi_road).abs()
    psi = torch.minimum(psi, 2 * torch.pi - psi)  # wrapped to [0, pi]
    lookahead = (st.control.lookahead_time * v).clamp(min=st.control.lookahead_min)
    target = ego(obs, "target_lane") + st.geometry.delta  # [G, B, A]
    lateral = road.lane_offset(target.clamp(min=0).to(torch.long)) - ego(obs, "d")
    bearing = torch.atan(lateral.abs() / lookahead)
    worst = torch.maximum(psi, bearing).clamp(max=0.5 * torch.pi)
    travel = v * p.dt + p.kappa * full_throttle(vp, v).clamp(min=0.0) * p.dt * p.dt
    # A car that can stop within the step is planned with u = -v/dt (stopped at its end), but a
    # firmer brake stops it earlier, a little short of that plan.
    planned_stop, _ = predict(v, -v / p.dt, p.dt, st.substeps)
    firmest, _ = predict(v, full_brake(vp, v), p.dt, st.substeps)
    early = (planned_stop - firmest).clamp(min=0.0)
    return ((1.0 - torch.cos(worst)) * travel + early).unsqueeze(-1)

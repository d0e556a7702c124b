"""The relevant vehicles of each action, as barrier rows, from the agent's observation only.

Rows are built per lane-change group g (0: keep lane, 1: change left, 2: change right; every
action shares its group's rows), as a front block (rows that bound u from above) and a rear
block (from below) of J rows each, laid out [G, B, A, J]: the group first, because broadcasting
over a leading dimension is cheap on a CPU. J = N, plus N + M at a junction:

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
- crossing, N rows per block: every known vehicle on a road perpendicular to the ego's,
  mapped onto the ego's path as a virtual vehicle at the conflict point of the two paths. Its
  role is the one whose barrier is larger now: enforcing the discrete CBF condition on the
  larger of h_f and h_b keeps max(h_f, h_b) >= 0 invariant, i.e. the ego either yields or goes
  first, whichever it is currently consistent with; a fixed order (by distance) would leave
  dead zones where neither barrier holds. A vehicle's row applies in the block of its role.
- phantoms, M rows per block: for every crossing approach lane, a vehicle at the nearest point
  of the lane the ego cannot see (sensor range, buildings; with communication also the roadside
  radar), moving at `phantom_speed`. Against a hidden vehicle the ego must either be able to
  stop before the crossing (front role: a standing obstacle at the conflict point) or be so far
  ahead of the phantom that it could brake behind the ego (rear role). A phantom is placed
  afresh at the edge of what is seen every step, so its rear row asks only h(x_{t+1}) >= 0
  (gamma dt = 1).

Unknown accelerations are worst cases: an unconnected front vehicle brakes fully, an unconnected
rear vehicle accelerates fully, both through the powertrain at its speed (at speed, full brake
decelerates a little more than `max_decel` because of drag). Unconnected crossing vehicles that
stand before their stop line at a red signal are trusted to stay (`trust_red_stop`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from safecav.safety.barriers import BIG, BarrierParams, Rows, barrier
from safecav.sim.observation import EGO, MAP, VEH
from safecav.sim.road import RoadMap
from safecav.sim.sensing import _segment_hits_boxes
from safecav.sim.vehicle import VehicleParams, powertrain_accel

GROUP_DELTAS = (0, 1, -1)
"""Lane change of each row group: keep, left, right."""


def predict(v0: torch.Tensor, a: torch.Tensor, dt: float, substeps: int):
    """Travel [m] and speed [m/s] after one decision step at constant acceleration `a`.

    The simulator's explicit Euler sub-steps (position with the old speed) and its stop at zero
    speed, so the prediction is exact for a constant acceleration.
    """
    h = dt / substeps
    travel = torch.zeros_like(v0 + a)
    for i in range(substeps):  # a fixed count of sub-steps, not a loop over vehicles
        travel = travel + (v0 + i * a * h).clamp(min=0.0) * h
    return travel, (v0 + a * dt).clamp(min=0.0)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@dataclass(frozen=True)
class Geometry:
    """Static per-scenario data: lane nodes and the phantom sample points along each lane."""

    first_node: torch.Tensor  # [R] long, map-node index of each road's lane 0
    lane_road: torch.Tensor  # [M] long
    lane_index: torch.Tensor  # [M] long
    points: torch.Tensor  # [M, P, 2] candidate phantom positions, from the junction outwards [m]
    point_s: torch.Tensor  # [M, P] their progress on the lane's road [m]
    point_ok: torch.Tensor  # [M, P] bool, on the road
    delta: torch.Tensor  # [G, 1, 1] float lane change of each group

    @staticmethod
    def build(road: RoadMap, spacing: float) -> Geometry:
        """Lane nodes in the observation's order; phantom points every `spacing` [m] from each
        road's junction entry back to its start."""
        dev = road.origin.device
        roads, lanes = [], []
        first = []
        for r in range(road.num_roads):  # static geometry, once per scenario
            first.append(len(roads))
            for lane in range(int(road.num_lanes[r])):
                roads.append(r)
                lanes.append(lane)
        lane_road = torch.tensor(roads, device=dev)
        lane_index = torch.tensor(lanes, device=dev)
        if road.has_junction:
            entry = road.junction_entry_s[lane_road]  # [M]
            count = int(math.ceil(float(entry.max()) / spacing)) + 1
        else:
            entry = torch.zeros(len(roads), device=dev)
            count = 1
        k = torch.arange(count, device=dev, dtype=torch.float32)
        s = entry.unsqueeze(1) - spacing * k  # [M, P]
        d = road.lane_offset(lane_index).unsqueeze(1).expand_as(s)
        pts = road.cartesian(s, d, lane_road.unsqueeze(1).expand_as(s))
        delta = torch.tensor(GROUP_DELTAS, device=dev, dtype=torch.float32).view(-1, 1, 1)
        return Geometry(
            first_node=torch.tensor(first, device=dev),
            lane_road=lane_road,
            lane_index=lane_index,
            points=pts,
            point_s=s,
            point_ok=s >= 0.0,
            delta=delta,
        )


@dataclass(frozen=True)
class Setting:
    """What the row builders need besides the observation."""

    road: RoadMap
    vehicle: VehicleParams
    params: BarrierParams
    gamma_dt: float
    substeps: int
    sensor_range: float
    comm_range: float
    comm: bool
    far_lane: bool
    phantoms: bool
    phantom_speed: float
    trust_red_stop: bool
    stopped_speed: float
    drift_offset: float
    drift_time: float
    geometry: Geometry


def _ego(obs: dict[str, torch.Tensor], name: str) -> torch.Tensor:
    return obs["ego"][..., EGO[name]]


def _index(x: torch.Tensor) -> torch.Tensor:
    """Integer features (road, lane) stored as exact floats, as long (faster than round)."""
    return x.to(torch.long)


def _veh(obs: dict[str, torch.Tensor], name: str) -> torch.Tensor:
    return obs["vehicles"][..., VEH[name]]


def _worst_accels(obs, st: Setting) -> tuple[torch.Tensor, torch.Tensor]:
    """Acceleration of each known vehicle as a front and as a rear vehicle, [B, A, N] each."""
    v = _veh(obs, "speed")
    zero, one = torch.zeros_like(v), torch.ones_like(v)
    known_a = _veh(obs, "accel_known") > 0.5
    shared = _veh(obs, "accel")
    a_front = torch.where(known_a, shared, powertrain_accel(st.vehicle, v, zero, one))
    a_rear = torch.where(known_a, shared, powertrain_accel(st.vehicle, v, one, zero))
    return a_front, a_rear


def _flag(value: bool, like: torch.Tensor) -> torch.Tensor:
    """A constant bool broadcast to `like`'s shape without allocating it."""
    return torch.tensor(value, device=like.device).expand(like.shape)


def _lane_span(
    d: torch.Tensor,
    d_next: torch.Tensor,
    rel_heading: torch.Tensor,
    length,
    width,
    margin,
    lane_width: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """First and last lane (float indices) a body reaches into over its lateral sweep from
    offset `d` to `d_next`, by at least -`margin` (margin > 0 widens, < 0 narrows) [m]."""
    reach = 0.5 * (length * rel_heading.sin().abs() + width * rel_heading.cos().abs()) + margin
    lo = torch.floor((torch.minimum(d, d_next) - reach) / lane_width + 0.5)
    hi = torch.floor((torch.maximum(d, d_next) + reach) / lane_width + 0.5)
    return lo, hi


def same_road_rows(obs, st: Setting) -> tuple[Rows, Rows]:
    """One row per known vehicle on the ego's road, [G, B, A, N] blocks (front: ahead of the
    ego, rear: behind), checked by the groups whose lanes the vehicle occupies."""
    road, vp, geo = st.road, st.vehicle, st.geometry
    known = obs["known"]
    w = road.lane_width
    # Road and lane indices are exact small integers stored as floats: compare them as floats.
    road_e, lane_e, tgt_e = _ego(obs, "road"), _ego(obs, "lane"), _ego(obs, "target_lane")
    alive = _ego(obs, "alive") > 0.5
    lane_o, tgt_o = _veh(obs, "lane"), _veh(obs, "target_lane")
    ds = _veh(obs, "s") - _ego(obs, "s").unsqueeze(-1)
    same = known & (_veh(obs, "road") == road_e.unsqueeze(-1)) & alive.unsqueeze(-1)
    psi_road = road.heading[_index(road_e)]
    # Lanes the other vehicles occupy: from the lane to the known target lane, and every lane
    # the body reaches at least `drift_offset` into over its lateral sweep in the next
    # `drift_time` (so a lane change shows without V2V too, while a car settling back to its
    # lane centre does not).
    d = _veh(obs, "d")
    rel = _veh(obs, "heading") - psi_road.unsqueeze(-1)
    step = st.drift_time * _veh(obs, "speed") * rel.sin()
    # A car heading back to its lane centre (after a lane change) stops there, not beyond.
    lat = d - lane_o * w
    back = (lat * step < 0) & (step.abs() > lat.abs())
    d_next = torch.where(back, lane_o * w, d + step)
    lo_d, hi_d = _lane_span(
        d, d_next, rel, _veh(obs, "length"), _veh(obs, "width"), -st.drift_offset, w
    )
    lo_occ = torch.minimum(torch.minimum(lane_o, tgt_o), lo_d).unsqueeze(0)  # [1, B, A, N]
    hi_occ = torch.maximum(torch.maximum(lane_o, tgt_o), hi_d).unsqueeze(0)
    # Lanes the ego occupies: its lane, its target lane and every lane its body comes within
    # `drift_offset` of (an unconnected follower goes by the lane of the centre only, so a
    # slow lane change must keep checking the lane it leaves).
    d_e = _ego(obs, "d")
    rel_e = torch.atan2(_ego(obs, "sin_heading"), _ego(obs, "cos_heading")) - psi_road
    e_lo, e_hi = _lane_span(d_e, d_e, rel_e, vp.length, vp.width, st.drift_offset, w)
    e_lo = torch.minimum(torch.minimum(lane_e, tgt_e), e_lo).unsqueeze(0)  # [1, B, A]
    e_hi = torch.maximum(torch.maximum(lane_e, tgt_e), e_hi).unsqueeze(0)
    # Lanes each group checks, as intervals [G, B, A, 1]: keeping the lane, the ego's lanes; a
    # change to T also T and the far lane beyond it (unlike the paper, the rear of the lane
    # it leaves too: the car is in both lanes until the change is over).
    delta = geo.delta  # [G, 1, 1]
    target = tgt_e.unsqueeze(0) + delta
    far_end = target + delta * float(st.far_lane)
    g_lo = torch.minimum(e_lo, torch.minimum(target, far_end)).unsqueeze(-1)
    g_hi = torch.maximum(e_hi, torch.maximum(target, far_end)).unsqueeze(-1)
    # Penalties: off the road or on the wrong side of the ego, and lanes that do not meet.
    ahead = (ds > 0).to(ds.dtype)
    off = BIG * (1.0 - same.to(ds.dtype))
    apart = BIG * ((lo_occ - g_hi).clamp(min=0.0) + (g_lo - hi_occ).clamp(min=0.0))
    pen_f = (off + BIG * (1.0 - ahead)).unsqueeze(0) + apart
    pen_r = (off + BIG * ahead).unsqueeze(0) + apart
    # A lane change brings in every vehicle it checks except those already in the ego's lanes.
    mine = ((lo_occ <= e_hi.unsqueeze(-1)) & (hi_occ >= e_lo.unsqueeze(-1))).to(ds.dtype)
    fresh = (delta != 0).to(ds.dtype).unsqueeze(-1) * (1.0 - mine)
    v_o = _veh(obs, "speed").unsqueeze(0)
    half = 0.5 * (_veh(obs, "length") + vp.length).unsqueeze(0)
    known_a = _veh(obs, "accel_known").unsqueeze(0) > 0.5
    shared = _veh(obs, "accel").unsqueeze(0)
    gap = ds.unsqueeze(0)

    def block(pen, is_front: bool) -> Rows:
        one, zero = torch.ones_like(v_o), torch.zeros_like(v_o)
        pedals = (zero, one) if is_front else (one, zero)  # worst case: full brake / throttle
        accel = torch.where(known_a, shared, powertrain_accel(vp, v_o, *pedals))
        travel, v_next = predict(v_o, accel, st.params.dt, st.substeps)
        return Rows(
            pen=pen,
            front=_flag(is_front, gap),
            gap=gap if is_front else -gap,
            half=half,
            v_other=v_o,
            v_next=v_next,
            travel=travel,
            gdt=st.gamma_dt,
            fresh=fresh,
        )

    return block(pen_f, True), block(pen_r, False)


def _ego_lateral_margin(obs, st: Setting) -> torch.Tensor:
    """How far the ego may still move sideways under each group's action, [G, B, A, 1] [m]."""
    target = _ego(obs, "target_lane") + st.geometry.delta  # [G, B, A]
    return (target * st.road.lane_width - _ego(obs, "d")).abs().unsqueeze(-1)


def _split_roles(front: Rows, rear: Rows, v: torch.Tensor, p: BarrierParams) -> tuple[Rows, Rows]:
    """Keep each row in the block of the candidate role with the larger barrier now."""
    take_front = barrier(front, v, front.v_other, front.gap, p) >= barrier(
        rear, v, rear.v_other, rear.gap, p
    )
    take = take_front.to(front.gap.dtype)
    front.pen = front.pen + BIG * (1.0 - take)
    rear.pen = rear.pen + BIG * take
    return front, rear


def _conflict(rel: torch.Tensor, dir_e: torch.Tensor, dir_o: torch.Tensor, crossing: torch.Tensor):
    """Distances of ego and other to the crossing point of their paths [m] (`rel` = other - ego)."""
    den = _cross(dir_e, dir_o)
    den = torch.where(crossing, den, torch.ones_like(den))
    return _cross(rel, dir_o) / den, _cross(rel, dir_e) / den


def crossing_rows(obs, st: Setting) -> tuple[Rows, Rows]:
    """One row per known vehicle on a crossing road (virtual vehicles), [G, B, A, N] blocks."""
    road, vp, p = st.road, st.vehicle, st.params
    known = obs["known"]
    road_e = _index(_ego(obs, "road"))
    alive = _ego(obs, "alive") > 0.5
    # Rows of unknown vehicles hold no information (zeros); index with a valid road anyway.
    road_o = torch.where(known, _index(_veh(obs, "road")), 0).clamp(0, road.num_roads - 1)
    dir_e = road.direction[road_e].unsqueeze(2)  # [B, A, 1, 2]
    dir_o = road.direction[road_o]  # [B, A, N, 2]
    crossing = known & ((dir_e * dir_o).sum(-1).abs() < 0.5) & alive.unsqueeze(-1)
    pos_e = torch.stack([_ego(obs, "x"), _ego(obs, "y")], -1).unsqueeze(2)
    pos_o = torch.stack([_veh(obs, "x"), _veh(obs, "y")], -1)
    dist_e, dist_o = _conflict(pos_o - pos_e, dir_e, dir_o, crossing)
    v_o = _veh(obs, "speed")
    len_o, wid_o = _veh(obs, "length"), _veh(obs, "width")
    # The other's remaining sideways motion shifts the conflict point along the ego's path.
    m_o = (road.lane_offset(_index(_veh(obs, "target_lane"))) - _veh(obs, "d")).abs()
    if st.trust_red_stop:
        node = st.geometry.first_node[road_o]
        green = obs["map"][..., MAP["signal_green"]].gather(2, node) > 0.5
        before = _veh(obs, "s") + 0.5 * len_o <= road.stop_line_s[road_o] + 0.5
        unconnected = _veh(obs, "accel_known") < 0.5
        waiting = unconnected & (v_o <= st.stopped_speed) & before & ~green
        crossing = crossing & ~waiting
    m_e = _ego_lateral_margin(obs, st)  # [G, B, A, 1]

    def exp(x: torch.Tensor) -> torch.Tensor:  # [B, A, N] -> [1, B, A, N]
        return x.unsqueeze(0)

    passed_o = exp(dist_o) < -(exp(0.5 * len_o) + 0.5 * vp.width + m_e)
    passed_e = exp(dist_e) < -(0.5 * vp.length + exp(0.5 * wid_o + m_o))
    pen = BIG * (~(exp(crossing) & ~passed_o & ~passed_e)).to(dist_e.dtype)
    # Bodies cross at right angles: each needs its half length plus the other's half width.
    half = exp(0.5 * (len_o + wid_o) + m_o) + 0.5 * (vp.length + vp.width) + m_e
    a_front, a_rear = _worst_accels(obs, st)
    tr_f, vn_f = predict(v_o, a_front, p.dt, st.substeps)
    tr_r, vn_r = predict(v_o, a_rear, p.dt, st.substeps)
    gap = exp(dist_e - dist_o)
    ones = torch.ones_like(pen, dtype=torch.bool)
    common = dict(half=half, v_other=exp(v_o), gdt=st.gamma_dt)
    front = Rows(pen=pen, front=ones, gap=gap, v_next=exp(vn_f), travel=exp(tr_f), **common)
    rear = Rows(pen=pen, front=~ones, gap=-gap, v_next=exp(vn_r), travel=exp(tr_r), **common)
    v = _ego(obs, "speed").unsqueeze(-1).unsqueeze(0)
    return _split_roles(front, rear, v, p)


def _coverage(obs, st: Setting, lanes: torch.Tensor) -> torch.Tensor:
    """Which phantom sample points the ego can see, [B, A, M, P] bool (only `lanes` [B, A, M]).

    Own sensors: in range and no building on the sight line; with communication also the
    radar's disc when the ego is within radio range of it. Relayed detections and occlusion by
    other vehicles are left out: fewer covered points put the phantoms nearer, which is safe.
    The sight-line test runs only where it decides the answer (in range, outside the radar).
    """
    road, geo = st.road, st.geometry
    pos_e = torch.stack([_ego(obs, "x"), _ego(obs, "y")], -1)  # [B, A, 2]
    pts = geo.points.to(pos_e.dtype)  # [M, P, 2]
    rel = pts - pos_e.unsqueeze(2).unsqueeze(2)  # [B, A, M, P, 2]
    seen = ((rel * rel).sum(-1) <= st.sensor_range**2) & lanes.unsqueeze(-1) & geo.point_ok
    radar_seen = torch.zeros_like(seen)
    if st.comm and road.radar_position is not None:
        radar = torch.tensor(road.radar_position, dtype=pos_e.dtype, device=pos_e.device)
        in_disc = ((pts - radar) ** 2).sum(-1) <= road.radar_range**2  # [M, P]
        served = ((pos_e - radar) ** 2).sum(-1) <= st.comm_range**2  # [B, A]
        radar_seen = in_disc & served.unsqueeze(-1).unsqueeze(-1)
    if road.buildings is not None and road.buildings.numel() > 0:
        ib, ia, im, ip = (seen & ~radar_seen).nonzero(as_tuple=True)
        blocked = _segment_hits_boxes(pos_e[ib, ia], pts[im, ip], road.buildings.to(pos_e.dtype))
        seen = seen.index_put((ib, ia, im, ip), ~blocked)
    return seen | radar_seen


def phantom_rows(obs, st: Setting) -> tuple[Rows, Rows]:
    """One row per crossing approach lane for the nearest vehicle the ego might not see."""
    road, vp, p, geo = st.road, st.vehicle, st.params, st.geometry
    road_e = _index(_ego(obs, "road"))
    alive = _ego(obs, "alive") > 0.5
    dir_e = road.direction[road_e].unsqueeze(2)  # [B, A, 1, 2]
    dir_m = road.direction[geo.lane_road].to(dir_e.dtype)  # [M, 2]
    crossing = ((dir_e * dir_m).sum(-1).abs() < 0.5) & alive.unsqueeze(-1)  # [B, A, M]
    hidden = ~_coverage(obs, st, crossing) & geo.point_ok  # [B, A, M, P]
    has = hidden.any(-1) & crossing
    first = hidden.to(torch.uint8).argmax(-1)  # nearest hidden point towards the junction
    pos_ph = geo.points.to(dir_e.dtype)[torch.arange(geo.points.shape[0]), first]  # [B, A, M, 2]
    pos_e = torch.stack([_ego(obs, "x"), _ego(obs, "y")], -1).unsqueeze(2)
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
    v_ph = zero + st.phantom_speed
    a_ph = powertrain_accel(vp, v_ph, torch.ones_like(v_ph), torch.zeros_like(v_ph))
    travel, v_next = predict(v_ph, a_ph, p.dt, st.substeps)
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
    v = _ego(obs, "speed").unsqueeze(-1).unsqueeze(0)
    return _split_roles(stand, ahead, v, p)


def _cat(parts: list[Rows]) -> Rows:
    shape = torch.broadcast_shapes(
        *(r.pen.shape[:-1] for r in parts), *(r.gap.shape[:-1] for r in parts)
    )

    def field(r: Rows, k: str) -> torch.Tensor:
        x = getattr(r, k)
        if not isinstance(x, torch.Tensor):
            x = torch.tensor(x, dtype=r.gap.dtype, device=r.gap.device).expand(r.gap.shape)
        return x.expand(*shape, x.shape[-1])

    return Rows(**{k: torch.cat([field(r, k) for r in parts], -1) for k in parts[0].__dict__})


def all_rows(obs, st: Setting) -> tuple[Rows, Rows]:
    """The front and the rear block, each broadcastable to [G, B, A, J] (J = L, plus N + M at
    a junction, in that order)."""
    blocks = [same_road_rows(obs, st)]
    if st.road.has_junction:
        blocks.append(crossing_rows(obs, st))
        if st.phantoms:
            blocks.append(phantom_rows(obs, st))
    if len(blocks) == 1:
        return blocks[0]
    return _cat([f for f, _ in blocks]), _cat([r for _, r in blocks])

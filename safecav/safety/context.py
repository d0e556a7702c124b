"""Shared pieces of the shield's row builders: static geometry, settings, observation access.

All builders read the agent's observation only (never the true state), and lay rows out
[G, B, A, J] with the lane-change group G first (see `relevant.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from safecav.safety.barriers import BarrierParams
from safecav.sim.channel import ChannelParams, lateral_reach, reach
from safecav.sim.control import ControlParams
from safecav.sim.features import EGO, VEH
from safecav.sim.road import RoadMap
from safecav.sim.sensing import SOURCE_OWN
from safecav.sim.vehicle import VehicleParams, engine_accel, powertrain_accel, resistance

GROUP_DELTAS = (0, 1, -1)
"""Lane change of each row group: keep, left, right."""


def predict(v0: torch.Tensor, a: torch.Tensor, dt: float, substeps: int):
    """Travel [m] and speed [m/s] after one decision step at constant acceleration `a`.

    The simulator's explicit Euler sub-steps (position with the old speed) and its stop at zero
    speed, so the prediction is exact for a constant acceleration.
    """
    h = dt / substeps
    travel = v0 * h  # the first sub-step moves with the (non-negative) current speed
    for i in range(1, substeps):  # a fixed count of sub-steps, not a loop over vehicles
        travel = travel + (v0 + (i * h) * a).clamp(min=0.0) * h
    return travel, (v0 + a * dt).clamp(min=0.0)


def full_brake(p: VehicleParams, v: torch.Tensor) -> torch.Tensor:
    """`powertrain_accel(p, v, 0, 1)` in fewer operations [m/s^2] (a stopped car stays)."""
    return (-p.max_brake_decel - resistance(p, v)) * (v > 1e-6).to(v.dtype)


def full_throttle(p: VehicleParams, v: torch.Tensor) -> torch.Tensor:
    """`powertrain_accel(p, v, 1, 0)` in fewer operations [m/s^2] (positive at standstill)."""
    return engine_accel(p, v) - resistance(p, v)


def fastest_speed(
    p: VehicleParams, spawn_speed: torch.Tensor, spawn_s: torch.Tensor, s: torch.Tensor
) -> torch.Tensor:
    """Highest speed a vehicle can have at progress `s` [m] of its road [m/s]: spawned no faster
    than `spawn_speed` [m/s] and no further back than `spawn_s` [m], then at full throttle
    (the engine's force never exceeds its standstill value, so v^2 <= v0^2 + 2 a_max (s - s0)),
    and never above the engine's top speed."""
    run = (s - spawn_s).clamp(min=0.0)
    v = torch.sqrt(spawn_speed * spawn_speed + 2.0 * p.max_accel * run)
    return v.clamp(max=p.engine_top_speed)


def cross2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """z-component of the cross product of 2-D vectors [..., 2]."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@dataclass(frozen=True)
class Geometry:
    """Static per-scenario data: lane nodes and the phantom sample points along each lane."""

    first_node: torch.Tensor  # [R] long, map-node index of each road's lane 0
    lane_road: torch.Tensor  # [M] long
    lane_index: torch.Tensor  # [M] long
    points: torch.Tensor  # [M, P, 2] candidate phantom positions, from the junction outwards [m]
    point_ok: torch.Tensor  # [M, P] bool, on the road
    point_speed: torch.Tensor  # [M, P] speed of a hidden vehicle at each point [m/s]
    delta: torch.Tensor  # [G, 1, 1] float lane change of each group
    spacing: float  # distance between neighbouring points of a lane [m]
    point_t: torch.Tensor  # [M, P] distance of each point from its lane's junction entry [m]
    radar_inside: torch.Tensor  # [M, P] bool, in the roadside radar's disc (none: all False)
    radar_edge: torch.Tensor  # [M] how far from the entry the disc reaches along the lane [m]
    # (the crossing of its boundary, interpolated between points: never beyond it)

    @staticmethod
    def build(road: RoadMap, spacing: float, speed_at) -> Geometry:
        """Lane nodes in the observation's order; phantom points every `spacing` [m] from each
        road's junction entry back to its start, with the speed `speed_at(road [M, P] long,
        s [M, P]) -> [M, P]` of a hidden vehicle there [m/s]."""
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
        point_ok = s >= 0.0
        point_speed = speed_at(lane_road.unsqueeze(1).expand_as(s), s)
        inside, edge = _radar_span(road, pts, point_ok, spacing * k)
        return Geometry(
            first_node=torch.tensor(first, device=dev),
            lane_road=lane_road,
            lane_index=lane_index,
            points=pts,
            point_ok=point_ok,
            point_speed=point_speed,
            delta=delta,
            spacing=float(spacing),
            point_t=(spacing * k).expand_as(s).contiguous(),
            radar_inside=inside,
            radar_edge=edge,
        )


def _radar_span(road: RoadMap, pts, point_ok, t):
    """The radar's disc along each lane's points (see `Geometry`): inside [M, P], edge [M]. The
    edge lies between the last point inside (from the entry outwards) and the
    next, where the distance to the radar, interpolated linearly, reaches the range: along a
    straight lane the distance is convex, so the interpolation reaches it first."""
    m = pts.shape[0]
    if road.radar_position is None:
        inside = torch.zeros_like(point_ok)
        return inside, torch.full((m,), -math.inf)
    radar = torch.tensor(road.radar_position, dtype=pts.dtype, device=pts.device)
    dist = ((pts - radar) ** 2).sum(-1).sqrt()  # [M, P]
    inside = (dist <= road.radar_range) & point_ok
    # Only the stretch from the entry outwards that stays inside counts: vehicles come from
    # upstream, so that is the part the disc's boundary retreats along.
    inside = inside.to(torch.int8).cummin(-1).values.bool()
    count = inside.sum(-1)  # [M]
    last = (count - 1).clamp(min=0)
    nxt = count.clamp(max=pts.shape[1] - 1)
    rows = torch.arange(m, device=pts.device)
    d0, d1 = dist[rows, last], dist[rows, nxt]
    frac = ((road.radar_range - d0) / (d1 - d0).clamp(min=1e-9)).clamp(0.0, 1.0)
    frac = torch.where(nxt > last, frac, torch.zeros_like(frac))
    edge = t[last] + frac * (t[nxt] - t[last])
    return inside, torch.where(count > 0, edge, torch.full_like(edge, -math.inf))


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
    vehicle_occlusion: bool  # the sensors' occlusion model, see `safecav.sim.sensing`
    occluder_radius_factor: float
    comm: bool
    channel: ChannelParams | None  # None: the perfect channel (everything known is exact, now)
    far_lane: bool
    phantoms: bool
    range_phantoms: bool
    trust_red_stop: bool
    cav_protocol: str
    rear_vehicles: str  # ShieldConfig.rear_vehicles
    crossing_rear: str  # ShieldConfig.crossing_rear
    phantom_rear: str  # ShieldConfig.phantom_rear
    clear_accel: torch.Tensor | None  # [R] the ego's backup acceleration of "clear" rows [m/s^2]
    fresh_rows: bool
    control: ControlParams  # the path tracker's gains (its look-ahead; the pull-out's path)
    pull_out: bool  # ShieldConfig.pull_out
    hidden_speed: float | None  # ShieldConfig.hidden_speed [m/s]
    stopped_speed: float
    drift_offset: float
    drift_time: float
    geometry: Geometry
    radar_view: RadarView | None = None  # with a channel and a radar: how its last view ages


@dataclass(frozen=True)
class RadarView:
    """How far the roadside radar's last packet still vouches for each lane being empty, by
    its age in steps: `edge` [K + 1, M] [m from the junction entry] and the speed `speed`
    [K + 1, M] [m/s] of the vehicle that may have come that far since (K = max_age / dt).

    What the radar saw empty fills from upstream: no vehicle outside the disc was faster than
    the fastest speed at the disc's edge (`Geometry.point_speed`), and none can get ahead of
    one that starts at the edge at that speed at full throttle. The table follows that vehicle
    with the rows' own one-step prediction (`predict`), so a phantom standing at the edge,
    predicted a step ahead, is where the next step puts it if the next packet does not come.
    Past `max_age` the vehicles the packet reported are forgotten and the view is dropped; the
    shield refuses a `max_age` short of the time the edge takes to reach the junction (dropping
    a view that still reaches out would move the phantom in at one step)."""

    edge: torch.Tensor
    speed: torch.Tensor

    @staticmethod
    def build(geo: Geometry, vp: VehicleParams, dt: float, substeps: int, max_age: float):
        steps = int(round(max_age / dt))
        edge = geo.radar_edge.clone()
        # The point at or before the edge (towards the junction) is at least as fast.
        index = (edge.clamp(min=0.0) / geo.spacing).floor().long()
        index = index.clamp(max=geo.points.shape[1] - 1)
        speed = geo.point_speed[torch.arange(edge.shape[0]), index]
        edges, speeds = [edge], [speed]
        for _ in range(steps):  # a fixed table, once per scenario
            accel = powertrain_accel(vp, speed, torch.ones_like(speed), torch.zeros_like(speed))
            travel, speed = predict(speed, accel.clamp(min=0.0), dt, substeps)
            edge = edge - travel
            edges.append(edge)
            speeds.append(speed)
        return RadarView(edge=torch.stack(edges), speed=torch.stack(speeds))

    def vanish_time(self, dt: float) -> float:
        """When the last lane's edge has reached the junction entry [s] (inf: not within the
        table)."""
        gone = (self.edge <= 0.0).all(-1)
        return float(gone.to(torch.int8).argmax()) * dt if bool(gone.any()) else math.inf


def fields_first(obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """`obs` with its ego and vehicle features stored fields first: the same values and
    shapes, so that `ego` and `veh` hand out contiguous tensors. The rows read each feature
    many times, and over a view with the stride of the feature count every operation runs
    several times slower on a CPU (about 2 ns per element against 0.15)."""
    out = dict(obs)
    for key in ("ego", "vehicles"):
        out[key] = obs[key].movedim(-1, 0).contiguous().movedim(0, -1)
    return out


def ego(obs: dict[str, torch.Tensor], name: str) -> torch.Tensor:
    """Ego feature `name` of every agent, [B, A]."""
    return obs["ego"][..., EGO[name]]


def per_ego(x: torch.Tensor) -> torch.Tensor:
    """[B, A, ...] -> [B * A, ...]: one row per agent, as `at_egos` and `first_hidden` index."""
    return x.reshape(-1, *x.shape[2:])


def at_egos(x: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
    """The rows of `x` [B, A, ...] of the agents `owner` [R] (flat indices b * A + a), [R, ...].
    Through index_select: advanced indexing is 2-4x slower on a CPU."""
    return per_ego(x).index_select(0, owner)


def as_index(x: torch.Tensor) -> torch.Tensor:
    """Integer features (road, lane) stored as exact floats, as long (faster than round)."""
    return x.to(torch.long)


def veh(obs: dict[str, torch.Tensor], name: str) -> torch.Tensor:
    """Feature `name` of every vehicle as each agent knows it (0 where unknown), [B, A, N]."""
    return obs["vehicles"][..., VEH[name]]


def worst_brake(st: Setting, v: torch.Tensor, received: torch.Tensor | bool) -> torch.Tensor:
    """The hardest braking the rows assume of another vehicle at speed `v` [m/s^2].

    The powertrain's full brake, except for a vehicle known from a packet (`received`; own
    sensing is never remembered, so a vehicle seen now is seen exactly next step or not
    known): if the next packet does not come, the channel propagates it with the constant
    bound of `safecav.sim.channel.reach`, so its rows predict the next step with that bound
    too. With the powertrain's weaker value at its speed, a stale vehicle's worst case would
    move further each step than its rows predicted, and a commitment to go first made on
    fresh knowledge would be lost as the knowledge aged."""
    vp = st.vehicle
    brake = full_brake(vp, v)
    if st.channel is None or received is False:
        return brake
    decel = vp.max_decel + vp.air_drag * vp.engine_top_speed**2
    return torch.where(received, -decel * (v > 1e-6).to(v.dtype), brake)


def worst_throttle(st: Setting, v: torch.Tensor, received: torch.Tensor | bool) -> torch.Tensor:
    """The strongest acceleration the rows assume of another vehicle at speed `v` [m/s^2]:
    full throttle, for a vehicle known from a packet `reach`'s `max_accel` (see
    `worst_brake`)."""
    throttle = full_throttle(st.vehicle, v)
    if st.channel is None or received is False:
        return throttle
    return torch.where(received, torch.full_like(v, st.vehicle.max_accel), throttle)


def worst_accels(obs, st: Setting, v_front, v_rear) -> tuple[torch.Tensor, torch.Tensor]:
    """Acceleration of each known vehicle as a front and as a rear vehicle at speeds
    `v_front`, `v_rear` [m/s], [B, A, N] each."""
    known_a = (veh(obs, "accel_known") > 0.5) & (st.cav_protocol == "last-shared")
    shared = veh(obs, "accel")
    received = from_packet(obs, st)
    a_front = torch.where(known_a, shared, worst_brake(st, v_front, received))
    a_rear = torch.where(known_a, shared, worst_throttle(st, v_rear, received))
    return a_front, a_rear


@dataclass
class Trusted:
    """What the shield may assume of each known vehicle now, [B, A, N] each: progress s and
    speed as a front vehicle (furthest back, slowest) and as a rear one (furthest ahead,
    fastest), and how far its lateral offset may be from the one reported [m]. Exact (the
    reported values) without a channel; with one, a vehicle known through a packet of age
    tau is propagated to now at its worst case over tau, widened by the noise bounds."""

    s_front: torch.Tensor
    s_rear: torch.Tensor
    v_front: torch.Tensor
    v_rear: torch.Tensor
    lateral: torch.Tensor | float
    own: torch.Tensor | bool  # known through own sensing now (exact)


def from_packet(obs, st: Setting) -> torch.Tensor | bool:
    """Vehicles the ego knows from a packet, not from its own sensing now, [B, A, N] bool
    (False without a channel: everything known is exact, now)."""
    return False if st.channel is None else obs["source"] != SOURCE_OWN


def trusted(obs, st: Setting) -> Trusted:
    """The worst cases of every known vehicle (see `Trusted`)."""
    s, v = veh(obs, "s"), veh(obs, "speed")
    if st.channel is None:
        return Trusted(s_front=s, s_rear=s, v_front=v, v_rear=v, lateral=0.0, own=True)
    own = obs["source"] == SOURCE_OWN
    noisy = (~own).to(s.dtype)
    age = obs["age"]
    s_lo, s_hi, v_lo, v_hi = reach(s, v, age, st.channel, st.vehicle, noisy)
    lateral = lateral_reach(age, st.channel, noisy)
    return Trusted(s_front=s_lo, s_rear=s_hi, v_front=v_lo, v_rear=v_hi, lateral=lateral, own=own)


def flag(value: bool, like: torch.Tensor) -> torch.Tensor:
    """A constant bool broadcast to `like`'s shape without allocating it."""
    return torch.tensor(value, device=like.device).expand(like.shape)


def linked(obs, st: Setting) -> torch.Tensor:
    """Connected vehicles that know the ego exactly through their own V2V link, [B, A, N] bool
    (a relayed detection may reach the ego from further away than the link goes back)."""
    rel2 = veh(obs, "x").sub(ego(obs, "x").unsqueeze(-1)).square()
    rel2 = rel2 + veh(obs, "y").sub(ego(obs, "y").unsqueeze(-1)).square()
    return obs["known"] & (veh(obs, "accel_known") > 0.5) & (rel2 <= st.comm_range**2)

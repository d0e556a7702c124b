"""Per-agent observations, batched over [B, A]: ego state, known vehicles, intentions, map.

Features of vehicles an agent does not know are zero, so nothing leaks from the true state into
a policy or the shield; `known` says which rows are real.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from safecav.sim.actions import lane_change_under_way
from safecav.sim.channel import UNKNOWN_AGE, Received
from safecav.sim.channel import F as CHANNEL_FIELDS
from safecav.sim.road import RoadMap
from safecav.sim.sensing import Knowledge
from safecav.sim.state import ROLE_CAV, WorldState

EGO_FEATURES = (
    "x",
    "y",
    "speed",
    "cos_heading",
    "sin_heading",
    "accel",
    "steering",
    "road",
    "lane",
    "target_lane",
    "num_lanes",
    "s",
    "d",
    "signal",
    "dist_to_stop_line",
    "in_junction",
    "alive",
    "time",
)
VEHICLE_FEATURES = (
    "rel_x",
    "rel_y",
    "rel_vx",
    "rel_vy",
    "cos_rel_heading",
    "sin_rel_heading",
    "speed",
    "accel",
    "accel_known",
    "length",
    "width",
    "connected",
    "road",
    "lane",
    "target_lane",
    "s",
    "d",
    "in_junction",
    "x",
    "y",
    "heading",
    "age",
)
MAP_FEATURES = (
    "rel_x",
    "rel_y",
    "cos_rel_heading",
    "sin_rel_heading",
    "is_ego_lane",
    "is_target_lane",
    "signal_green",
    "signal_yellow",
    "signal_red",
    "is_junction",
    "lane",
    "road",
)
EGO = {name: i for i, name in enumerate(EGO_FEATURES)}
VEH = {name: i for i, name in enumerate(VEHICLE_FEATURES)}
MAP = {name: i for i, name in enumerate(MAP_FEATURES)}

NO_INTENTION = -1
"""Intention value where no shared action is known."""
FAR = 100.0
"""Distance reported when there is no stop line ahead [m]."""


# --- What each feature is: units, frames, bounds (docs/observation.md is generated from this) ---

INF = math.inf
"""Bound of a feature without a hard bound."""

UNITS = {
    "m": "metre",
    "m/s": "metre per second",
    "m/s^2": "metre per second squared",
    "rad": "radian, counter-clockwise positive",
    "s": "second",
    "-": "dimensionless: a cosine or sine, a count or a fraction",
    "index": "a road or lane index (a small integer, stored as float in the feature tables)",
    "flag": "0 or 1",
    "code": "an enumeration, its values listed with the feature",
}
"""Units of the observation's features and fields."""

FRAMES = {
    "world": "the scenario's map: x, y as its road map defines them (intersection: origin at the "
    "junction centre, y north; highway: origin at the road's start, x along it)",
    "ego": "the agent's own frame: origin at its centre, x forward along its heading, y to its "
    "left",
    "frenet": "along the vehicle's own road (each vehicle keeps one road): s from the road's "
    "start in its driving direction, d to the left of the centre line of lane 0 (the rightmost "
    "lane)",
    "vehicle": "the vehicle itself: along its heading (speed, acceleration), the front wheels' "
    "angle (steering, left positive)",
    "-": "no frame: flags, indices, codes, times",
}
"""Frames the observation's features are expressed in."""

QUANTITIES = {
    "position": "a position relative to the ego",
    "road_position": "an absolute position, on the map or along a road",
    "lateral": "an offset across a road",
    "distance": "a distance ahead along a road, capped at FAR",
    "size": "a body dimension",
    "speed": "a speed or a velocity component",
    "accel": "a longitudinal acceleration",
    "heading": "an absolute heading angle (not wrapped)",
    "steering": "a front-wheel steering angle",
    "unit_circle": "a cosine or a sine",
    "flag": "a 0/1 flag",
    "discrete": "an index, a count or a code",
    "fraction": "a fraction in [0, 1]",
    "age": "an age of knowledge",
}
"""What kind of value a feature is (`safecav.envs.normalize` scales features by it)."""

BOUND_SYMBOLS = {
    "L-1": "the highest lane index: the most lanes of any road of the scenario, minus one",
    "L": "the most lanes of any road of the scenario",
    "R-1": "the highest road index: the scenario's number of roads, minus one",
    "K": "the emergency stop's action index, the number of policy actions (4 + k)",
    "max_steering": "the steering limit, `VehicleParams.max_steering` (0.6 rad by default) [rad]",
    "max_accel": "the powertrain's largest acceleration, `VehicleParams.max_accel` (3.85 m/s^2 "
    "by default) [m/s^2]",
    "max_age": "the V2X channel's memory horizon (`WorldConfig.max_age`; 0 on the perfect "
    "channel, where every age is 0) [s]",
}
"""Bounds that depend on the environment; a feature's bound may name one, with a leading "-"
for its negative (`safecav.envs.spaces.observation_spec` resolves them)."""


@dataclass(frozen=True)
class FeatureInfo:
    """Unit, frame, kind, bounds and meaning of one feature of the observation's tables.

    `low` and `high` are numbers (+-INF where there is no hard bound) or a symbol of
    `BOUND_SYMBOLS`, optionally negated ("-max_steering").
    """

    unit: str
    frame: str
    quantity: str
    low: float | str
    high: float | str
    description: str

    def __post_init__(self):
        # A typo in the table below must fail at import, not in a generated document.
        for field, vocabulary in (
            ("unit", UNITS),
            ("frame", FRAMES),
            ("quantity", QUANTITIES),
        ):
            value = getattr(self, field)
            if value not in vocabulary:
                raise ValueError(f"{field} {value!r} is not one of {', '.join(vocabulary)}")
        for bound in (self.low, self.high):
            if isinstance(bound, str) and bound.removeprefix("-") not in BOUND_SYMBOLS:
                raise ValueError(f"bound {bound!r} is not one of {', '.join(BOUND_SYMBOLS)}")


def _info(names: tuple[str, ...], **info: FeatureInfo) -> dict[str, FeatureInfo]:
    """`info` in the order of `names`; every name must have exactly one entry (the names are
    the tuples above, the tables below only describe them)."""
    missing = [name for name in names if name not in info]
    extra = [name for name in info if name not in names]
    if missing or extra:
        raise ValueError(
            f"feature table out of step with its names: missing {missing}, extra {extra}"
        )
    return {name: info[name] for name in names}


_ABS = "(as the agent knows it: with a V2X channel, as received, noisy and aged)"

EGO_INFO = _info(
    EGO_FEATURES,
    x=FeatureInfo("m", "world", "road_position", -INF, INF, "Position of the ego's centre, x."),
    y=FeatureInfo("m", "world", "road_position", -INF, INF, "Position of the ego's centre, y."),
    speed=FeatureInfo(
        "m/s", "vehicle", "speed", 0.0, INF, "Speed along the heading (no reverse: never negative)."
    ),
    cos_heading=FeatureInfo(
        "-", "world", "unit_circle", -1.0, 1.0, "Cosine of the heading against the world x axis."
    ),
    sin_heading=FeatureInfo(
        "-", "world", "unit_circle", -1.0, 1.0, "Sine of the heading against the world x axis."
    ),
    accel=FeatureInfo(
        "m/s^2",
        "vehicle",
        "accel",
        -INF,
        "max_accel",
        "Longitudinal acceleration of the last physics sub-step (0 once crashed or gone). Full "
        "brake gives -(6.15 + 0.00026 v^2) m/s^2 at speed v [m/s] with the default vehicle, so "
        "there is no lower bound free of the speed.",
    ),
    steering=FeatureInfo(
        "rad",
        "vehicle",
        "steering",
        "-max_steering",
        "max_steering",
        "Front-wheel steering angle of the path tracker, left positive.",
    ),
    road=FeatureInfo(
        "index", "-", "discrete", 0.0, "R-1", "The ego's road (a vehicle never changes roads)."
    ),
    lane=FeatureInfo(
        "index",
        "frenet",
        "discrete",
        0.0,
        "L-1",
        "Lane whose centre line is nearest to the ego's d (0: the rightmost), within its road.",
    ),
    target_lane=FeatureInfo(
        "index",
        "frenet",
        "discrete",
        0.0,
        "L-1",
        "Lane the ego is heading for: its lane, or the new one while a lane change is under way. "
        "(An agent that has left the scene accepts any action, so its frozen target lane may "
        "leave this range.)",
    ),
    num_lanes=FeatureInfo(
        "-", "-", "discrete", 1.0, "L", "Number of lanes of the ego's road (a count)."
    ),
    s=FeatureInfo(
        "m",
        "frenet",
        "road_position",
        -INF,
        INF,
        "Progress along the ego's road from its start; the ego leaves the scene once s passes "
        "the road's length.",
    ),
    d=FeatureInfo(
        "m",
        "frenet",
        "lateral",
        -INF,
        INF,
        "Lateral offset from the centre line of lane 0, left positive; lane l's centre is at "
        "l x lane_width (3.5 m in every preset).",
    ),
    signal=FeatureInfo(
        "code",
        "-",
        "discrete",
        0.0,
        2.0,
        "Signal of the ego's approach: 0 green, 1 yellow, 2 red (`SIGNAL_*` of "
        "safecav/sim/road.py); 0 on a road without a signal.",
    ),
    dist_to_stop_line=FeatureInfo(
        "m",
        "frenet",
        "distance",
        -0.5,
        FAR,
        "From the ego's front bumper to its road's stop line, capped at FAR (100 m); FAR where "
        "there is no stop line ahead (no junction, or its front more than 0.5 m past the line).",
    ),
    in_junction=FeatureInfo(
        "flag", "-", "flag", 0.0, 1.0, "The ego's centre is inside the junction box."
    ),
    alive=FeatureInfo(
        "flag",
        "-",
        "flag",
        0.0,
        1.0,
        "The ego is still in the scene (0 once it drove past its road's end; a crash ends the "
        "episode instead). A departed ego's other features keep their last values.",
    ),
    time=FeatureInfo(
        "-",
        "-",
        "fraction",
        0.0,
        1.0,
        "Episode time over the horizon, t / `WorldConfig.horizon` (20 s by default).",
    ),
)
"""What each feature of `obs["ego"]` is, in `EGO_FEATURES` order."""

VEHICLE_INFO = _info(
    VEHICLE_FEATURES,
    rel_x=FeatureInfo(
        "m", "ego", "position", -INF, INF, "Its centre relative to the ego's, forward."
    ),
    rel_y=FeatureInfo(
        "m", "ego", "position", -INF, INF, "Its centre relative to the ego's, to the left."
    ),
    rel_vx=FeatureInfo(
        "m/s",
        "ego",
        "speed",
        -INF,
        INF,
        "Its velocity (speed along its heading) minus the ego's, forward component.",
    ),
    rel_vy=FeatureInfo(
        "m/s",
        "ego",
        "speed",
        -INF,
        INF,
        "Its velocity (speed along its heading) minus the ego's, leftward component.",
    ),
    cos_rel_heading=FeatureInfo(
        "-", "ego", "unit_circle", -1.0, 1.0, "Cosine of its heading minus the ego's."
    ),
    sin_rel_heading=FeatureInfo(
        "-", "ego", "unit_circle", -1.0, 1.0, "Sine of its heading minus the ego's."
    ),
    speed=FeatureInfo("m/s", "vehicle", "speed", 0.0, INF, f"Its speed {_ABS}."),
    accel=FeatureInfo(
        "m/s^2",
        "vehicle",
        "accel",
        -INF,
        "max_accel",
        "Its acceleration as its own packet of this step shares it; 0 unless accel_known.",
    ),
    accel_known=FeatureInfo(
        "flag",
        "-",
        "flag",
        0.0,
        1.0,
        "Its own packet of this step arrived (a CAV, comm=True): accel, target_lane and the "
        "`intention` are its own.",
    ),
    length=FeatureInfo(
        "m", "vehicle", "size", 0.0, INF, "Body length (4.8 m with the default vehicle)."
    ),
    width=FeatureInfo(
        "m", "vehicle", "size", 0.0, INF, "Body width (2.0 m with the default vehicle)."
    ),
    connected=FeatureInfo(
        "flag", "-", "flag", 0.0, 1.0, "It is a CAV (it shares its state over V2V)."
    ),
    road=FeatureInfo("index", "-", "discrete", 0.0, "R-1", "Its road."),
    lane=FeatureInfo("index", "frenet", "discrete", 0.0, "L-1", "Its lane on its road."),
    target_lane=FeatureInfo(
        "index",
        "frenet",
        "discrete",
        0.0,
        "L-1",
        "Its target lane where accel_known, else its lane.",
    ),
    s=FeatureInfo(
        "m", "frenet", "road_position", -INF, INF, f"Its progress along its own road {_ABS}."
    ),
    d=FeatureInfo(
        "m", "frenet", "lateral", -INF, INF, f"Its offset from its road's lane 0 {_ABS}."
    ),
    in_junction=FeatureInfo(
        "flag", "-", "flag", 0.0, 1.0, "Its centre, as known, is inside the junction box."
    ),
    x=FeatureInfo("m", "world", "road_position", -INF, INF, f"Its centre, x {_ABS}."),
    y=FeatureInfo("m", "world", "road_position", -INF, INF, f"Its centre, y {_ABS}."),
    heading=FeatureInfo(
        "rad",
        "world",
        "heading",
        -INF,
        INF,
        "Its heading against the world x axis, not wrapped: its road's direction (in (-pi, pi]) "
        "turned by its steering, so near +-pi it may pass pi.",
    ),
    age=FeatureInfo(
        "s",
        "-",
        "age",
        0.0,
        "max_age",
        "How old the agent's knowledge of it is: 0 for own sensing and on the perfect channel, "
        "else the time since the packet it comes from was sent.",
    ),
)
"""What each feature of `obs["vehicles"]` is, in `VEHICLE_FEATURES` order (every feature is 0
in the rows of vehicles the agent does not know)."""

MAP_INFO = _info(
    MAP_FEATURES,
    rel_x=FeatureInfo(
        "m",
        "ego",
        "position",
        -INF,
        INF,
        "Lane node: the point of the lane's centre line nearest to the ego (within the road's "
        "ends), forward; junction node: the junction centre.",
    ),
    rel_y=FeatureInfo(
        "m", "ego", "position", -INF, INF, "The same point as rel_x, to the ego's left."
    ),
    cos_rel_heading=FeatureInfo(
        "-",
        "ego",
        "unit_circle",
        -1.0,
        1.0,
        "Cosine of the lane's driving direction minus the ego's heading; 1 for the junction.",
    ),
    sin_rel_heading=FeatureInfo(
        "-",
        "ego",
        "unit_circle",
        -1.0,
        1.0,
        "Sine of the lane's driving direction minus the ego's heading; 0 for the junction.",
    ),
    is_ego_lane=FeatureInfo("flag", "-", "flag", 0.0, 1.0, "The ego's road and lane."),
    is_target_lane=FeatureInfo("flag", "-", "flag", 0.0, 1.0, "The ego's road and target lane."),
    signal_green=FeatureInfo(
        "flag",
        "-",
        "flag",
        0.0,
        1.0,
        "The lane's road shows green (every lane of a road without a signal); 0 for the junction.",
    ),
    signal_yellow=FeatureInfo(
        "flag", "-", "flag", 0.0, 1.0, "The lane's road shows yellow; 0 for the junction."
    ),
    signal_red=FeatureInfo(
        "flag", "-", "flag", 0.0, 1.0, "The lane's road shows red; 0 for the junction."
    ),
    is_junction=FeatureInfo(
        "flag",
        "-",
        "flag",
        0.0,
        1.0,
        "The junction node (the last node, in scenarios with a junction).",
    ),
    lane=FeatureInfo(
        "index", "-", "discrete", 0.0, "L-1", "The lane's index on its road; 0 for the junction."
    ),
    road=FeatureInfo(
        "index", "-", "discrete", -1.0, "R-1", "The lane's road; -1 for the junction."
    ),
)
"""What each feature of `obs["map"]` is, in `MAP_FEATURES` order (lane nodes road by road,
lane by lane, then the junction node where there is one)."""


def num_map_nodes(road: RoadMap) -> int:
    """M, the number of map nodes `observe` builds on `road`: one per lane, plus the junction."""
    return int(road.num_lanes.sum()) + int(road.has_junction)


def ego_changing_lanes(obs: dict[str, torch.Tensor], lane_width: float, settled: float):
    """Which agents are still changing lanes, from their observation, [B, A] bool
    (`safecav.sim.actions.lane_change_under_way` of the ego features)."""
    ego = obs["ego"]
    return lane_change_under_way(
        ego[..., EGO["lane"]], ego[..., EGO["target_lane"]], ego[..., EGO["d"]], lane_width, settled
    )


def lane_nodes(road: RoadMap) -> tuple[torch.Tensor, torch.Tensor]:
    """Road and lane index of every lane node, [M_lanes] long each."""
    roads, lanes = [], []
    for r in range(road.num_roads):  # static geometry, once per scenario
        for lane in range(int(road.num_lanes[r])):
            roads.append(r)
            lanes.append(lane)
    dev = road.origin.device
    return torch.tensor(roads, device=dev), torch.tensor(lanes, device=dev)


def _to_ego_frame(vec: torch.Tensor, cos_h: torch.Tensor, sin_h: torch.Tensor) -> torch.Tensor:
    """Rotate world vectors [..., 2] into the ego frame given ego cos/sin heading [...]."""
    x, y = vec[..., 0], vec[..., 1]
    return torch.stack([cos_h * x + sin_h * y, -sin_h * x + cos_h * y], dim=-1)


def _vehicle_view(state: WorldState, received: Received | None, comm: bool) -> dict:
    """Per-vehicle fields as the agents know them, [B, V, N] each: V = 1 (every agent sees the
    true state, masked later by `known`) without a channel, V = A (what each agent received)
    with one."""
    if received is None:
        connected = state.role == ROLE_CAV
        fields = {
            "pos": state.pos,
            "heading": state.heading,
            "speed": state.speed,
            "accel": state.accel,
            "road": state.road,
            "lane": state.lane,
            "target_lane": state.target_lane,
            "s": state.s,
            "d": state.d,
            "length": state.length,
            "width": state.width,
            "connected": connected,
            "accel_known": connected & comm,
            "last_action": state.last_action,
        }
        return {k: v.unsqueeze(1) for k, v in fields.items()}
    vals = received.values
    col = CHANNEL_FIELDS
    # Adjacent columns are read as slices (views), not gathered.
    as_long = vals[..., col["road"] : col["last_action"] + 1].to(torch.long)
    road_id, lane, target, last = as_long.unbind(-1)
    return {
        "pos": vals[..., col["x"] : col["y"] + 1],
        "heading": vals[..., col["heading"]],
        "speed": vals[..., col["speed"]],
        "accel": vals[..., col["accel"]],
        "road": road_id,
        "lane": lane,
        "target_lane": target,
        "s": vals[..., col["s"]],
        "d": vals[..., col["d"]],
        "length": vals[..., col["length"]],
        "width": vals[..., col["width"]],
        "connected": (state.role == ROLE_CAV).unsqueeze(1) & received.known,
        "accel_known": received.shared,
        "last_action": last,
    }


def observe(
    state: WorldState,
    road: RoadMap,
    knowledge: Knowledge,
    road_signal: torch.Tensor,  # [B, R] signal state of each road's approach
    num_agents: int,
    comm: bool,
    time_scale: float,
    lanes: tuple[torch.Tensor, torch.Tensor],
    received: Received | None = None,
) -> dict[str, torch.Tensor]:
    """Build the observation dict (see docs/design.md "Observations") for every agent.

    Without a V2X channel (`received` None) every known vehicle is seen as it is; with one, as
    the agent received it (`safecav.sim.channel`), with the age of that knowledge in `age`.
    Built from a few large ops (the simulator is dispatch-bound): the per-vehicle features are
    stacked once per vehicle and broadcast over the agents, integer and boolean features are
    converted to float in one op each.
    """
    a = num_agents
    b, n = state.batch_size, state.num_vehicles
    dev = state.pos.device
    f32 = torch.float32
    known = knowledge.known
    ego_pos = state.pos[:, :a]  # [B, A, 2]
    ego_h = state.heading[:, :a]
    cos_h, sin_h = torch.cos(ego_h), torch.sin(ego_h)
    ego_road = state.road[:, :a]
    if road.has_junction:
        stop = road.stop_line_s[ego_road] - (state.s[:, :a] + 0.5 * state.length[:, :a])
        stop = torch.where(stop >= -0.5, stop.clamp(max=FAR), torch.full_like(stop, FAR))
    else:
        stop = torch.full_like(ego_h, FAR)
    view = _vehicle_view(state, received, comm)
    pos, heading = view["pos"], view["heading"]  # [B, V, N, 2], [B, V, N]
    in_junction = road.in_junction(pos)  # [B, V, N]
    accel_known = view["accel_known"]
    target_lane = torch.where(accel_known, view["target_lane"], view["lane"])
    # Integer and boolean per-vehicle features, converted to float together: [B, V, N, 6].
    discrete = torch.stack(
        [
            view["road"],
            view["lane"],
            target_lane,
            accel_known.long(),
            view["connected"].long(),
            in_junction.long(),
        ],
        dim=-1,
    ).to(f32)
    d_road, d_lane, d_target_known, d_ak, d_conn, d_junc = discrete.unbind(-1)
    ego_discrete = torch.stack(
        [
            ego_road,
            state.lane[:, :a],
            state.target_lane[:, :a],
            road_signal.gather(1, ego_road),
            road.in_junction(ego_pos).long(),
        ],
        dim=-1,
    ).to(f32)
    ego = torch.stack(
        [
            ego_pos[..., 0],
            ego_pos[..., 1],
            state.speed[:, :a],
            cos_h,
            sin_h,
            state.accel[:, :a],
            state.steering[:, :a],
            ego_discrete[..., 0],
            ego_discrete[..., 1],
            ego_discrete[..., 2],
            road.num_lanes[ego_road].to(f32),
            state.s[:, :a],
            state.d[:, :a],
            ego_discrete[..., 3],
            stop,
            ego_discrete[..., 4],
            state.alive[:, :a].to(f32),
            (state.time / time_scale).unsqueeze(1).expand(b, a),
        ],
        dim=-1,
    )
    # Vehicles, relative to each agent: 6 relative features [B, A, N, 6], then the features
    # of the vehicle itself [B, V, N, 16] broadcast over the agents.
    rel = pos - ego_pos.unsqueeze(2)  # [B, A, N, 2]
    c1, s1 = cos_h.unsqueeze(2), sin_h.unsqueeze(2)
    vel = view["speed"].unsqueeze(-1) * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    ego_vel = state.speed[:, :a].unsqueeze(-1) * torch.stack([cos_h, sin_h], -1)
    rel_v = vel - ego_vel.unsqueeze(2)
    dh = heading - ego_h.unsqueeze(2)
    rx, ry, vx, vy = rel[..., 0], rel[..., 1], rel_v[..., 0], rel_v[..., 1]
    relative = torch.stack(
        [
            c1 * rx + s1 * ry,
            -s1 * rx + c1 * ry,
            c1 * vx + s1 * vy,
            -s1 * vx + c1 * vy,
            torch.cos(dh),
            torch.sin(dh),
        ],
        dim=-1,
    )
    age = torch.zeros_like(known, dtype=f32) if received is None else received.age
    own = torch.stack(
        [
            view["speed"],
            view["accel"] * accel_known,
            d_ak,
            view["length"],
            view["width"],
            d_conn,
            d_road,
            d_lane,
            d_target_known,
            view["s"],
            view["d"],
            d_junc,
            pos[..., 0],
            pos[..., 1],
            heading,
        ],
        dim=-1,
    )
    own = own.expand(b, a, n, own.shape[-1])
    vehicles = torch.cat([relative, own, age.unsqueeze(-1)], dim=-1)
    vehicles = vehicles * known.unsqueeze(-1)
    intention = torch.where(accel_known & known, view["last_action"], NO_INTENTION)
    # Map nodes: every lane (nearest centre-line point to the ego) and the junction.
    lane_road, lane_idx = lanes
    s_on = ((ego_pos.unsqueeze(2) - road.origin[lane_road]) * road.direction[lane_road]).sum(-1)
    s_on = torch.minimum(s_on.clamp(min=0.0), road.length[lane_road])  # [B, A, M]
    pts = road.cartesian(
        s_on, road.lane_offset(lane_idx).expand_as(s_on), lane_road.expand_as(s_on)
    )
    pts_e = _to_ego_frame(pts - ego_pos.unsqueeze(2), c1, s1)
    lane_h = road.heading[lane_road] - ego_h.unsqueeze(2)
    is_ego = (lane_road == ego_road.unsqueeze(2)) & (lane_idx == state.lane[:, :a].unsqueeze(2))
    is_tgt = (lane_road == ego_road.unsqueeze(2)) & (
        lane_idx == state.target_lane[:, :a].unsqueeze(2)
    )
    lane_signal = road_signal[:, lane_road]  # [B, M]
    lane_signal = lane_signal.unsqueeze(1).expand(b, a, -1)
    m = lane_road.shape[0]
    zeros = torch.zeros(b, a, m, device=dev)
    map_nodes = torch.stack(
        [
            pts_e[..., 0],
            pts_e[..., 1],
            torch.cos(lane_h),
            torch.sin(lane_h),
            is_ego.to(f32),
            is_tgt.to(f32),
            (lane_signal == 0).to(f32),
            (lane_signal == 1).to(f32),
            (lane_signal == 2).to(f32),
            zeros,
            lane_idx.to(f32).expand(b, a, m),
            lane_road.to(f32).expand(b, a, m),
        ],
        dim=-1,
    )
    if road.has_junction:
        cx, cy = road.junction_center
        jc = torch.tensor([cx, cy], device=dev) - ego_pos  # [B, A, 2]
        jc_e = _to_ego_frame(jc, cos_h, sin_h)
        junction = torch.zeros(b, a, 1, len(MAP_FEATURES), device=dev)
        junction[..., 0, MAP["rel_x"]] = jc_e[..., 0]
        junction[..., 0, MAP["rel_y"]] = jc_e[..., 1]
        junction[..., 0, MAP["cos_rel_heading"]] = 1.0
        junction[..., 0, MAP["is_junction"]] = 1.0
        junction[..., 0, MAP["road"]] = -1.0
        map_nodes = torch.cat([map_nodes, junction], dim=2)
    map_mask = torch.ones(map_nodes.shape[:3], dtype=torch.bool, device=dev)
    return {
        "ego": ego,
        "vehicles": vehicles,
        "known": known,
        "source": knowledge.source,
        "intention": intention,
        "age": age * known,
        "shared_age": age * 0.0 if received is None else received.shared_age,
        "heard": torch.zeros_like(known) if received is None else received.heard,
        "radar_age": (
            torch.full(
                (b, a),
                0.0 if comm and road.radar_position is not None else UNKNOWN_AGE,
                device=dev,
            )
            if received is None
            else received.radar_age
        ),
        "map": map_nodes,
        "map_mask": map_mask,
    }

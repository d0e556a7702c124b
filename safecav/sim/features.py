"""What an observation holds, declared once: the feature names of the ego, vehicle and map
tables, their indices, and what each feature is (unit, frame, kind of quantity, bounds).

`safecav.sim.observation` builds the tensors in this order; `safecav.envs.spaces` turns the
descriptions into the env's observation spec, and docs/observation.md is generated from them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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

"""The shield's settings: `ShieldConfig`, its named presets and the shield modes of an env."""

from __future__ import annotations

from dataclasses import dataclass

from safecav.config import ConfigError, require

SHIELD_MODES = ("off", "mask", "filter")
"""Values of an env's `shield`: off: no shield; mask: the paper, unsafe actions are removed;
filter: also apply the QP's corrected acceleration."""

ENV_SHIELD_MODES = tuple(mode for mode in SHIELD_MODES if mode != "off")
"""Values of `Shield.mode`: the shield modes of an env that has a shield."""

FALLBACKS = ("full-brake", "least-violating")
"""Values of ShieldConfig.fallback."""

CAV_PROTOCOLS = ("responsibility", "worst-case", "last-shared")
"""Values of ShieldConfig.cav_protocol."""

CROSSING_REARS = ("clear", "brake")
"""Values of ShieldConfig.crossing_rear and phantom_rear."""

REAR_VEHICLES = ("responsible", "worst-case")
"""Values of ShieldConfig.rear_vehicles."""


@dataclass(frozen=True)
class ShieldConfig:
    """Constants of the shield (defaults chosen by benchmarks/shield_sweep.py)."""

    c1: float = 0.5
    """Reaction-time coefficient of the safety distances, c1 v [s]."""
    c2: float = 1.0
    """Weight of the hard-braking term (difference of braking distances) [-]."""
    buffer: float = 1.0
    """Constant buffer D of the safety distances, between bumpers [m]."""
    gamma: float = 1.0
    """Class-K gain: h may shrink by at most gamma * dt * h per step [1/s]; gamma * dt <= 1."""
    far_lane: bool = True
    """Lane changes also check the vehicles of the lane beyond the target (the paper)."""
    phantoms: bool = True
    """At a junction, assume a vehicle at the nearest unseen point of every crossing lane."""
    range_phantoms: bool = True
    """Assume a standing vehicle just beyond the edge of what the ego knows of each lane of its
    road (its sensor range, chained with the linked CAVs' with communication)."""
    phantom_speed: float | None = None
    """Speed of the assumed hidden vehicles, towards the junction [m/s]; None: at each point
    the fastest speed a vehicle of the scenario can have there (its fastest spawn, then full
    throttle from the farthest spawn point; `context.fastest_speed`)."""
    phantom_spacing: float = 2.0
    """Spacing of the points where hidden vehicles are looked for along each lane [m]."""
    trust_red_stop: bool = True
    """Trust an unconnected crossing vehicle standing before its stop line at red to stay there.
    An assumption, not a worst case: against a car standing at its line that may launch at any
    moment no CAV can cross from standstill in front of it (both start from rest, and the other
    has the shorter way), so without it a CAV that once stops before the junction waits there
    for the rest of the episode (the intersection's return falls by 60-80%, docs/benchmarks.md).
    A red-light runner that starts from standstill (`hazard_start="standstill"`) breaks it: 1
    shielded random episode in 100 ended in a collision (tests/safety/test_safety_red_runner.py).
    `shield_preset="strict"` does not trust."""
    cav_protocol: str = "responsibility"
    """How a connected vehicle's rows treat what it decides at the same moment as the ego
    (`CAV_PROTOCOLS`): "responsibility": a connected vehicle in front may make its emergency
    stop (full brake); one behind keeps the pair's barrier itself (its shield checks the ego as
    a front vehicle at full brake, for every action), so the ego drops that row unless its own
    lane change brings the vehicle in; "worst-case": full brake in front, full throttle behind;
    "last-shared": the acceleration it shared in the previous step (the paper)."""
    rear_vehicles: str = "responsible"
    """Who keeps the gap to a vehicle behind the ego in its lanes (`REAR_VEHICLES`):
    "responsible": that vehicle does, as the rule of Responsibility-Sensitive Safety (RSS) has
    it (a car must not hit the car in front; the front car may brake up to its full brake): the
    ego drops the rear row while it keeps its lane, and keeps rear rows only against vehicles
    its own lane change brings in (it cuts in, so it must leave them a safe gap) and at
    crossings. An assumption about the other drivers, not a worst case: the scenarios'
    unconnected cars follow an IDM gap rule that keeps it (docs/price_of_safety.md measures
    the collisions). A CAV behind keeps it provably (`cav_protocol`). "worst-case": the ego
    keeps a rear row against every unconnected vehicle behind at its full throttle, which no
    control of the ego can always meet (a car standing behind a standing car is then in a
    permanent emergency)."""
    crossing_rear: str = "clear"
    """What lets the ego go first at a crossing (`CROSSING_REARS`): "clear": the ego must
    clear the other's path before the other could reach it at full throttle, never braking
    (the red-light runner's worst case; `junction.clearing_rows`); "brake": the paper's rear
    barrier h_b = gap - D_l, which assumes the other can and will brake behind the ego."""
    phantom_rear: str = "brake"
    """The same for the assumed hidden vehicles (phantoms) at a junction: "brake" (the paper's
    h_b: a hidden car is one that will brake behind the ego once it can see it) or "clear" (a
    hidden car may be a red-light runner). An assumption by default, like `trust_red_stop`:
    against a runner at the fastest speed just beyond what the CAV sees, a CAV that once stops
    before the junction can never clear in time (the intersection's return falls by about
    70%); a runner becomes a known vehicle, with "clear" rows, once it is seen.
    `shield_preset="strict"` assumes the worst."""
    fallback: str = "least-violating"
    """Control of an agent without a safe action: "full-brake" (the paper's emergency stop) or
    "least-violating" (the acceleration, full brake to none, that breaks no front row more
    than full braking would and the rear rows least; `fallback.py`). Near crossing traffic it
    brakes fully, unless the ego is going first at a crossing ("clear" rows): then it may
    accelerate up to full throttle to clear, as far as the rows in front allow."""
    hidden_speed: float | None = 30.0
    """Fastest speed of a vehicle hidden behind the ego [m/s], a stated assumption (the road's
    speed limit; the scenarios' unconnected cars want at most 30 m/s): a lane change assumes one
    at the nearest point of its target lane behind the ego that its own sensors cannot see
    (`relevant.hidden_rear_rows`), and must leave it a safe gap. None: no vehicle is assumed
    behind (the earlier versions: a CAV pulling out of a queue without V2X cut in front of a
    fast CAV the car behind it hid)."""
    pull_out: bool = True
    """A slow car behind a standing one may pull out into the next lane: that car's front row
    is a 2-D swept-box check of the path the tracker steers (`pullout.py`) for the actions
    heading for a lane it does not occupy."""
    fresh_rows: bool = True
    """Vehicles a lane change newly brings in must be safe after the step (h(x_{t+1}) >= 0),
    not only approached at the CBF's rate."""
    stopped_speed: float = 0.5
    """Speed below which a vehicle counts as standing [m/s]."""
    drift_offset: float = 0.3
    """How near the ego's body must come to a lane for the ego to check the vehicles ahead in
    it [m] (other bodies occupy every lane they reach into)."""
    drift_time: float = 2.0
    """Horizon of the lateral sweep that shows a vehicle moving into the next lane [s]."""
    tol: float = 1e-6
    """Tolerance of the QP's feasibility test [m/s^2]."""

    def validate(self) -> None:
        for name, off in (
            ("phantom_speed", "derived from the scenario"),
            ("hidden_speed", "no hidden vehicle behind"),
        ):
            value = getattr(self, name)
            require(
                value is None
                or (isinstance(value, (int, float)) and not isinstance(value, bool) and value >= 0),
                name,
                f"must be None ({off}) or a number >= 0, got {value!r}",
            )
        for name in (
            "c1",
            "c2",
            "buffer",
            "gamma",
            "phantom_spacing",
            "stopped_speed",
            "drift_offset",
            "drift_time",
            "tol",
        ):
            value = getattr(self, name)
            require(
                isinstance(value, (int, float)) and not isinstance(value, bool),
                name,
                f"must be a number, got {value!r}",
            )
        for name in ("c1", "c2", "buffer", "stopped_speed", "drift_time", "tol"):
            require(getattr(self, name) >= 0, name, "must be non-negative")
        for name in ("gamma", "phantom_spacing", "drift_offset"):
            require(getattr(self, name) > 0, name, "must be positive")
        require(
            self.fallback in FALLBACKS,
            "fallback",
            f"must be one of {', '.join(FALLBACKS)}, got {self.fallback!r}",
        )
        require(
            self.crossing_rear in CROSSING_REARS,
            "crossing_rear",
            f"must be one of {', '.join(CROSSING_REARS)}, got {self.crossing_rear!r}",
        )
        require(
            self.phantom_rear in CROSSING_REARS,
            "phantom_rear",
            f"must be one of {', '.join(CROSSING_REARS)}, got {self.phantom_rear!r}",
        )
        require(
            self.rear_vehicles in REAR_VEHICLES,
            "rear_vehicles",
            f"must be one of {', '.join(REAR_VEHICLES)}, got {self.rear_vehicles!r}",
        )
        require(
            self.cav_protocol in CAV_PROTOCOLS,
            "cav_protocol",
            f"must be one of {', '.join(CAV_PROTOCOLS)}, got {self.cav_protocol!r}",
        )
        for name in (
            "far_lane",
            "phantoms",
            "range_phantoms",
            "trust_red_stop",
            "fresh_rows",
            "pull_out",
        ):
            require(isinstance(getattr(self, name), bool), name, "must be True or False")


def shield_preset(name: str) -> ShieldConfig:
    """The ShieldConfig of preset `name` (one of SHIELD_PRESETS); fields can be overridden after.

    "safecav": this project's shield (worst cases for what is unseen or not yet decided, with
    two stated assumptions: a hidden crossing car brakes for the CAV once it can see it, and a
    car standing at its red light stays).
    "strict": the same without those two assumptions (every crossing car, seen or assumed, may
    be a red-light runner at any moment); sound against a runner that starts from standstill,
    but a CAV that stops before a junction then waits there.
    "paper": the paper's shield only: its barriers and QP over detected and shared vehicles, none
    of this project's extra assumptions (no phantom vehicles, no lateral drift sweep, no fresh
    lane-change rows, no vehicles assumed beyond sensor range; the accelerations connected
    vehicles shared in the previous step are trusted, so are cars waiting at red; the ego goes
    first at a crossing when the other could still brake behind it; no safe action: the
    emergency stop).
    """
    if name not in SHIELD_PRESETS:
        raise ConfigError(f"shield_preset must be one of {', '.join(SHIELD_PRESETS)}, got {name!r}")
    return SHIELD_PRESETS[name]


SHIELD_PRESETS: dict[str, ShieldConfig] = {
    "safecav": ShieldConfig(),
    "strict": ShieldConfig(phantom_rear="clear", trust_red_stop=False, rear_vehicles="worst-case"),
    "paper": ShieldConfig(
        phantoms=False,
        range_phantoms=False,
        drift_time=0.0,
        cav_protocol="last-shared",
        rear_vehicles="worst-case",
        crossing_rear="brake",
        phantom_rear="brake",
        fallback="full-brake",
        fresh_rows=False,
        pull_out=False,
        hidden_speed=None,
        trust_red_stop=True,
    ),
}
"""Named shield configurations, see `shield_preset`."""

"""The CBF-QP safety shield (paper Section IV.B, Algorithm 2), batched over [B, A, K].

For every agent and candidate action: the admissible accelerations of the action's band, the
barrier rows of the action's relevant vehicles (`relevant.py`), the discrete CBF condition as
linear rows (`barriers.py`) and the exact scalar QP (`qp.py`). An action is safe when its QP is
feasible and the action is available; an agent with no safe action makes an emergency stop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from safecav.config import ConfigError, require
from safecav.safety.bands import BandTable, action_bands
from safecav.safety.barriers import (
    BIG,
    BarrierParams,
    Rows,
    band_terms,
    block_slopes,
    row_terms,
)
from safecav.safety.context import RadarView, fastest_speed, full_brake, full_throttle
from safecav.safety.fallback import ExitCheck, exit_check, least_violating
from safecav.safety.phantoms import SightMemory, empty_sight
from safecav.safety.qp import RowBounds, solve_bounds
from safecav.safety.relevant import Geometry, Setting, all_rows
from safecav.sim.features import EGO
from safecav.sim.observation import ego_changing_lanes

FALLBACKS = ("full-brake", "least-violating")
"""Values of ShieldConfig.fallback."""

CAV_PROTOCOLS = ("responsibility", "worst-case", "last-shared")
"""Values of ShieldConfig.cav_protocol."""

CROSSING_REARS = ("clear", "brake")
"""Values of ShieldConfig.crossing_rear and phantom_rear."""

REAR_VEHICLES = ("responsible", "worst-case")
"""Values of ShieldConfig.rear_vehicles."""

ROW_KINDS = ("vehicle", "road phantom", "crossing vehicle", "junction phantom")
"""Kinds of barrier row, by their columns (see `Shield.row_labels`): a vehicle on the ego's
road, an assumed vehicle of a lane of the ego's road (in front: standing beyond what the ego
knows of the lane; behind: hidden from its sensors in a lane change's target lane), a
crossing vehicle and the assumed hidden vehicle of a crossing lane."""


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
    shielded random episode in 100 ended in a collision (tests/test_safety_red_runner.py).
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


@dataclass
class ShieldResult:
    """The shield's verdict for one step; K = the policy actions (emergency stop excluded)."""

    feasible: torch.Tensor  # [B, A, K] bool, the action's CBF-QP is feasible
    safe: torch.Tensor  # [B, A, K] bool, available and the control the env applies meets every
    # row: in mask mode the nominal control (= nominal_safe), in filter mode u (= feasible)
    u: torch.Tensor  # [B, A, K] optimal acceleration [m/s^2], nan where infeasible
    binding: torch.Tensor  # [B, A, K] long, binding (or emptying) row; -1: none / a bound
    emergency: torch.Tensor  # [B, A] bool, no safe action: emergency stop
    h_min: torch.Tensor  # [B, A] smallest h over the agent's relevant vehicles now [m] (inf: none)
    interventions: torch.Tensor  # [B, A] long, available actions the shield removed
    u_nominal: torch.Tensor  # [B, A, K] the action's nominal acceleration [m/s^2]
    nominal_safe: torch.Tensor  # [B, A, K] bool, safe and its nominal control meets every row
    emergency_feasible: torch.Tensor  # [B, A] bool, even full braking meets every row
    fallback_u: torch.Tensor  # [B, A] least-violating acceleration of an emergency [m/s^2]
    # (nan where the agent has a safe action)
    fallback_violation: torch.Tensor  # [B, A] its violation of the rows, summed [m] (0: none)
    rows: tuple[Rows, Rows]  # the front and rear rows (for `Shield.exits`)
    speed: torch.Tensor  # [B, A] ego speed the rows were built at [m/s]
    sight: SightMemory | None = None  # what each agent remembers of the junction's lanes for
    # its next step (`phantoms.phantoms`; None without junction phantoms)


class Shield:
    """Batched CBF-QP safety checking for a `BatchedEnv`.

    Reads the road, the action table, the vehicle and sensing constants of `env` once, and
    `env.comm` at every call (it decides whether the roadside radar's view counts); about the
    other vehicles it uses only the agents' observations.
    """

    def __init__(self, config: ShieldConfig, env: Any):
        config.validate()
        dt = env.config.dt
        require(config.gamma * dt <= 1.0, "gamma", f"gamma * dt must be <= 1, i.e. <= {1 / dt:g}")
        self.config = config
        self.env = env
        vp = env.config.vehicle
        n = env.config.substeps
        self.params = BarrierParams(
            c1=config.c1,
            c2=config.c2,
            buffer=config.buffer,
            a_max=vp.max_decel,
            dt=dt,
            kappa=(n - 1) / (2 * n),
        )
        self.num_actions = env.num_actions
        # Lane-change group of every action and of the emergency stop (index K): 0 keep lane,
        # 1 left, 2 right; an action's rows are its group's.
        self._group = torch.remainder(env.actions.lane_delta, 3)
        if config.phantom_speed is None:
            spawn_speed, spawn_s = env.scenario.spawn_bounds()

            def speed_at(road: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
                return fastest_speed(vp, spawn_speed[road], spawn_s[road], s)
        else:

            def speed_at(road: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
                return torch.full_like(s, float(config.phantom_speed))

        self._geometry = Geometry.build(env.road, config.phantom_spacing, speed_at)
        self.same_road_columns = env.num_vehicles + (
            env.road.max_lanes if config.range_phantoms else 0
        )
        """Row columns J of the ego's road (its vehicles, then the range phantoms per lane);
        crossing vehicles and junction phantoms follow."""
        kinds = [0] * env.num_vehicles + [1] * (self.same_road_columns - env.num_vehicles)
        if env.road.has_junction:
            kinds += [2] * env.num_vehicles
            if config.phantoms:
                kinds += [3] * int(self._geometry.points.shape[0])
        self._column_kind = torch.tensor(kinds, dtype=torch.long, device=env.device)
        """The `ROW_KINDS` index of every row column, [J]."""
        self._bands = BandTable.build(env.actions, vp)
        self._clear_accel = self._clearing_accel() if env.road.has_junction else None
        self._settings: dict[tuple[bool, int], Setting] = {}
        self._setting()  # built outside any compiled region (the setting holds Python values)

    def _clear_columns(self) -> slice | None:
        """Row columns of the "clear" rows (crossing vehicles, phantoms), None: none."""
        start = self.same_road_columns
        mid = start + self.env.num_vehicles
        known, hidden = self.config.crossing_rear == "clear", self.config.phantom_rear == "clear"
        if not self.env.road.has_junction or not (known or hidden):
            return None
        if not self.config.phantoms:
            hidden = False
        return slice(start if known else mid, None if hidden else mid)

    def _clearing_accel(self) -> torch.Tensor | None:
        """Per road [R]: an acceleration the ego can always command until it has left the
        junction box, for the "clear" crossing rows [m/s^2]: the top keep-lane action's nominal
        acceleration at the fastest speed a vehicle of the scenario can have at the box's exit
        (its fastest spawn, then full throttle; the nominal only falls with speed), never
        below 0. None with the "brake" rows."""
        if "clear" not in (self.config.crossing_rear, self.config.phantom_rear):
            return None
        env, vp = self.env, self.env.config.vehicle
        # The rows bound the ego's acceleration through its one-step travel v dt + kappa u dt^2;
        # with one sub-step kappa = 0 and the travel says nothing about u.
        require(
            env.config.substeps >= 2,
            "substeps",
            'must be >= 2 for "clear" crossing rows (or set crossing_rear and phantom_rear to '
            '"brake")',
        )
        road = env.road
        spawn_speed, spawn_s = env.scenario.spawn_bounds()
        exit_s = road.junction_entry_s + 2.0 * road.junction_half_size
        v_top = fastest_speed(vp, spawn_speed.to(exit_s.dtype), spawn_s.to(exit_s.dtype), exit_s)
        _, _, nominal = action_bands(self._bands, vp, v_top)  # [K+1, R]
        keep = (self._group[: self.num_actions] == 0).unsqueeze(-1)
        best = torch.where(keep, nominal[: self.num_actions], -torch.inf).amax(0)
        return best.clamp(min=0.0)

    def _setting(self) -> Setting:
        """The row builders' setting, built once per (comm, channel) of the env: Python values
        only, so that a compiled shield reads no tensor to build it."""
        env = self.env
        key = (bool(env.comm), id(env.channel))
        if key not in self._settings:
            self._settings[key] = self._build_setting()
        return self._settings[key]

    def _radar_view(self) -> RadarView | None:
        """How the radar's last view ages over the env's channel (None: no channel or no
        radar); a `v2x_max_age` too short for it is refused (see `RadarView`)."""
        env = self.env
        if env.channel is None or env.road.radar_position is None:
            return None
        ch, cfg = env.channel, env.config
        view = RadarView.build(self._geometry, cfg.vehicle, cfg.dt, cfg.substeps, ch.max_age)
        if ch.max_age + 1e-6 < view.vanish_time(cfg.dt):
            steps = RadarView.build(self._geometry, cfg.vehicle, cfg.dt, cfg.substeps, 60.0)
            need = steps.vanish_time(cfg.dt)
            raise ConfigError(
                f"v2x_max_age must be at least {need:.1f} s in {env.scenario.name} with the "
                f"shield (got {ch.max_age}): what the roadside radar saw empty may fill from "
                f"upstream, and its last view must have shrunk to nothing by the time the "
                "vehicles it reported are forgotten"
            )
        return view

    def _build_setting(self) -> Setting:
        env, c = self.env, self.config
        return Setting(
            road=env.road,
            vehicle=env.config.vehicle,
            params=self.params,
            gamma_dt=c.gamma * env.config.dt,
            substeps=env.config.substeps,
            sensor_range=env.config.sensor_range,
            comm_range=env.config.comm_range,
            vehicle_occlusion=env.config.sensing.vehicle_occlusion,
            occluder_radius_factor=env.config.sensing.occluder_radius_factor,
            comm=bool(env.comm),
            channel=env.channel,
            far_lane=c.far_lane,
            phantoms=c.phantoms,
            range_phantoms=c.range_phantoms,
            trust_red_stop=c.trust_red_stop,
            cav_protocol=c.cav_protocol,
            rear_vehicles=c.rear_vehicles,
            crossing_rear=c.crossing_rear,
            phantom_rear=c.phantom_rear,
            clear_accel=self._clear_accel,
            fresh_rows=c.fresh_rows,
            control=env.config.control,
            pull_out=c.pull_out,
            hidden_speed=c.hidden_speed,
            stopped_speed=c.stopped_speed,
            drift_offset=c.drift_offset,
            drift_time=c.drift_time,
            geometry=self._geometry,
            radar_view=self._radar_view(),
        )

    def qp_data(
        self, obs: dict[str, torch.Tensor], sight: SightMemory | None = None
    ) -> dict[str, Any]:
        """The QPs of every agent and action incl. the emergency stop (index K).

        Tensors are laid out with the lane-change group G or the action K+1 first (broadcasts
        over a leading dimension are cheap on a CPU). All rows of a block share their
        coefficient of u for a given action, so each block's rows reduce to their smallest
        right-hand side per group before the actions are looked at: the rows of every action
        are never built (`export_qps` builds them). Keys: front, rear (`Rows` blocks,
        broadcastable to [G, B, A, J]), terms_front, terms_rear (`RowTerms` [G, B, A, J]),
        lb, ub, u_nom, slope, t0, delta ([K+1, B, A]), `sol` (`IntervalSolution` [K+1, B, A])
        and `sight`, the sight memory to hand on (None without junction phantoms). `sight` is
        the last step's memory (`ShieldResult.sight`; None: nothing remembered).
        """
        front, rear, sight_next = all_rows(obs, self._setting(), sight)
        v = obs["ego"][..., EGO["speed"]]  # [B, A]
        p = self.params
        vb = v.unsqueeze(0).unsqueeze(-1)  # [1, B, A, 1]
        t_front = row_terms(front, vb, p, front=True)
        t_rear = row_terms(rear, vb, p, front=False)
        vp, dt = self.env.config.vehicle, p.dt
        changing = ego_changing_lanes(obs, self.env.road.lane_width, self.env.config.lane_settled)
        low, high, nominal = action_bands(self._bands, vp, v, changing)  # [K+1, B, A]
        # Speed cannot go negative: anything below -v/dt stops the car within the step, which
        # the QP's variable (the step's mean acceleration) expresses as -v/dt.
        lb = torch.maximum(low, -v / dt)
        ub = torch.maximum(high, lb)
        u_nom = torch.minimum(torch.maximum(nominal, lb), ub)
        slope, t0, delta = band_terms(v, lb, ub, dt)
        g_front, g_rear, g_gap_front, g_gap_rear = block_slopes(slope, p)
        cq = p.c2 / (2.0 * p.a_max)
        j = t_front.c.shape[-1]
        grp = self._group

        c_f, row_f = t_front.c.min(-1)  # [G, B, A]
        c_r, row_r = t_rear.c.min(-1)
        gap_f, gap_row_f = t_front.h_gap.min(-1)
        gap_r, gap_row_r = t_rear.h_gap.min(-1)
        # From groups to actions in one gather per dtype: [G, 4, B, A] -> [K+1, 4, B, A].
        vals = torch.stack([c_f, c_r, gap_f, gap_r], 1).index_select(0, grp)
        rows = torch.stack([row_f, row_r + j, gap_row_f + 2 * j, gap_row_r + 3 * j], 1)
        rows = rows.index_select(0, grp)
        upper = (vals[:, 0] - cq * (t0 + delta)) / g_front  # [K+1, B, A]
        lower = (vals[:, 1] + cq * t0) / g_rear
        gap_upper = vals[:, 2] * (1.0 / g_gap_front)
        gap_lower = vals[:, 3] * (1.0 / g_gap_rear)
        bounds = RowBounds(
            lower=torch.maximum(lower, gap_lower),
            lower_row=torch.where(gap_lower > lower, rows[:, 3], rows[:, 1]),
            upper=torch.minimum(upper, gap_upper),
            upper_row=torch.where(gap_upper < upper, rows[:, 2], rows[:, 0]),
            zero_ok=None,
            zero_row=None,
        )
        sol = solve_bounds(bounds, lb, ub, u_nom, self.config.tol)
        return {
            "front": front,
            "rear": rear,
            "terms_front": t_front,
            "terms_rear": t_rear,
            "lb": lb,
            "ub": ub,
            "u_nom": u_nom,
            "slope": slope,
            "t0": t0,
            "delta": delta,
            "sol": sol,
            "sight": sight_next,
        }

    def empty_sight(self, batch: int) -> SightMemory | None:
        """The sight memory at the start of `batch` episodes (None without junction
        phantoms)."""
        if not (self.env.road.has_junction and self.config.phantoms):
            return None
        lanes = int(self._geometry.points.shape[0])
        return empty_sight(batch, self.env.num_agents, lanes, self.env.device)

    def row_labels(self) -> list[str]:
        """What each of the 4J exported rows (and `binding` index) stands for."""
        road = self.env.road
        block = [f"vehicle {i}" for i in range(self.env.num_vehicles)]
        if self.config.range_phantoms:
            # (In front: beyond what the ego knows of the lane; behind: hidden from its sensors.)
            block += [f"unseen vehicle on lane {lane}" for lane in range(road.max_lanes)]
        if road.has_junction:
            block += [f"crossing vehicle {i}" for i in range(self.env.num_vehicles)]
            if self.config.phantoms:
                geo = self._geometry
                block += [
                    f"phantom on road {int(r)} lane {int(lane)}"
                    for r, lane in zip(geo.lane_road, geo.lane_index, strict=True)
                ]
        return [
            f"{barrier} {role} {what}"
            for barrier in ("paper", "gap")
            for role in ("front", "rear")
            for what in block
        ]

    def solve(
        self,
        obs: dict[str, torch.Tensor],
        available: torch.Tensor,
        sight: SightMemory | None = None,
    ) -> ShieldResult:
        """Safety checking (Algorithm 2) for `obs` and `available` [B, A, K] bool; `sight` is
        the sight memory of the last step of the same episodes (`ShieldResult.sight`; None:
        nothing remembered, as at an episode's start)."""
        data = self.qp_data(obs, sight)
        sol = data["sol"]
        k = self.num_actions

        def out(x: torch.Tensor) -> torch.Tensor:  # [K+1, B, A] -> [B, A, K]
            return x[:k].permute(1, 2, 0).contiguous()

        alive = obs["ego"][..., EGO["alive"]] > 0.5
        feasible = out(sol.feasible)
        available = available.to(torch.bool)
        u = out(sol.u)
        u_nom = out(data["u_nom"])
        nominal_ok = (u - u_nom).abs() <= self.config.tol  # u = u_nom clipped; nan: infeasible
        # Executed = verified: mask mode carries out the action's nominal control, so the action
        # is safe only where that control meets every row; filter mode carries out u.
        checked = nominal_ok if self.env.shield_mode == "mask" else feasible
        safe = checked & available
        # Smallest barrier over the keep-lane group's real vehicles (penalties mark the others).
        h_min = None
        for block in ("front", "rear"):
            rows, terms = data[block], data["terms_" + block]
            h = torch.minimum(terms.h_now[0], terms.h_gap_now[0]) + rows.pen[0]
            if not isinstance(rows.phantom, float):
                h = h + BIG * rows.phantom[0]
            h = h.amin(-1)
            h_min = h if h_min is None else torch.minimum(h_min, h)
        h_min = torch.where(h_min < 0.5 * BIG, h_min, float("inf"))
        emergency = alive & ~safe.any(-1)
        v = obs["ego"][..., EGO["speed"]]
        fallback_u, fallback_violation = self._fallback(data, emergency, v)
        return ShieldResult(
            feasible=feasible,
            safe=safe,
            u=u,
            binding=out(sol.binding),
            emergency=emergency,
            h_min=h_min,
            interventions=(available & ~safe).sum(-1),
            u_nominal=u_nom,
            nominal_safe=feasible & available & nominal_ok,
            emergency_feasible=sol.feasible[k],
            fallback_u=fallback_u,
            fallback_violation=fallback_violation,
            rows=(data["front"], data["rear"]),
            speed=v,
            sight=data["sight"],
        )

    def _fallback(
        self, data: dict[str, Any], emergency: torch.Tensor, v: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Least-violating keep-lane acceleration of the agents in an emergency, [B, A] each."""
        if torch.compiler.is_compiling():
            # Fixed shapes for the compiled step: every agent, kept where in an emergency. An
            # agent's value depends on its own rows only, so it equals the gathered one.
            def pick(x: torch.Tensor) -> torch.Tensor:
                return x
        else:
            # Eager: only the agents in an emergency (a few per step).
            idx = emergency.nonzero(as_tuple=True)
            if idx[0].numel() == 0:
                return torch.full_like(v, float("nan")), torch.zeros_like(v)

            def pick(x: torch.Tensor) -> torch.Tensor:
                return x[idx]

        vp, dt = self.env.config.vehicle, self.params.dt
        ve = pick(v)
        lb = torch.maximum(full_brake(vp, ve), -ve / dt)
        # The fallback slows down or holds its speed: measured at the intersection with the
        # paper's rear barrier, accelerating to stay ahead of a crossing car's worst case drove
        # cars into the junction in front of the red-light runner (docs/benchmarks.md).
        ub = torch.maximum(torch.zeros_like(ve), lb)
        if self.config.fallback == "full-brake":
            ub = lb
        else:
            # Near crossing traffic (a real or an assumed crossing vehicle has a row), stopping
            # short of the conflict zone is the one recoverable option: braking less to spare
            # a car behind drove cars into the red-light runner's path (docs/benchmarks.md).
            # Unless the ego goes first ("clear" rows): then braking stops it in the other's
            # path, and it may accelerate to clear as far as the rows in front allow.
            near = {}
            for block in ("front", "rear"):
                valid = data[block].valid[..., self.same_road_columns :]
                if valid.shape[-1]:
                    near[block] = pick(valid.expand(3, *valid.shape[1:])[0].any(-1))
            if near:
                crossing = near["front"] | near["rear"]
                ub = torch.where(crossing, lb, ub)
                clear = self._clear_columns()
                if clear is not None:
                    going = data["rear"].valid[..., clear]
                    going = pick(going.expand(3, *going.shape[1:])[0].any(-1))
                    top = torch.maximum(full_throttle(vp, ve), lb)
                    ub = torch.where(going, top, ub)
        tf, tr = data["terms_front"], data["terms_rear"]
        u_e, viol_e = least_violating(
            pick(tf.c[0]),
            pick(tr.c[0]),
            pick(tf.h_gap[0]),
            pick(tr.h_gap[0]),
            ve,
            lb,
            ub,
            self.params,
        )
        if torch.compiler.is_compiling():
            return torch.where(emergency, u_e, float("nan")), torch.where(emergency, viol_e, 0.0)
        u = torch.full_like(v, float("nan"))
        violation = torch.zeros_like(v)
        u[idx] = u_e
        violation[idx] = viol_e
        return u, violation

    def exits(
        self,
        result: ShieldResult,
        actions: torch.Tensor,  # [B, A] executed actions (K: emergency stop)
        travel: torch.Tensor,  # [B, A] ego travel along its route over the step [m]
        v_next: torch.Tensor,  # [B, A] ego speed after the step [m/s]
    ) -> ExitCheck:
        """Safe-set exits of a step (`fallback.exit_check`): where the new state breaks a row
        of the executed action (others at the rows' worst case), by how much at most [m],
        whether some control would have kept it, and the kinds of row broken (in the order
        of `exit_kind_labels`)."""
        front, rear = result.rows
        group = self._group[actions]
        vp, n = self.env.config.vehicle, self.env.config.substeps
        return exit_check(
            front,
            rear,
            group,
            result.speed,
            travel,
            v_next,
            self.params,
            vp,
            n,
            self._column_kind,
            len(ROW_KINDS),
        )

    def exit_kind_labels(self) -> list[str]:
        """What each entry of `ExitCheck.kinds` stands for."""
        return [f"{block} {kind}" for block in ("front", "rear") for kind in ROW_KINDS]


def export_qps(
    env_or_shield: Any, obs: dict[str, torch.Tensor] | None = None
) -> dict[str, torch.Tensor]:
    """The CBF-QPs of the current states in qpsolvers' conventions, leading dims [B, A, K].

    min 0.5 x'Px + q'x  s.t.  Gx <= h, lb <= x <= ub with x the ego acceleration [m/s^2]:
    P [B, A, K, 1, 1], q [B, A, K, 1], G [B, A, K, 4J, 1] and h [B, A, K, 4J] (the rows, in the
    order `Shield.row_labels()`: the paper barrier of each front then each rear row, then their
    gap barriers; unused rows G = 0, h = +inf), lb and ub [B, A, K, 1]; plus the batched
    solver's "feasible", "u" and "binding" (a row index, -1 none) [B, A, K]. Pass a BatchedEnv
    (default ShieldConfig, obs of env.state) or a Shield.
    """
    shield = (
        env_or_shield
        if isinstance(env_or_shield, Shield)
        else Shield(ShieldConfig(), env_or_shield)
    )
    env = shield.env
    if obs is None:
        obs = env._observe(env.state)
    k = shield.num_actions
    data = shield.qp_data(obs)
    sol = data["sol"]
    p = shield.params
    cq = p.c2 / (2.0 * p.a_max)
    grp = shield._group[:k]
    slope, t0, delta = (data[key][:k].unsqueeze(-1) for key in ("slope", "t0", "delta"))
    g_front, g_rear, g_gap_front, g_gap_rear = block_slopes(slope, p)  # [K, B, A, 1]
    tf, tr = data["terms_front"], data["terms_rear"]
    valid_f = data["front"].valid.expand_as(tf.c).index_select(0, grp)  # [K, B, A, J]
    valid_r = data["rear"].valid.expand_as(tr.c).index_select(0, grp)
    zero = torch.zeros(valid_f.shape, dtype=slope.dtype, device=slope.device)
    g = torch.cat(
        [
            torch.where(valid_f, g_front + zero, zero),
            torch.where(valid_r, g_rear + zero, zero),
            torch.where(valid_f, g_gap_front + zero, zero),
            torch.where(valid_r, g_gap_rear + zero, zero),
        ],
        -1,
    )
    h = torch.cat(
        [
            tf.c.index_select(0, grp) - cq * (t0 + delta),
            tr.c.index_select(0, grp) + cq * t0,
            tf.h_gap.index_select(0, grp) + zero,
            tr.h_gap.index_select(0, grp) + zero,
        ],
        -1,
    )
    h = torch.where(torch.cat([valid_f, valid_r, valid_f, valid_r], -1), h, float("inf"))

    def out(x: torch.Tensor) -> torch.Tensor:  # [K(+1), B, A, ...] -> [B, A, K, ...]
        x = x[:k]
        return x.permute(1, 2, 0, *range(3, x.dim()))

    u_nom = out(data["u_nom"])
    return {
        "P": torch.ones_like(u_nom).unsqueeze(-1).unsqueeze(-1),
        "q": (-u_nom).unsqueeze(-1),
        "G": out(g).unsqueeze(-1),
        "h": out(h),
        "lb": out(data["lb"]).unsqueeze(-1),
        "ub": out(data["ub"]).unsqueeze(-1),
        "feasible": out(sol.feasible),
        "u": out(sol.u),
        "binding": out(sol.binding),
    }

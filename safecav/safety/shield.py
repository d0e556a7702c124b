"""The CBF-QP safety shield (paper Section IV.B, Algorithm 2), batched over [B, A, K].

For every agent and candidate action: the admissible accelerations of the action's band, the
barrier rows of the action's relevant vehicles (`relevant.py`), the discrete CBF condition as
linear rows (`barriers.py`, `action_qps.py`) and the exact scalar QP (`qp.py`). An action is
safe when its QP is feasible and the action is available; an agent with no safe action makes an
emergency stop (`fallback.py`). The shield is built from a description of the env (its scenario,
world config and communication), never from a live env.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from safecav.config import ConfigError, require
from safecav.safety.action_qps import QPData, action_bounds, qpsolvers_form
from safecav.safety.bands import BandTable, action_bands
from safecav.safety.barriers import BIG, BarrierParams, Rows
from safecav.safety.columns import ROW_KINDS, RowColumns
from safecav.safety.config import ENV_SHIELD_MODES, ShieldConfig
from safecav.safety.context import RadarView, fastest_speed, fields_first
from safecav.safety.exits import ExitCheck, exit_check
from safecav.safety.fallback import fallback_control
from safecav.safety.phantoms import SightMemory, empty_sight
from safecav.safety.qp import solve_bounds
from safecav.safety.relevant import Geometry, Setting, all_rows
from safecav.scenarios import Scenario
from safecav.sim.channel import ChannelParams
from safecav.sim.features import EGO
from safecav.sim.observation import ego_changing_lanes
from safecav.sim.world import WorldConfig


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
    """Batched CBF-QP safety checking for the agents of one scenario.

    Built from static inputs only: `scenario` (its road, vehicle counts, spawn bounds), `world`
    (the step, the vehicle, sensing and action constants), `mode` (the env's shield mode, "mask"
    or "filter": which control `ShieldResult.safe` vouches for), `comm` (whether the agents
    communicate: the roadside radar's view and shared target lanes count) and `channel` (the
    V2X channel the env derives from `world` for this road, `BatchedEnv.channel`; None: the
    perfect channel or no communication). About the other vehicles it uses only the agents'
    observations.
    """

    def __init__(
        self,
        config: ShieldConfig,
        scenario: Scenario,
        world: WorldConfig,
        *,
        mode: str,
        comm: bool,
        channel: ChannelParams | None,
        device: str | torch.device = "cpu",
    ):
        config.validate()
        dt = world.dt
        require(config.gamma * dt <= 1.0, "gamma", f"gamma * dt must be <= 1, i.e. <= {1 / dt:g}")
        require(
            mode in ENV_SHIELD_MODES,
            "mode",
            f"must be one of {', '.join(ENV_SHIELD_MODES)}, got {mode!r}",
        )
        require(isinstance(comm, bool), "comm", f"must be True or False, got {comm!r}")
        require(comm or channel is None, "channel", "must be None without communication")
        require(
            not comm or world.channel is None or channel is not None,
            "channel",
            "must be the env's V2X channel (BatchedEnv.channel) when world has one",
        )
        self.config = config
        self.world = world
        self.mode = mode
        self.comm = comm
        self.channel = channel
        self.device = torch.device(device)
        self.scenario_name = scenario.name
        self.road = scenario.road_map().to(self.device)
        self.num_agents = scenario.num_agents
        self.num_vehicles = scenario.num_vehicles
        vp = world.vehicle
        n = world.substeps
        self.params = BarrierParams(
            c1=config.c1,
            c2=config.c2,
            buffer=config.buffer,
            a_max=vp.max_decel,
            dt=dt,
            kappa=(n - 1) / (2 * n),
        )
        self.actions = world.action_table(self.device)  # the env's, from the same config
        self.num_actions = self.actions.num_actions
        # Lane-change group of every action and of the emergency stop (index K): 0 keep lane,
        # 1 left, 2 right; an action's rows are its group's.
        self.action_group = torch.remainder(self.actions.lane_delta, 3)
        if config.phantom_speed is None:
            spawn_speed, spawn_s = scenario.spawn_bounds()

            def speed_at(road: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
                return fastest_speed(vp, spawn_speed[road], spawn_s[road], s)
        else:

            def speed_at(road: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
                return torch.full_like(s, float(config.phantom_speed))

        self._geometry = Geometry.build(self.road, config.phantom_spacing, speed_at)
        geo = self._geometry
        junction_phantoms = self.road.has_junction and config.phantoms
        self.columns = RowColumns(
            num_vehicles=self.num_vehicles,
            range_lanes=self.road.max_lanes if config.range_phantoms else 0,
            has_junction=self.road.has_junction,
            phantom_lanes=tuple(
                (int(r), int(lane)) for r, lane in zip(geo.lane_road, geo.lane_index, strict=True)
            )
            if junction_phantoms
            else (),
        )
        self.same_road_columns = self.columns.same_road
        """Row columns J of the ego's road (`RowColumns.same_road`)."""
        self._column_kind = self.columns.kinds(self.device)
        """The `ROW_KINDS` index of every row column, [J]."""
        self._clear_columns = self.columns.clear_columns(
            known=config.crossing_rear == "clear", hidden=config.phantom_rear == "clear"
        )
        """Row columns of the "clear" crossing rows (crossing vehicles, phantoms), None: none."""
        self._bands = BandTable.build(self.actions, vp)
        self._clear_accel = self._clearing_accel(scenario) if self.road.has_junction else None
        # Built once, outside any compiled region (the setting holds Python values).
        self._the_setting = self._build_setting()

    def _clearing_accel(self, scenario: Scenario) -> torch.Tensor | None:
        """Per road [R]: an acceleration the ego can always command until it has left the
        junction box, for the "clear" crossing rows [m/s^2]: the top keep-lane action's nominal
        acceleration at the fastest speed a vehicle of the scenario can have at the box's exit
        (its fastest spawn, then full throttle; the nominal only falls with speed), never
        below 0. None with the "brake" rows."""
        if "clear" not in (self.config.crossing_rear, self.config.phantom_rear):
            return None
        world, vp = self.world, self.world.vehicle
        # The rows bound the ego's acceleration through its one-step travel v dt + kappa u dt^2;
        # with one sub-step kappa = 0 and the travel says nothing about u.
        require(
            world.substeps >= 2,
            "substeps",
            'must be >= 2 for "clear" crossing rows (or set crossing_rear and phantom_rear to '
            '"brake")',
        )
        road = self.road
        spawn_speed, spawn_s = scenario.spawn_bounds()
        exit_s = road.junction_entry_s + 2.0 * road.junction_half_size
        v_top = fastest_speed(vp, spawn_speed.to(exit_s.dtype), spawn_s.to(exit_s.dtype), exit_s)
        _, _, nominal = action_bands(self._bands, vp, v_top)  # [K+1, R]
        keep = (self.action_group[: self.num_actions] == 0).unsqueeze(-1)
        best = torch.where(keep, nominal[: self.num_actions], -torch.inf).amax(0)
        return best.clamp(min=0.0)

    @classmethod
    def of_env(
        cls, env: Any, config: ShieldConfig | None = None, comm: bool | None = None
    ) -> Shield:
        """A shield of `config` (default ShieldConfig()) for the description of `env` (its
        scenario, world config, V2X channel and device; `comm` overrides the env's): the env's
        mode, "filter" (the verdict on the QP's u) for an env without a shield. Reads the env
        once and keeps nothing of it."""
        return cls(
            config or ShieldConfig(),
            env.scenario,
            env.config,
            mode="mask" if env.shield_mode == "mask" else "filter",
            comm=env.comm if comm is None else comm,
            channel=env.channel,
            device=env.device,
        )

    def _setting(self) -> Setting:
        """The row builders' setting (Python values only, so that a compiled shield reads no
        tensor to build it; a method so that tests can substitute it)."""
        return self._the_setting

    def _radar_view(self) -> RadarView | None:
        """How the radar's last view ages over the channel (None: no channel or no radar); a
        `v2x_max_age` too short for it is refused (see `RadarView`)."""
        if self.channel is None or self.road.radar_position is None:
            return None
        ch, cfg = self.channel, self.world
        view = RadarView.build(self._geometry, cfg.vehicle, cfg.dt, cfg.substeps, ch.max_age)
        if ch.max_age + 1e-6 < view.vanish_time(cfg.dt):
            # The longest memory horizon a channel can be given [s], to find the least that fits.
            longest_max_age = 60.0
            steps = RadarView.build(
                self._geometry, cfg.vehicle, cfg.dt, cfg.substeps, longest_max_age
            )
            need = steps.vanish_time(cfg.dt)
            raise ConfigError(
                f"v2x_max_age must be at least {need:.1f} s in {self.scenario_name} with the "
                f"shield (got {ch.max_age}): what the roadside radar saw empty may fill from "
                f"upstream, and its last view must have shrunk to nothing by the time the "
                "vehicles it reported are forgotten"
            )
        return view

    def _build_setting(self) -> Setting:
        world, c = self.world, self.config
        return Setting(
            road=self.road,
            vehicle=world.vehicle,
            params=self.params,
            gamma_dt=c.gamma * world.dt,
            substeps=world.substeps,
            sensor_range=world.sensor_range,
            comm_range=world.comm_range,
            vehicle_occlusion=world.sensing.vehicle_occlusion,
            occluder_radius_factor=world.sensing.occluder_radius_factor,
            comm=self.comm,
            channel=self.channel,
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
            control=world.control,
            pull_out=c.pull_out,
            hidden_speed=c.hidden_speed,
            stopped_speed=c.stopped_speed,
            drift_offset=c.drift_offset,
            drift_time=c.drift_time,
            geometry=self._geometry,
            radar_view=self._radar_view(),
        )

    def qp_data(self, obs: dict[str, torch.Tensor], sight: SightMemory | None = None) -> QPData:
        """The QPs of every agent and action incl. the emergency stop (index K), see `QPData`
        (`action_qps.py`); `sight` is the last step's memory (`ShieldResult.sight`; None:
        nothing remembered)."""
        obs = fields_first(obs)
        front, rear, sight_next = all_rows(obs, self._setting(), sight)
        v = obs["ego"][..., EGO["speed"]]  # [B, A]
        changing = ego_changing_lanes(obs, self.road.lane_width, self.world.lane_settled)
        qps = action_bounds(
            front,
            rear,
            v,
            changing,
            self._bands,
            self.world.vehicle,
            self.params,
            self.action_group,
        )
        sol = solve_bounds(qps.bounds, qps.lb, qps.ub, qps.u_nom, self.config.tol)
        return QPData(
            front=front,
            rear=rear,
            terms_front=qps.terms_front,
            terms_rear=qps.terms_rear,
            lb=qps.lb,
            ub=qps.ub,
            u_nom=qps.u_nom,
            slope=qps.slope,
            t0=qps.t0,
            delta=qps.delta,
            sol=sol,
            sight=sight_next,
        )

    def empty_sight(self, batch: int) -> SightMemory | None:
        """The sight memory at the start of `batch` episodes (None without junction
        phantoms)."""
        if not (self.road.has_junction and self.config.phantoms):
            return None
        lanes = int(self._geometry.points.shape[0])
        return empty_sight(batch, self.num_agents, lanes, self.device)

    def row_labels(self) -> list[str]:
        """What each of the 4J exported rows (and `binding` index) stands for."""
        return self.columns.labels()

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
        checked = nominal_ok if self.mode == "mask" else feasible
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
        fallback_u, fallback_violation = fallback_control(
            data,
            emergency,
            v,
            self.world.vehicle,
            self.params,
            self.config.fallback,
            self.same_road_columns,
            self._clear_columns,
        )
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

    def exits(
        self,
        result: ShieldResult,
        actions: torch.Tensor,  # [B, A] executed actions (K: emergency stop)
        travel: torch.Tensor,  # [B, A] ego travel along its route over the step [m]
        v_next: torch.Tensor,  # [B, A] ego speed after the step [m/s]
    ) -> ExitCheck:
        """Safe-set exits of a step (`exits.exit_check`): where the new state breaks a row of
        the executed action (others at the rows' worst case), by how much at most [m], whether
        some control would have kept it, and the kinds of row broken (in the order of
        `exit_kind_labels`)."""
        front, rear = result.rows
        group = self.action_group[actions]
        return exit_check(
            front,
            rear,
            group,
            result.speed,
            travel,
            v_next,
            self.params,
            self.world.vehicle,
            self.world.substeps,
            self._column_kind,
            len(ROW_KINDS),
        )

    def exit_kind_labels(self) -> list[str]:
        """What each entry of `ExitCheck.kinds` stands for."""
        return [f"{block} {kind}" for block in ("front", "rear") for kind in ROW_KINDS]


def export_qps(env_or_shield: Any, obs: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
    """The CBF-QPs of the current states in qpsolvers' conventions, leading dims [B, A, K].

    min 0.5 x'Px + q'x  s.t.  Gx <= h, lb <= x <= ub with x the ego acceleration [m/s^2]:
    P [B, A, K, 1, 1], q [B, A, K, 1], G [B, A, K, 4J, 1] and h [B, A, K, 4J] (the rows, in the
    order `Shield.row_labels()`: the paper barrier of each front then each rear row, then their
    gap barriers; unused rows G = 0, h = +inf), lb and ub [B, A, K, 1]; plus the batched
    solver's "feasible", "u" and "binding" (a row index, -1 none) [B, A, K]. Pass a Shield and
    `obs`, or a BatchedEnv (a shield of the default ShieldConfig built from the env's
    description; `obs` default: the env's `observe()`).
    """
    if isinstance(env_or_shield, Shield):
        shield = env_or_shield
        if obs is None:
            raise ValueError("export_qps(shield, obs): a Shield needs the observation")
    else:
        env = env_or_shield
        # The mode only decides `ShieldResult.safe`, which the export does not use.
        shield = Shield.of_env(env)
        if obs is None:
            obs = env.observe()
    return qpsolvers_form(
        shield.qp_data(obs), shield.action_group, shield.params, shield.num_actions
    )

"""SUMO as a second simulator: one episode at a time, with the batched env's contract at B = 1.

Who drives whom:
- UCVs (and the HAZV of a `-normal` scenario, which drives as a UCV) are driven by SUMO's own
  car-following model (`SumoConfig.ucv_model`: IDM with the embedded gap rule's constants, or
  Krauss with SUMO's driver imperfection) and, unless switched off, SUMO's lane-change model
  LC2013;
- the HAZV of a hazard scenario is commanded through TraCI with the scenario's own pedals for
  the whole episode (the hazard is the scenario's definition: its approach timed against the
  CAVs, then `Scenario.hazard_pedals`: a hard brake on the highway, a throttle through the red
  light at the intersection), with every SUMO safety check off for it;
- the CAVs carry out the chosen actions through TraCI: the speed their action's pedals reach
  through the project's powertrain over the step (`vehicle.setSpeed`, speed mode 0: no safe-speed,
  acceleration, right-of-way or red-light check) and lane changes by `vehicle.changeLane`
  (lane-change mode 0: no change of SUMO's own, no gap check), so the shield alone protects them;
  their lateral speed is capped at the embedded path tracker's bound (`vehicle.setMaxSpeedLat`),
  since SUMO would otherwise move a changing car sideways at a standstill.

States are read back from SUMO after every step into the project's `WorldState` layout, and the
embedded env's own code (held as `core`, a `BatchedEnv` at B = 1) builds from them the
observation, sensing and V2X, the shield's safe sets, reward, cost, collisions (the oriented-box
test; SUMO's collision action is "none", so it never removes or teleports a vehicle first) and
the episode metrics. Spawns are the embedded env's seeded spawns of the same lane and episode.

libsumo runs one simulation per process: one `SumoEnv` at a time per process (a second one
closes the first); run episodes in parallel processes (`safecav evaluate --jobs N`).
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from safecav.backends.network import (
    SUMO_MISSING,
    SumoRoad,
    build_network,
    road_edges,
    sumo_home,
)
from safecav.backends.signal import install_plan, sumo_signal
from safecav.backends.usernet import map_network
from safecav.config import ConfigError, require
from safecav.envs.batched import BatchedEnv
from safecav.envs.factory import make
from safecav.sim.collision import box_overlap
from safecav.sim.state import ROLE_CAV, ROLE_HAZV, WorldState
from safecav.sim.vehicle import powertrain_accel

UCV_MODELS = ("idm", "krauss")
"""Values of SumoConfig.ucv_model."""

COMMANDED_SPEED_MODE = 0
"""SUMO speed mode of TraCI-commanded vehicles: no safe-speed, acceleration, deceleration,
right-of-way or red-light check [bit field]."""

COMMANDED_LANE_CHANGE_MODE = 0
"""SUMO lane-change mode of the CAVs and the HAZV: no lane change of SUMO's own, and TraCI
lane-change requests carried out without regard to other vehicles [bit field]."""

_ACTIVE: list[SumoEnv] = []
"""The SumoEnv that owns this process's libsumo simulation (at most one)."""


@dataclass(frozen=True)
class SumoConfig:
    """How SUMO runs the scenario."""

    ucv_model: str = "idm"
    """Car-following model of the UCVs: "idm" (the embedded gap rule's a, b, T, s0) or
    "krauss" (SUMO's default model, with its driver imperfection sigma = 0.5)."""
    ucv_lane_changes: bool = True
    """Whether SUMO's lane-change model (LC2013) may move UCVs between lanes (the embedded UCVs
    keep their lane)."""
    lane_change_duration: float = 2.2
    """Duration of a lane change in SUMO, at constant lateral speed [s]. The embedded path
    tracker at 20-25 m/s comes within 0.5 m of the new lane's centre after 1.8 s and within
    0.05 m after 2.3 s; SUMO at 2.2 s: after 1.9 s and 2.2 s."""
    network_cache: str | None = None
    """Folder to keep generated networks in (None: `safecav-sumo` in the temporary folder)."""

    def validate(self) -> None:
        require(
            self.ucv_model in UCV_MODELS,
            "ucv_model",
            f"must be one of {', '.join(UCV_MODELS)}, got {self.ucv_model!r}",
        )
        require(self.lane_change_duration > 0, "lane_change_duration", "must be positive [s]")


def _libsumo():
    try:
        import libsumo  # optional dependency (the `sumo` extra)
    except ImportError:
        raise ConfigError(SUMO_MISSING) from None
    return libsumo


def speed_after(core: BatchedEnv, speed, throttle, brake) -> torch.Tensor:
    """Speed [m/s] after one decision step of `throttle`, `brake` through the project's
    powertrain, integrated over the physics sub-steps exactly as `physics_step` does."""
    vp, cfg = core.config.vehicle, core.config
    h = cfg.dt / cfg.substeps
    v = speed
    for _ in range(cfg.substeps):  # a fixed count of sub-steps, not a loop over vehicles
        v = (v + powertrain_accel(vp, v, throttle, brake) * h).clamp(min=0.0)
    return v


class SumoEnv:
    """One episode lane of `core`'s scenario, simulated by SUMO (see the module docstring).

    `core` is a `BatchedEnv` with num_envs = 1 (its lane, seed, communication, shield and
    invalid-action settings are the SUMO env's); `network` replaces the generated network by a
    user's `.net.xml` (checked against the scenario's road map, `safecav.backends.usernet`).
    """

    def __init__(
        self,
        core: BatchedEnv,
        sumo: SumoConfig | None = None,
        network: str | os.PathLike | None = None,
        roads: list[SumoRoad] | None = None,
    ):
        """`roads`: the edges of every road of the map in `network`, when the caller mapped
        them already (default: `safecav.backends.usernet.map_network`)."""
        if core.num_envs != 1:
            raise ValueError(f"SumoEnv needs a core env with num_envs=1, got {core.num_envs}")
        self.sumo = sumo or SumoConfig()
        self.sumo.validate()
        self.core = core
        self.scenario, self.config = core.scenario, core.config
        self.num_envs, self.device = 1, core.device
        self.num_agents, self.num_vehicles = core.num_agents, core.num_vehicles
        self.num_actions, self.action_names = core.num_actions, core.action_names
        self.emergency_stop, self.actions = core.emergency_stop, core.actions
        self.shield, self.shield_mode = core.shield, core.shield_mode
        self.road, self.comm = core.road, core.comm
        self.net_file = (
            Path(network)
            if network is not None
            else build_network(self.road, self.sumo.network_cache)
        )
        if network is None:
            self._roads: list[SumoRoad] = road_edges(self.road)
        elif roads is not None:
            self._roads = roads
        else:
            self._roads = map_network(network, self.road)
        self._ids = [f"v{i}" for i in range(self.num_vehicles)]
        self._folder: str | None = None  # this env's route files (removed by close)
        self._started = False
        self._commanded: set[int] = set()
        self._stopped: set[int] = set()
        self._has_light = False

    # --- contract of BatchedEnv at B = 1 -------------------------------------------------
    @property
    def state(self) -> WorldState:
        return self.core.state

    def reset(self, seed: int | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Start an episode (see `BatchedEnv.reset`: same seed and episode numbering)."""
        core = self.core
        if seed is not None:
            core.reset(seed=seed)  # sets the seed and restarts the episode count
            episode = 0
        elif not self._started:
            episode = 0
        else:
            episode = int(core.state.episode[0]) + 1
        self._started = True
        self._start_episode(episode)
        return core.current()

    def current(self):
        return self.core.current()

    def observe(self, state: WorldState | None = None):
        return self.core.observe(state)

    def available_actions(self, state: WorldState | None = None) -> torch.Tensor:
        return self.core.available_actions(state)

    def knowledge(self, state: WorldState | None = None):
        return self.core.knowledge(state)

    def signal_state(self, state: WorldState) -> torch.Tensor:
        return self.core.signal_state(state)

    def step(self, actions: torch.Tensor):
        """One decision step in SUMO: obs, reward [1, A], cost [1, A], terminated [1],
        truncated [1], info, as `BatchedEnv.step` (a finished episode is followed by the next
        one; `info["episode"]`, `info["final_obs"]` and `info["final_state"]` as there)."""
        core = self.core
        if not self._started:
            raise RuntimeError("call reset() before step()")
        plan = core.begin_step(actions)
        st = plan.state
        controls = core.drivers.controls(
            st, plan.actions, core.lanes.lane_hash, plan.shield_u, plan.fallback_u
        )
        self._command(st, *controls)
        self._lib.simulationStep()
        advanced = core.steps.outcome(st, self._read_state(st, controls.target_lane), plan.actions)
        new = advanced.state
        terminated, truncated = self._episode_end(new, advanced.terminated, advanced.truncated)
        exits = core.exit_check(plan, new)
        chan = core.channel_after_receipt()
        settled = core.steps.settle_running(st, advanced, exits, core.stats, chan)
        info = core.step_info(plan, exits)
        done = terminated | truncated
        core.finish_step(plan, settled, done)
        obs, avail = settled.obs, settled.available
        if bool(done[0]):
            idx = torch.zeros(1, dtype=torch.long, device=self.device)
            info["final_index"] = idx
            info["final_state"] = new.select(idx)
            info["final_obs"] = settled.final_obs
            info["episode"] = core.episode_stats.metrics(idx, new, settled.final_stats)
            self._start_episode(int(new.episode[0]) + 1)
            obs, avail = core.observe(), None
        info.update(core.decide(obs, core.state, avail))
        return obs, advanced.reward, settled.cost, terminated, truncated, info

    def close(self) -> None:
        """End this env's SUMO simulation (the env can be reset again afterwards)."""
        if _ACTIVE and _ACTIVE[0] is self:
            self._lib.close()
            _ACTIVE.clear()
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None
        self._started = False

    def _episode_end(self, new: WorldState, terminated, truncated):
        """Terminated and truncated [1] of the step to `new` (the core's rule: an agent crashed
        or none is left; the horizon)."""
        return terminated, truncated

    # --- SUMO ---------------------------------------------------------------------------
    @property
    def _lib(self):
        return _libsumo()

    def _sumo_args(self, routes: Path, episode: int) -> list[str]:
        cfg = self.config
        return [
            str(sumo_home() / "bin" / "sumo"),
            "--net-file",
            str(self.net_file),
            "--route-files",
            str(routes),
            "--step-length",
            f"{cfg.dt}",
            # Constant acceleration within a step, as the shield's one-step prediction.
            "--step-method.ballistic",
            "true",
            "--collision.action",
            "none",
            "--collision.check-junctions",
            "false",
            "--time-to-teleport",
            "-1",
            "--lanechange.duration",
            f"{self.sumo.lane_change_duration}",
            "--seed",
            str(self._sumo_seed(episode)),
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
        ]

    def _sumo_seed(self, episode: int) -> int:
        key = f"{self.core.seed}:{int(self.core.lanes.lane_index[0])}:{episode}".encode()
        return int.from_bytes(hashlib.sha256(key).digest()[:4], "little") % (2**31 - 1)

    def _launch(self, args: list[str]) -> None:
        """Start SUMO with `args`, or load them into the running instance (libsumo holds one
        simulation per process: another env's is closed first)."""
        if _ACTIVE and _ACTIVE[0] is not self:
            _ACTIVE[0].close()
        if _ACTIVE:
            self._lib.load(args[1:])
        else:
            self._lib.start(args)
            _ACTIVE.append(self)

    def _start_episode(self, episode: int) -> None:
        """Spawn episode `episode` of the core's lane, load it into SUMO, read it back."""
        core = self.core
        spawn = core.spawn(torch.tensor([episode], device=self.device))
        if self._folder is None:
            self._folder = tempfile.mkdtemp(prefix="safecav-sumo-run-")
        routes = Path(self._folder) / "episode.rou.xml"
        routes.write_text(self._routes_xml(spawn), encoding="utf-8")
        self._launch(self._sumo_args(routes, episode))
        lib = self._lib
        self._commanded, self._stopped = set(), set()
        lib.simulationStep()  # inserts every vehicle at its spawn (no movement yet)
        missing = [vid for vid in self._ids if vid not in set(lib.vehicle.getIDList())]
        if missing:
            raise RuntimeError(f"SUMO did not insert {missing} at their spawn")
        for i, vid in enumerate(self._ids):
            role = int(spawn.role[0, i])
            if role == ROLE_CAV or (role == ROLE_HAZV and self.scenario.hazard):
                lib.vehicle.setSpeedMode(vid, COMMANDED_SPEED_MODE)
                lib.vehicle.setLaneChangeMode(vid, COMMANDED_LANE_CHANGE_MODE)
                self._commanded.add(i)
            elif role == ROLE_HAZV or not self.sumo.ucv_lane_changes:
                lib.vehicle.setLaneChangeMode(vid, COMMANDED_LANE_CHANGE_MODE)
        self._align_signal(float(spawn.signal_offset[0]))
        core.start_from(self._read_state(spawn, spawn.target_lane))

    def _routes_xml(self, spawn: WorldState) -> str:
        """Vehicle types and vehicles of one spawn (front bumper positions on SUMO's lanes)."""
        vp, cp = self.config.vehicle, self.config.control
        desired = self.scenario.desired_speed(spawn.behavior[0])
        out = ["<routes>"]
        if self.sumo.ucv_model == "idm":
            follow = (
                f'carFollowModel="IDM" accel="{cp.idm_accel}" decel="{cp.idm_comfort_decel}" '
                f'tau="{cp.idm_time_headway}" minGap="{cp.idm_min_gap}" delta="4"'
            )
        else:
            follow = (
                f'carFollowModel="Krauss" accel="{cp.idm_accel}" decel="{cp.idm_comfort_decel}"'
            )
        body = (
            f'length="{vp.length}" width="{vp.width}" emergencyDecel="{vp.max_decel:.3f}" '
            f'apparentDecel="{vp.max_decel:.3f}"'
        )
        top = f"{vp.engine_top_speed}"
        out.append(
            f'<vType id="cav" {body} accel="{vp.max_accel:.3f}" decel="{vp.max_decel:.3f}" '
            f'maxSpeed="{top}" minGap="0.5" sigma="0"/>'
        )
        for i in range(self.num_vehicles):
            if int(spawn.role[0, i]) != ROLE_CAV:
                out.append(
                    f'<vType id="t{i}" {body} {follow} maxSpeed="{top}" '
                    f'desiredMaxSpeed="{float(desired[i]):.4f}"/>'
                )
        for i, vid in enumerate(self._ids):
            r = int(spawn.road[0, i])
            sr = self._roads[r]
            front = float(spawn.s[0, i]) + vp.length / 2
            first = sr.edge_at(front)
            vtype = "cav" if int(spawn.role[0, i]) == ROLE_CAV else f"t{i}"
            out.append(
                f'<vehicle id="{vid}" type="{vtype}" depart="0" '
                f'departLane="{int(spawn.lane[0, i])}" '
                f'departPos="{front - sr.starts[first]:.4f}" '
                f'departSpeed="{float(spawn.speed[0, i]):.4f}" insertionChecks="none">'
                f'<route edges="{" ".join(sr.edges[first:])}"/></vehicle>'
            )
        out.append("</routes>\n")
        return "\n".join(out)

    def _align_signal(self, offset: float) -> None:
        """Give the junction's light the scenario's plan, at the episode's phase offset."""
        plan = self.core.signal_plan
        if plan is None or self.road.signal_group is None:
            self._has_light = False
            return
        install_plan(self._lib, plan, self.road, self._roads, offset)
        self._has_light = True

    def sumo_signal(self) -> torch.Tensor | None:
        """Signal state (SIGNAL_*) of every road's approach as SUMO shows it, [1, R] long
        (None without a light)."""
        if not self._has_light:
            return None
        return sumo_signal(self._lib, self.road, self._roads)

    def _command(self, st: WorldState, throttle, brake, target) -> None:
        """TraCI commands of one step: CAVs' speeds and lane changes, the hazard vehicle's
        pedals (the scenario's: its UCV behaviour before the onset, its hazard after), crashed
        vehicles stopped."""
        lib = self._lib
        core = self.core
        v_next = speed_after(core, st.speed, throttle, brake)[0].tolist()
        role = st.role[0].tolist()
        alive = st.alive[0].tolist()
        crashed = st.crashed[0].tolist()
        old_target = st.target_lane[0].tolist()
        new_target = target[0].tolist()
        lat_top = self.road.lane_width / self.sumo.lane_change_duration
        lat_per_speed = self.road.lane_width / core.config.control.lookahead_min
        for i, vid in enumerate(self._ids):
            if not alive[i]:
                continue
            if crashed[i]:
                if i not in self._stopped:
                    lib.vehicle.setSpeedMode(vid, COMMANDED_SPEED_MODE)
                    lib.vehicle.setSpeed(vid, 0.0)
                    self._stopped.add(i)
                continue
            if i in self._commanded:
                lib.vehicle.setSpeed(vid, v_next[i])
            if role[i] == ROLE_CAV:
                # SUMO moves a changing car sideways at lane width / duration whatever its
                # speed; the embedded path tracker steers at most towards a point
                # lookahead_min ahead, so its lateral speed is at most v * lane width /
                # lookahead_min. Capped at that, a CAV no longer slides sideways at a
                # standstill (it did, and was hit in the lane it left, docs/benchmarks.md).
                lib.vehicle.setMaxSpeedLat(vid, max(min(lat_top, lat_per_speed * v_next[i]), 1e-3))
            if role[i] == ROLE_CAV and new_target[i] != old_target[i]:
                lib.vehicle.changeLane(vid, int(new_target[i]), core.config.horizon)

    def _read_state(self, st: WorldState, target: torch.Tensor) -> WorldState:
        """The world state after SUMO's step, in the project's layout (CAV target lanes as
        commanded; other vehicles' target lane the lane they are in)."""
        lib = self._lib
        road = self.road
        present = set(lib.vehicle.getIDList())
        pos = st.pos.clone()
        heading, speed, accel = st.heading.clone(), st.speed.clone(), st.accel.clone()
        in_sim = torch.zeros_like(st.alive)
        half = self.config.vehicle.length / 2
        for i, vid in enumerate(self._ids):
            if vid not in present:
                continue
            in_sim[0, i] = True
            fx, fy = lib.vehicle.getPosition(vid)  # front bumper
            psi = math.pi / 2 - math.radians(lib.vehicle.getAngle(vid))
            pos[0, i, 0] = fx - half * math.cos(psi)
            pos[0, i, 1] = fy - half * math.sin(psi)
            heading[0, i] = math.atan2(math.sin(psi), math.cos(psi))
            speed[0, i] = lib.vehicle.getSpeed(vid)
            accel[0, i] = lib.vehicle.getAcceleration(vid)
        new = st.clone_shallow()
        s, d = road.frenet(pos, st.road)
        moved = in_sim & st.alive
        new.pos = torch.where(moved.unsqueeze(-1), pos, st.pos)
        new.heading = torch.where(moved, heading, st.heading)
        new.speed = torch.where(moved, speed, st.speed)
        new.accel = torch.where(moved, accel, torch.zeros_like(accel))
        new.steering = torch.zeros_like(st.steering)
        new.s = torch.where(moved, s, st.s)
        new.d = torch.where(moved, d, st.d)
        new.lane = road.lane_of(new.d, st.road)
        cav = st.role == ROLE_CAV
        new.target_lane = torch.where(cav, target, new.lane)
        new.alive = st.alive & in_sim & (new.s <= road.length[st.road])
        hit = box_overlap(new.pos, new.heading, st.length, st.width, new.alive).any(-1)
        offroad = cav & new.alive & ~road.on_pavement(new.pos)
        new.crashed = st.crashed | hit | offroad
        new.speed = torch.where(new.crashed, torch.zeros_like(new.speed), new.speed)
        return new


def make_sumo(
    name: str,
    seed: int = 0,
    comm: bool = True,
    shield: str = "off",
    shield_preset: str = "safecav",
    invalid_action: str = "raise",
    lane: int = 0,
    sumo: SumoConfig | None = None,
    network: str | os.PathLike | None = None,
    **overrides: Any,
) -> SumoEnv:
    """A SUMO env of scenario `name` (arguments as `safecav.make`; `lane` is the batch lane
    of the embedded env whose episodes it plays)."""
    core = make(
        name,
        num_envs=1,
        seed=seed,
        comm=comm,
        shield=shield,
        shield_preset=shield_preset,
        invalid_action=invalid_action,
        first_lane=lane,
        **overrides,
    )
    return SumoEnv(core, sumo, network)

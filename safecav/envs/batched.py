"""The batched multi-agent environment: B episodes of one scenario stepped together.

`step` returns reward and cost as separate outputs (cost is a distance, see docs/design.md),
finished episodes reset themselves in place, and `info` carries the finished episodes' metrics.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import torch

from safecav.compiling import compile_static
from safecav.config import ConfigError
from safecav.safety.fallback import ExitCheck
from safecav.safety.phantoms import SightMemory
from safecav.safety.shield import ROW_KINDS
from safecav.scenarios import Scenario, SpawnKeys
from safecav.scenarios.base import lane_hash
from safecav.sim.actions import (
    CHANGE_LANE_LEFT,
    CHANGE_LANE_RIGHT,
    KEEP_LANE_SPEED,
    accel_band,
    action_names,
    lane_change_under_way,
    make_action_table,
    pedals_for_action,
)
from safecav.sim.channel import ChannelState, Received, empty_state, receive
from safecav.sim.control import (
    idm_free_accel,
    idm_interaction_accel,
    junction_stop_gap,
    lane_leaders,
)
from safecav.sim.observation import lane_nodes, observe
from safecav.sim.road import SIGNAL_GREEN
from safecav.sim.sensing import Knowledge, knowledge, own_detection, radar_view
from safecav.sim.state import ROLE_CAV, ROLE_HAZV, WorldState
from safecav.sim.vehicle import powertrain_accel, throttle_brake_for
from safecav.sim.world import WorldConfig, physics_step

Obs = dict[str, torch.Tensor]

SHIELD_MODES = ("off", "mask", "filter")
"""off: no shield; mask: the paper, unsafe actions are removed; filter: also apply the QP's
corrected acceleration."""

INVALID_ACTION_MODES = ("raise", "substitute")
"""What `step` does with an action outside the agent's allowed set (unavailable, or not in the
shield's safe set). raise: ValueError naming the agent and the action. substitute: carry out the
closest allowed action instead (see `BatchedEnv.substitute_actions`) and report it in
`info["substituted"]`, `info["executed_actions"]` and the episode metric `substitutions`."""

_LANE_MISMATCH = 1.0e3
"""Weight of a lane-change difference in the substitution distance [m/s^2 per lane]: larger than
any gap between nominal accelerations, so the lateral intent is matched first."""


_FRESH_STATS: dict[str, float | bool] = {
    "return": 0.0,
    "cost": 0.0,
    "min_gap": math.inf,
    "time_to_pass": math.nan,
    "noncav_collision": False,
    "hazard_started": False,
    "shield_interventions": 0.0,
    "emergency_stops": 0.0,
    "substitutions": 0.0,
    "safe_set_exits": 0.0,
    "exit_onsets": 0.0,
    "avoidable_exits": 0.0,
    "avoidable_onsets": 0.0,
    "standing_steps": 0.0,
    "agent_steps": 0.0,
    "min_barrier": math.inf,
}
"""Per-episode statistics at the start of an episode (their dtype follows the value)."""

_AGENT_STATS: dict[str, bool] = {"exiting": False, "avoiding": False}
"""Per-agent statistics [B, A] carried from step to step: whether the agent's last step was a
safe-set exit (an avoidable one), so that an exit's onset is told from its continuation."""

STANDING_SPEED = 0.5
"""A CAV slower than this stands, for the episode metric `standing_steps` [m/s]."""


class BatchedEnv:
    """B parallel episodes of `scenario`; agents are vehicle slots 0..A-1 (the CAVs)."""

    def __init__(
        self,
        scenario: Scenario,
        config: WorldConfig,
        num_envs: int = 1,
        seed: int = 0,
        comm: bool = True,
        device: str | torch.device = "cpu",
        shield: str = "off",
        shield_config: Any = None,
        invalid_action: str = "raise",
        compile: bool = False,
        first_lane: int = 0,
    ):
        """`first_lane`: batch lane index of lane 0 for the seeded spawns (lane b draws the
        episodes of lane `first_lane + b`), so that a B = 1 env, such as the SUMO backend's,
        replays the episodes of any lane of a larger batch."""
        if shield not in SHIELD_MODES:
            raise ValueError(f"shield must be one of {', '.join(SHIELD_MODES)}, got {shield!r}")
        if invalid_action not in INVALID_ACTION_MODES:
            raise ValueError(
                f"invalid_action must be one of {', '.join(INVALID_ACTION_MODES)}, "
                f"got {invalid_action!r}"
            )
        self.invalid_action = invalid_action
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not isinstance(comm, bool):
            raise ValueError(f"comm must be True or False, got {comm!r}")
        if not isinstance(compile, bool):
            raise ValueError(f"compile must be True or False, got {compile!r}")
        self.scenario = scenario
        self.config = config
        self.num_envs = num_envs
        self.comm = comm
        self.device = torch.device(device)
        self.seed = int(seed)
        self.road = scenario.road_map().to(self.device)
        self.signal_plan = scenario.signal_plan()
        self.num_agents = scenario.num_agents
        self.num_vehicles = scenario.num_vehicles
        self.actions = make_action_table(
            config.k,
            config.hold_band,
            config.brake_band,
            self.device,
            floor_speed=config.lane_change_speed,
            floor_accel=config.lane_change_accel,
        )
        self.action_names = action_names(config.k)
        self.num_actions = len(self.action_names)
        self.emergency_stop = self.actions.emergency_stop
        self._roles = scenario.roles().to(self.device)
        self._lanes = lane_nodes(self.road)
        if isinstance(first_lane, bool) or not isinstance(first_lane, int) or first_lane < 0:
            raise ValueError(f"first_lane must be a non-negative integer, got {first_lane!r}")
        self._lane_index = torch.arange(num_envs, device=self.device) + first_lane
        self._lane_hash = lane_hash(self.seed, self._lane_index)
        self._pass_s = scenario.pass_line()
        weights = config.reward_weights
        a = self.num_agents
        if weights is None:
            self._mu = torch.full((a, a), 1.0 / a, device=self.device)
        else:
            mu = torch.tensor(weights, dtype=torch.float32, device=self.device)
            if mu.shape != (a, a) or (mu < 0).any():
                raise ValueError(f"reward_weights must be a non-negative {a}x{a} matrix")
            self._mu = mu
        self.channel = config.channel if comm else None
        if self.channel is not None:
            # How fast a vehicle can move sideways, from this road and the path tracker (see
            # `ChannelParams.lateral_speed`).
            self.channel = dataclasses.replace(
                self.channel,
                lateral_speed=self.road.lane_width / config.control.lookahead_time,
                progress_ratio=config.control.lookahead_min
                / math.hypot(config.control.lookahead_min, self.road.lane_width),
                max_age=config.max_age(has_radar=self.road.radar_position is not None),
            )
            if config.v2x_fault_sender >= self.num_agents:
                raise ConfigError(
                    f"v2x_fault_sender must be an agent index in [0, {self.num_agents - 1}], "
                    f"got {config.v2x_fault_sender}"
                )
        self.state: WorldState = self._spawn(torch.zeros_like(self._lane_index))
        # The channel's memory before this step's receipt, and after it (a cache).
        self._chan_pre: ChannelState | None = self._empty_channel(self.state.episode)
        self._chan_post: ChannelState | None = None
        self._chan_next: tuple[ChannelState, ChannelState] | None = None
        self._stats = self._fresh_stats(num_envs)
        self._started = False
        self.shield_mode = shield
        self.shield = None
        if shield != "off":
            from safecav.safety import Shield, ShieldConfig

            self.shield = Shield(
                shield_config or ShieldConfig(),
                scenario,
                config,
                mode=shield,
                comm=comm,
                channel=self.channel,
                device=self.device,
            )
        # The shield's sight memory for the current state's decision (None: nothing to
        # remember, no shield or no junction phantoms).
        self._sight = self._empty_sight(num_envs)
        self._decision: dict[str, Any] | None = None
        self.compiled = compile
        # Compiled, a step spawns, senses and observes the next episodes of at most this many
        # finished lanes (fixed shapes); a step where more lanes finish settles them eagerly
        # (`_settle_lanes`: rare, e.g. when every lane's horizon ends at once; a second graph
        # at full width would compile, 30-40 s, in the middle of a run). Spawning, sensing and
        # observing every lane's next episode doubled the sensing and observation work of a
        # step (docs/benchmarks.md, "Compiled step before and after the capped settle").
        self.fresh_capacity = max(1, math.ceil(num_envs / 4))
        self._advance_fn = self._advance
        self._settle_fn = self._settle
        self._fused_fn = self._fused
        self._solve_fn = self.shield.solve if self.shield is not None else None
        self._exits_fn = self.shield.exits if self.shield is not None else None
        if compile:
            # Static shapes: B, N, A are fixed for the env's life. Without a shield the whole
            # step is one graph; with one, four: the physics, the shield's exit check, the
            # settling (resets, next observation) and the shield's verdict on the next state
            # (see docs/benchmarks.md for when it pays off). The eager functions are the
            # reference.
            with_channel = self.channel is not None
            if self.shield is None:
                capped = functools.partial(self._fused, capacity=self.fresh_capacity)
                self._fused_fn = compile_static(capped, store_shared=with_channel)
            else:
                self._advance_fn = compile_static(self._advance)
                capped = functools.partial(self._settle, capacity=self.fresh_capacity)
                self._settle_fn = compile_static(capped, store_shared=with_channel)
                # The sight-line test at a junction runs on the points it decides (`nonzero`)
                # inside the graph: testing every point on fixed shapes made the
                # intersection's compiled shield 5x slower, and slower than eager.
                self._solve_fn = compile_static(self.shield.solve, data_dependent=True)
                self._exits_fn = compile_static(self.shield.exits)

    # --- spawning -------------------------------------------------------------------------
    def _spawn(self, episode: torch.Tensor, lanes: torch.Tensor | None = None) -> WorldState:
        """Initial states of episode `episode` [E] of the lanes `lanes` [E] (default: all)."""
        if lanes is None:
            keys = SpawnKeys(self.seed, self._lane_index, episode, lane_hash=self._lane_hash)
        else:
            keys = SpawnKeys(
                self.seed, self._lane_index[lanes], episode, lane_hash=self._lane_hash[lanes]
            )
        sp = self.scenario.spawn(keys)
        e, n = sp.s.shape
        vp = self.config.vehicle
        dev = self.device
        d = self.road.lane_offset(sp.lane)
        pos = self.road.cartesian(sp.s, d, sp.road)
        role = self._roles.unsqueeze(0).expand(e, n).clone()
        return WorldState(
            pos=pos,
            heading=self.road.heading[sp.road].clone(),
            speed=sp.speed.clone(),
            accel=torch.zeros(e, n, device=dev),
            steering=torch.zeros(e, n, device=dev),
            road=sp.road,
            lane=sp.lane.clone(),
            target_lane=sp.lane.clone(),
            s=sp.s.clone(),
            d=d,
            length=torch.full((e, n), vp.length, device=dev),
            width=torch.full((e, n), vp.width, device=dev),
            role=role,
            alive=torch.ones(e, n, dtype=torch.bool, device=dev),
            crashed=torch.zeros(e, n, dtype=torch.bool, device=dev),
            behavior=sp.behavior,
            last_action=torch.where(role == ROLE_CAV, KEEP_LANE_SPEED, -1),
            hazard_onset=sp.hazard_onset,
            signal_offset=sp.signal_offset,
            time=torch.zeros(e, device=dev),
            step=torch.zeros(e, dtype=torch.long, device=dev),
            episode=episode.clone(),
        )

    def _fresh_stats(self, e: int) -> dict[str, torch.Tensor]:
        """Statistics of `e` episodes that have not started."""
        stats = {
            key: torch.full((e,), value, device=self.device) for key, value in _FRESH_STATS.items()
        }
        for key, value in _AGENT_STATS.items():
            stats[key] = torch.full((e, self.num_agents), value, device=self.device)
        return stats

    @staticmethod
    def _restart_stats(
        stats: dict[str, torch.Tensor], mask: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """`stats` with the episodes where `mask` [B] is True back at their start values."""
        fresh = {**_FRESH_STATS, **_AGENT_STATS}
        return {
            key: torch.where(mask.view(-1, *([1] * (v.dim() - 1))), fresh[key], v)
            for key, v in stats.items()
        }

    # --- public API -----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[Obs, dict[str, Any]]:
        """Start new episodes in every lane.

        With a `seed`, episode counters restart, so `reset(seed=s)` replays the same episodes;
        without one, every lane moves on to its next episode (the first call after construction
        starts episode 0 of the constructor's seed).
        """
        if seed is not None:
            self.seed = int(seed)
            self._lane_hash = lane_hash(self.seed, self._lane_index)
            episode = torch.zeros_like(self._lane_index)
        elif not self._started:
            episode = torch.zeros_like(self._lane_index)
        else:
            episode = self.state.episode + 1
        self._started = True
        self.state = self._spawn(episode)
        self._chan_pre, self._chan_post = self._empty_channel(episode), None
        self._stats = self._fresh_stats(self.num_envs)
        self._sight = self._empty_sight(self.num_envs)
        obs = self._observe(self.state)
        return obs, self._action_info(obs, self.state)

    def observe(self, state: WorldState | None = None) -> Obs:
        """The observation dict of `state` (default: the current state)."""
        return self._observe(self.state if state is None else state)

    @property
    def observation_spec(self) -> dict[str, Any]:
        """Every key of `observe()` with its shape per agent (without [B, A]) and dtype, and
        for the feature tables every feature's name, unit, frame and bounds: a dict key ->
        `safecav.envs.spaces.FieldSpec` (docs/observation.md lists them)."""
        from safecav.envs.spaces import observation_spec

        return observation_spec(self)

    @property
    def action_spec(self) -> Any:
        """The action set, a `safecav.envs.spaces.ActionSpec`: the K policy actions
        (`action_names`) and EMERGENCY_STOP at index K (`emergency_stop`), which lies outside
        the policy's Discrete(K) but is what the env executes when no action is safe."""
        from safecav.envs.spaces import action_spec

        return action_spec(self)

    def state_dict(self) -> dict[str, Any]:
        """World state, running episode statistics and the channel's memory, as tensors (for
        checkpoints)."""
        out = {
            "state": {f.name: getattr(self.state, f.name) for f in dataclasses.fields(self.state)},
            "stats": dict(self._stats),
        }
        if self._chan_pre is not None:
            pre = self._chan_pre
            out["channel"] = {f.name: getattr(pre, f.name) for f in dataclasses.fields(pre)}
        if self._sight is not None:
            out["sight"] = self._sight._asdict()
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue exactly from `state_dict()` of an env built with the same arguments."""
        self.state = WorldState(**state["state"])
        self._stats = dict(state["stats"])
        if self.channel is not None:
            if "channel" not in state:
                raise ValueError("state_dict has no channel memory but this env has a channel")
            names = {f.name for f in dataclasses.fields(ChannelState)}
            if set(state["channel"]) != names:
                raise ValueError(
                    "state_dict's channel memory has the fields "
                    f"{sorted(state['channel'])}, this version of safecav keeps {sorted(names)}: "
                    "it was saved by another version (restart the run)"
                )
            self._chan_pre, self._chan_post = ChannelState(**state["channel"]), None
        self._sight = self._empty_sight(self.num_envs)
        if self._sight is not None and "sight" in state:
            # (A state saved before the memory existed restarts it: nothing remembered.)
            self._sight = SightMemory(**state["sight"])
        self._started = True
        self._decision = None

    def current(self) -> tuple[Obs, dict[str, Any]]:
        """Observation and action info (available, safe actions) of the current state."""
        obs = self._observe(self.state)
        return obs, self._action_info(obs, self.state)

    def reset_lanes(self, mask: torch.Tensor) -> None:
        """Start the next episode in the lanes where `mask` [B] is True (partial reset)."""
        mask = mask.to(device=self.device, dtype=torch.bool)
        if not bool(mask.any()):
            return
        self.state = self._with_reset(self.state, mask)
        if self._chan_pre is not None:
            self._chan_pre = self._chan_pre.where(mask, self._empty_channel(self.state.episode))
            self._chan_post = None
        self._sight = self._restart_sight(self._sight, mask)
        self._decision = None
        self._stats = self._restart_stats(self._stats, mask)

    def _with_reset(self, state: WorldState, mask: torch.Tensor) -> WorldState:
        """`state` with the lanes where `mask` [B] is True at their next episode's start.

        Every lane's next episode is spawned and the masked ones are selected: fixed shapes
        and a few large ops instead of gathers and scatters of a data-dependent size.
        """
        return state.where(mask, self._spawn(state.episode + 1))

    def signal_state(self, state: WorldState) -> torch.Tensor:
        """Signal state of every road's approach, [B, R] long (all green without a signal)."""
        b, r = state.batch_size, self.road.num_roads
        if self.signal_plan is None or self.road.signal_group is None:
            return torch.full((b, r), SIGNAL_GREEN, dtype=torch.long, device=self.device)
        t = (state.time + state.signal_offset).unsqueeze(1)
        return self.signal_plan.state(t, self.road.signal_group.unsqueeze(0))

    def available_actions(self, state: WorldState | None = None) -> torch.Tensor:
        """Which actions each agent can carry out now, [B, A, K] bool.

        A lane change needs a lane on that side, a finished previous lane change, and the car
        outside the junction box; the other actions are always available.
        """
        st = self.state if state is None else state
        a = self.num_agents
        lane, road_id = st.lane[:, :a], st.road[:, :a]
        settled = ~self.changing_lanes(st)
        free = settled & ~self.road.in_junction(st.pos[:, :a]) & st.alive[:, :a]
        avail = torch.ones(st.batch_size, a, self.num_actions, dtype=torch.bool, device=self.device)
        avail[..., CHANGE_LANE_LEFT] = free & (lane + 1 < self.road.num_lanes[road_id])
        avail[..., CHANGE_LANE_RIGHT] = free & (lane > 0)
        return avail

    def changing_lanes(self, st: WorldState) -> torch.Tensor:
        """Which agents are still changing lanes in `st`, [B, A] bool
        (`safecav.sim.actions.lane_change_under_way`)."""
        a = self.num_agents
        return lane_change_under_way(
            st.lane[:, :a],
            st.target_lane[:, :a],
            st.d[:, :a],
            self.road.lane_width,
            self.config.lane_settled,
        )

    def knowledge(self, state: WorldState | None = None) -> Knowledge:
        """What each agent knows of each vehicle in `state` (default: the current state; with a
        channel, a foreign state is received on the current channel memory)."""
        return self._sense(self.state if state is None else state)[0]

    def _empty_channel(self, episode: torch.Tensor, lanes: torch.Tensor | None = None):
        """The channel at the start of episodes `episode` [E] of `lanes` (default: all)."""
        if self.channel is None:
            return None
        lane_hash = self._lane_hash if lanes is None else self._lane_hash[lanes]
        return empty_state(
            self.channel,
            episode.shape[0],
            self.num_agents,
            self.num_vehicles,
            lane_hash,
            episode,
            self.device,
        )

    def _sense(
        self,
        st: WorldState,
        pre: ChannelState | None = None,
        lane_hash: torch.Tensor | None = None,
    ) -> tuple[Knowledge, Received | None, ChannelState | None]:
        """Knowledge of `st`, what came through the channel and the channel after receipt.

        Without a channel, own sensing, V2V and the radar as they are now. With one, `pre`
        (default: the current memory) receives this step's packets; for the current state the
        result is cached.
        """
        sp = self.config.sensing
        if self.channel is None:
            know = knowledge(st.pos, st.width, st.alive, self.num_agents, self.road, sp, self.comm)
            return know, None, None
        current = pre is None and st is self.state
        pre = self._chan_pre if pre is None else pre
        lane_hash = self._lane_hash if lane_hash is None else lane_hash
        own = own_detection(st.pos, st.width, st.alive, self.num_agents, self.road, sp)
        got, post = receive(
            self.channel,
            st,
            own,
            radar_view(st.pos, st.alive, self.road),
            self.road,
            self.config.vehicle,
            pre,
            lane_hash,
        )
        know = Knowledge(known=got.known, source=got.source, own=own)
        if current:
            self._chan_post = post
        return know, got, post

    def commit_channel(self) -> None:
        """After a step: the channel memory the settle computed becomes the current one."""
        if self._chan_next is not None:
            (self._chan_pre, self._chan_post), self._chan_next = self._chan_next, None

    def restart_channel(self) -> None:
        """The channel, and the shield's sight memory, at the start of every lane's current
        episode (after `state` was set from outside, as the SUMO backend does)."""
        self._chan_pre, self._chan_post = self._empty_channel(self.state.episode), None
        self._sight = self._empty_sight(self.state.batch_size)
        self._decision = None

    def _empty_sight(self, batch: int) -> SightMemory | None:
        """The shield's sight memory at the start of `batch` episodes (None: none kept)."""
        return None if self.shield is None else self.shield.empty_sight(batch)

    def _restart_sight(self, sight: SightMemory | None, mask: torch.Tensor):
        """`sight` [B, ...] with the lanes where `mask` [B] is True back at nothing remembered
        (their episode restarts)."""
        if sight is None:
            return None
        empty = self._empty_sight(mask.shape[0])
        assert empty is not None
        m = mask.view(-1, 1, 1)
        return SightMemory(*(torch.where(m, e, x) for e, x in zip(empty, sight, strict=True)))

    def carry_sight(self, decision: dict[str, Any], done: torch.Tensor) -> None:
        """After a step from the state `decision` was made for: its sight memory becomes the
        next decision's, restarted in the lanes that finished (`done` [B])."""
        if self.shield is not None:
            self._sight = self._restart_sight(decision["shield"].sight, done)

    def _channel_after(self) -> ChannelState | None:
        """The channel after the current step's receipt (the next step's memory; the settle's
        `chan` argument), or None without a channel."""
        if self.channel is None:
            return None
        if self._chan_post is None:
            self._sense(self.state)
        return self._chan_post

    def step(
        self, actions: torch.Tensor
    ) -> tuple[Obs, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Apply `actions` [B, A] (long, in [0, K) or `emergency_stop`) for one decision step.

        Returns obs, reward [B, A], cost [B, A], terminated [B], truncated [B], info.
        `info["executed_actions"]` [B, A] are the actions carried out and `info["substituted"]`
        [B, A] bool marks where they differ from `actions` (only with
        `invalid_action="substitute"`; the default raises instead). With a shield,
        `info["safe_set_exits"]` [B, A] bool marks agents whose new state breaks a barrier row
        of the executed action (the other vehicles at the rows' worst case).
        """
        st = self.state
        requested = self._check_actions(actions, st)
        actions, substituted = self._allowed_actions(requested, st)
        self._stats["substitutions"] += substituted.sum(1)
        self._shield_stats(st, actions)
        decision = self._current_decision(st)
        if self.shield is None and self.compiled:
            # One graph for the whole fixed-shape step.
            chan = self._channel_after()
            new, reward, terminated, truncated, exits, settled, dist = self._fused_fn(
                st, actions, self._lane_hash, self._stats, chan
            )
            idx = (terminated | truncated).nonzero().squeeze(1)
            if idx.numel() > self.fresh_capacity:  # more than it had room for (see __init__)
                done = terminated | truncated
                settled = self._settle_lanes(
                    st, new, idx, done, *dist, reward, exits, self._stats, chan
                )
        else:
            new, reward, terminated, truncated, exits, settled, idx = self._step_eager_parts(
                st, actions, substituted
            )
        post, final_obs, obs, avail, cost, stats, final_stats, self._chan_next = settled
        info: dict[str, Any] = {
            "executed_actions": actions,
            "substituted": substituted,
            **self.exit_info(exits, st),
        }
        any_done = idx.numel() > 0
        if any_done:
            info["final_index"] = idx
            info["final_state"] = new.select(idx)
            info["final_obs"] = {k: v[idx] for k, v in final_obs.items()}
            info["episode"] = self._episode_metrics(idx, new, final_stats)
        self._stats = stats
        self.state = post
        self.commit_channel()
        self.carry_sight(decision, terminated | truncated)
        info.update(self._action_info(obs, post, avail))
        return obs, reward, cost, terminated, truncated, info

    def _step_eager_parts(self, st: WorldState, actions: torch.Tensor, substituted: torch.Tensor):
        """The step as two parts around the shield's exit check (and, eager, with the spawn
        skipped when no lane finished); returns what `_fused` does plus the finished lanes."""
        u, fallback = None, None
        if self.shield is not None:
            decision = self._current_decision(st)["shield"]
            u = decision.u if self.shield_mode == "filter" else None
            fallback = decision.fallback_u
        new, reward, distances, dist_now, terminated, truncated = self._advance_fn(
            st, actions, self._lane_hash, u, fallback
        )
        a = self.num_agents
        if self.shield is not None:
            exits = self._exits_fn(
                self._current_decision(st)["shield"],
                actions,
                new.s[:, :a] - st.s[:, :a],
                new.speed[:, :a],
            )
        else:
            exits = self.no_exits(substituted)
        done = terminated | truncated
        # One sync: which lanes finished (their final state, observation and metrics go to
        # info, and they restart). Compiled, the settle step runs on fixed shapes where it has
        # room for them (see __init__).
        idx = done.nonzero().squeeze(1)
        stats, chan = self._stats, self._channel_after()
        if self.compiled and idx.numel() <= self.fresh_capacity:
            settled = self._settle_fn(
                st, new, done, distances, dist_now, reward, exits, stats, chan
            )
        elif idx.numel() > 0:
            settled = self._settle_lanes(
                st, new, idx, done, distances, dist_now, reward, exits, stats, chan
            )
        else:
            settled = self._settle_running(st, new, distances, dist_now, reward, exits, stats, chan)
        return new, reward, terminated, truncated, exits, settled, idx

    def _fused(
        self,
        st: WorldState,
        actions: torch.Tensor,
        lane_hash: torch.Tensor,
        stats,
        chan,
        capacity: int | None = None,
    ):
        """The whole step without a shield, on fixed shapes (compiled as one graph); `chan` is
        the channel memory after the current state's receipt (None without a channel), and
        `capacity` that of `_settle`. Also returns the distances for the cost and now, for a
        caller that settles again."""
        new, reward, distances, dist_now, terminated, truncated = self._advance(
            st, actions, lane_hash, None, None
        )
        exits = self.no_exits(actions)
        done = terminated | truncated
        settled = self._settle(
            st, new, done, distances, dist_now, reward, exits, stats, chan, capacity
        )
        return new, reward, terminated, truncated, exits, settled, (distances, dist_now)

    def _advance(
        self,
        st: WorldState,
        actions: torch.Tensor,
        lane_hash: torch.Tensor,
        shield_u: torch.Tensor | None,
        fallback_u: torch.Tensor | None,
    ):
        """Controls and physics of one decision step (pure, fixed shapes: compilable).

        Returns the new state, reward [B, A], the distances for the cost (smallest of now and
        one step ahead) and now [B, A, N], terminated and truncated [B].
        """
        throttle, brake, target_lane = self._controls(st, actions, lane_hash, shield_u, fallback_u)
        before = st.clone_shallow()
        before.target_lane = target_lane
        new = physics_step(before, self.road, self.config, throttle, brake)
        return self.step_outcome(st, new, actions)

    def step_outcome(self, st: WorldState, new: WorldState, actions: torch.Tensor):
        """`new` (the physics' result from `st`) with the step's actions, time and count, and
        what the step's physics decides: the new state, reward [B, A], the distances for the
        cost (smallest of now and one step ahead) and now [B, A, N], terminated and truncated
        [B]. Shared with the SUMO backend, whose physics is SUMO's."""
        a = self.num_agents
        new.last_action = torch.cat([actions, st.last_action[:, a:]], dim=1)
        new.time = st.time + self.config.dt
        new.step = st.step + 1
        reward = self._reward(new)
        dist_now = torch.cdist(new.pos[:, :a], new.pos)  # [B, A, N]
        distances = torch.minimum(torch.cdist(st.pos[:, :a], st.pos), dist_now)
        terminated = new.crashed[:, :a].any(1) | ~new.alive[:, :a].any(1)
        truncated = (new.step >= self.config.horizon_steps) & ~terminated
        return new, reward, distances, dist_now, terminated, truncated

    def _settle(
        self, st, new, done, distances, dist_now, reward, exits, stats, chan, capacity=None
    ):
        """Cost, statistics, resets and the next observation (pure, fixed shapes: compilable).

        The finished lanes (`done` [B]) take their next episode; the lanes that go on keep
        `new`. With `capacity` C < B, only C lanes' next episodes are spawned, sensed and
        observed: the finished ones first, in lane order, then lanes that go on as padding
        (fixed shapes; B + C episodes of sensing instead of 2B). The result is then valid only
        where at most C lanes finished, which the caller checks. `chan` is the channel memory
        after the current state's receipt (None without a channel). Returns the next state, the
        observation of `new` (the final observations of the finished lanes), the next
        observation, available actions, cost, the statistics to carry on, those of the
        finished episodes and the next step's channel memory (before and after the next
        state's receipt; or None).
        """
        b = new.batch_size
        if capacity is None or capacity >= b:
            lanes, slot = None, None
            fresh = self._spawn(new.episode + 1)
        else:
            # A stable sort puts the finished lanes first, each once; `slot` maps a finished
            # lane to its row of `fresh` (the padding rows' entries are never read).
            lanes = torch.sort((~done).to(torch.uint8), stable=True).indices[:capacity]
            slot = torch.zeros_like(done, dtype=torch.long).scatter(
                0, lanes, torch.arange(capacity, device=self.device)
            )
            fresh = self._spawn(new.episode[lanes] + 1, lanes)
        spread = (lambda x: x) if slot is None else (lambda x: x[slot])
        post = new.where(done, fresh if slot is None else fresh.select(slot))
        # Sensing and observations of `new` and of the fresh episodes in one batch: half the
        # ops of two calls. The lanes that go on observe `new`.
        know_new, obs_new, obs_fresh, chan_next = self._sense_both(
            new, fresh, chan, lanes=lanes, done=done, slot=slot
        )
        obs_post = {
            k: torch.where(done.view(-1, *([1] * (v.dim() - 1))), spread(obs_fresh[k]), v)
            for k, v in obs_new.items()
        }
        outcome = (distances, dist_now, reward, exits, stats)
        settled = self._settle_tail(st, new, post, done, know_new, obs_new, obs_post, outcome)
        return (*settled, chan_next)

    def _settle_lanes(self, st, new, idx, done, distances, dist_now, reward, exits, stats, chan):
        """`_settle` for eager mode: only the finished lanes `idx` [E] are spawned, sensed and
        observed (B + E episodes of work instead of 2B; the same results)."""
        fresh = self._spawn(new.episode[idx] + 1, idx)
        post = new.index_copy(idx, fresh)
        know_new, obs_new, obs_fresh, chan_next = self._sense_both(new, fresh, chan, lanes=idx)
        obs_post = {k: v.index_copy(0, idx, obs_fresh[k]) for k, v in obs_new.items()}
        outcome = (distances, dist_now, reward, exits, stats)
        settled = self._settle_tail(st, new, post, done, know_new, obs_new, obs_post, outcome)
        return (*settled, chan_next)

    def _sense_both(
        self,
        new: WorldState,
        fresh: WorldState,
        chan: ChannelState | None,
        lanes: torch.Tensor | None = None,
        done: torch.Tensor | None = None,
        slot: torch.Tensor | None = None,
    ):
        """Knowledge of `new` and observations of `new` and `fresh` (the next episodes of
        `lanes`, default all), computed as one batch. With a channel, `new` receives on `chan`
        (the memory after the current state's receipt) and `fresh` on an empty one. Also
        returns the next step's channel memory (before and after the next state's receipt), or
        None. Where `done` [B] is given, the lanes it marks take their fresh channel memory by
        a fixed-shape select (`fresh` row `slot[b]` for lane b, or row b where `lanes` is
        None); otherwise `lanes` are exactly the finished lanes and take it by index."""
        b = new.batch_size
        both = WorldState.concat([new, fresh])
        if self.channel is None:
            know, got, _ = self._sense(both)
            chan_next = None
        else:
            assert chan is not None
            idx = self._lane_index if lanes is None else lanes
            pre_fresh = self._empty_channel(fresh.episode, idx)
            know, got, post = self._sense(
                both,
                ChannelState.concat([chan, pre_fresh]),
                torch.cat([self._lane_hash, self._lane_hash[idx]]),
            )
            post_new = post.select(torch.arange(b, device=self.device))
            post_fresh = post.select(torch.arange(b, post.sent.shape[0], device=self.device))
            if done is not None:
                if slot is not None:
                    pre_fresh, post_fresh = pre_fresh.select(slot), post_fresh.select(slot)
                chan_next = (chan.where(done, pre_fresh), post_new.where(done, post_fresh))
            else:
                chan_next = (chan.index_copy(idx, pre_fresh), post_new.index_copy(idx, post_fresh))
        obs = self._observe(both, know, got)
        know_new = Knowledge(known=know.known[:b], source=know.source[:b], own=know.own[:b])
        obs_new = {k: v[:b] for k, v in obs.items()}
        return know_new, obs_new, {k: v[b:] for k, v in obs.items()}, chan_next

    def _settle_tail(self, st, new, post, done, know_new, obs_new, obs_post, outcome):
        """Cost, statistics and available actions after a step; `outcome` is the step's
        (distances, dist_now, reward, exits, stats)."""
        distances, dist_now, reward, exits, stats = outcome
        cost = self._cost(distances, new, know_new.known)
        final_stats = self._update_stats(st, new, reward, cost, dist_now, exits, stats)
        carried = self._restart_stats(final_stats, done)
        avail = self.available_actions(post)
        return post, obs_new, obs_post, avail, cost, carried, final_stats

    def _settle_running(self, st, new, distances, dist_now, reward, exits, stats, chan):
        """`_settle` when no lane finished (eager only): the same results, without the spawn."""
        if self.channel is None:
            know, got, _ = self._sense(new)
            chan_next = None
        else:
            know, got, post = self._sense(new, chan)
            chan_next = (chan, post)
        obs = self._observe(new, know, got)
        cost = self._cost(distances, new, know.known)
        stats = self._update_stats(st, new, reward, cost, dist_now, exits, stats)
        return new, obs, obs, self.available_actions(new), cost, stats, stats, chan_next

    def no_exits(self, like: torch.Tensor) -> ExitCheck:
        """The exit check of a step without a shield (nothing to exit), [B, A] like `like`."""
        none = torch.zeros(like.shape, dtype=torch.bool, device=self.device)
        kinds = torch.zeros(*like.shape, 2 * len(ROW_KINDS), dtype=torch.bool, device=self.device)
        return ExitCheck(exit=none, shortfall=none.to(torch.float32), avoidable=none, kinds=kinds)

    def exit_info(self, exits: ExitCheck, st: WorldState) -> dict[str, torch.Tensor]:
        """The step's info entries of the exit check (agents alive at the decision only)."""
        alive = st.alive[:, : self.num_agents]
        return {
            "safe_set_exits": exits.exit & alive,
            "avoidable_exits": exits.avoidable & exits.exit & alive,
            "exit_kinds": exits.kinds & alive.unsqueeze(-1),
        }

    # --- internals ------------------------------------------------------------------------
    def _action_info(
        self, obs: Obs, state: WorldState, avail: torch.Tensor | None = None
    ) -> dict[str, Any]:
        """Available actions, and with a shield the safe ones, [B, A, K] each.

        Kept as the decision info of `state`, which the next `step` checks actions against.
        """
        avail = self.available_actions(state) if avail is None else avail
        if self.shield is None:
            info = {"available_actions": avail, "safe_actions": avail}
        else:
            result = self._solve_fn(obs, avail, self._sight)
            info = {
                "available_actions": avail,
                "safe_actions": result.safe,
                "emergency": result.emergency,
                "shield": result,
            }
        self._decision = info
        return info

    def _current_decision(self, st: WorldState) -> dict[str, Any]:
        """The decision info of the current state (recomputed after a manual reset)."""
        if self._decision is None:
            self._action_info(self._observe(st), st)
        assert self._decision is not None
        return self._decision

    def _observe(
        self, state: WorldState, know: Knowledge | None = None, got: Received | None = None
    ) -> Obs:
        if know is None:
            know, got, _ = self._sense(state)
        return observe(
            state,
            self.road,
            know,
            self.signal_state(state),
            self.num_agents,
            self.comm,
            self.config.horizon,
            self._lanes,
            got,
        )

    def _check_actions(self, actions: torch.Tensor, st: WorldState) -> torch.Tensor:
        b, a = self.num_envs, self.num_agents
        if not isinstance(actions, torch.Tensor) or actions.dtype not in (torch.int64, torch.int32):
            raise ValueError("actions must be an integer (long) tensor of shape [B, A]")
        if tuple(actions.shape) != (b, a):
            raise ValueError(
                f"actions must have shape [B, A] = [{b}, {a}], got {list(actions.shape)}"
            )
        actions = actions.to(device=self.device, dtype=torch.long)
        if bool(((actions < 0) | (actions > self.emergency_stop)).any()):
            raise ValueError(
                f"actions must lie in 0..{self.num_actions - 1} ({', '.join(self.action_names)}) "
                f"or {self.emergency_stop} (EMERGENCY_STOP)"
            )
        return actions

    def _allowed_mask(self, st: WorldState) -> torch.Tensor:
        """[B, A, K+1] bool: the actions `step` accepts now (available and, with a shield, safe;
        EMERGENCY_STOP always; anything for an agent whose vehicle has left)."""
        decision = self._current_decision(st)
        allowed = decision["available_actions"] & decision["safe_actions"]
        allowed = torch.cat([allowed, torch.ones_like(allowed[..., :1])], dim=-1)
        return allowed | ~st.alive[:, : self.num_agents].unsqueeze(-1)

    def _allowed_actions(
        self, actions: torch.Tensor, st: WorldState
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The actions to carry out [B, A] and where they were substituted [B, A] bool."""
        allowed = self._allowed_mask(st)
        ok = allowed.gather(2, actions.unsqueeze(-1)).squeeze(-1)
        if bool(ok.all()):
            return actions, torch.zeros_like(ok)
        if self.invalid_action == "raise":
            decision = self._current_decision(st)
            bad = (~ok).nonzero()[0].tolist()
            available = decision["available_actions"][bad[0], bad[1]]
            requested = int(actions[bad[0], bad[1]])
            what, key = "is unavailable", "available_actions"
            if requested < self.num_actions and bool(available[requested]):
                what, key = "is not in the shield's safe set", "safe_actions"
            raise ValueError(
                f"action {self.action_names[requested]} of agent {bad[1]} in episode lane "
                f"{bad[0]} {what} (see info['{key}']; EMERGENCY_STOP is always allowed; "
                "invalid_action='substitute' carries out the closest allowed action instead)"
            )
        return self.substitute_actions(actions, st), ~ok

    def substitute_actions(self, actions: torch.Tensor, st: WorldState | None = None):
        """The closest allowed action to each of `actions` [B, A] -> [B, A] long.

        Closest: the same lane change first (|difference of lane deltas|), then the nearest
        nominal acceleration at the current speed, then the lower index. Without any allowed
        policy action (the shield found none safe) it is EMERGENCY_STOP, the shield's fallback.
        Allowed actions are returned unchanged.
        """
        st = self.state if st is None else st
        allowed_all = self._allowed_mask(st)  # [B, A, K+1]
        allowed = allowed_all[..., : self.num_actions]
        table, a = self.actions, self.num_agents
        ids = torch.arange(self.num_actions + 1, device=self.device).expand(*actions.shape, -1)
        changing = self.changing_lanes(st).unsqueeze(-1)
        _, _, nominal = accel_band(table, self.config.vehicle, ids, st.speed[:, :a, None], changing)
        req_nominal = nominal.gather(2, actions.unsqueeze(-1))  # [B, A, 1]
        req_delta = table.lane_delta[actions].unsqueeze(-1)
        distance = (table.lane_delta[: self.num_actions] - req_delta).abs() * _LANE_MISMATCH + (
            nominal[..., : self.num_actions] - req_nominal
        ).abs()
        distance = torch.where(allowed, distance, torch.full_like(distance, torch.inf))
        closest = distance.argmin(-1)  # the first index among ties
        closest = torch.where(allowed.any(-1), closest, self.emergency_stop)
        ok = allowed_all.gather(2, actions.unsqueeze(-1)).squeeze(-1)
        return torch.where(ok, actions, closest)

    def _controls(
        self,
        st: WorldState,
        actions: torch.Tensor,
        lane_hash: torch.Tensor,
        shield_u: torch.Tensor | None = None,
        fallback_u: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Throttle, brake and target lane of every vehicle, [B, N] each.

        `shield_u` [B, A, K] are the shield's corrected accelerations (filter mode) and
        `fallback_u` [B, A] its fallback control (any shield), None without.
        """
        vp, cp = self.config.vehicle, self.config.control
        a = self.num_agents
        # Unconnected behaviour: throttle level, limited by the gap rule and the signal.
        gap, lead_v = lane_leaders(
            st.road,
            st.lane,
            st.target_lane,
            st.s,
            st.length,
            st.speed,
            st.alive,
            st.d,
            st.width,
            self.road.lane_width,
            st.heading - self.road.heading[st.road],
        )
        role = st.role
        hazard_now = st.time >= st.hazard_onset  # [B]
        reckless = (role == ROLE_HAZV) & hazard_now.unsqueeze(1)
        if self.road.has_junction:
            signal = self.signal_state(st).gather(1, st.road)
            stop_gap = junction_stop_gap(
                self.road, cp, st.road, st.s, st.speed, st.length, st.alive, signal, reckless
            )
            stop_closer = stop_gap < gap
            gap = torch.where(stop_closer, stop_gap, gap)
            lead_v = torch.where(stop_closer, torch.zeros_like(lead_v), lead_v)
        level = st.behavior
        zero = torch.zeros_like(level)
        a_level = powertrain_accel(vp, st.speed, level, zero)
        desired = self.scenario.desired_speed(level)
        a_rule = torch.minimum(
            idm_free_accel(cp, st.speed, desired), idm_interaction_accel(cp, st.speed, gap, lead_v)
        )
        follow_thr, follow_brk = throttle_brake_for(vp, st.speed, a_rule)
        limited = a_rule < a_level
        throttle = torch.where(limited, follow_thr, level)
        brake = torch.where(limited, follow_brk, zero)
        # Hazard vehicle while its hazard is active.
        keys = SpawnKeys(self.seed, self._lane_index, st.episode, st.step, lane_hash)
        h_thr, h_brk, h_active = self.scenario.hazard_pedals(st, keys)
        is_haz = (role == ROLE_HAZV) & h_active.unsqueeze(1)  # onset is inf without a hazard
        throttle = torch.where(is_haz, h_thr.unsqueeze(1), throttle)
        brake = torch.where(is_haz, h_brk.unsqueeze(1), brake)
        # CAVs: the chosen actions.
        changing = self.changing_lanes(st)
        cav_thr, cav_brk = pedals_for_action(
            self.actions, vp, actions, st.speed[:, :a], changing=changing
        )
        # Controls the shield planned are held as the mean over the physics sub-steps.
        sub = (self.config.dt / self.config.substeps, self.config.substeps)
        if shield_u is not None:
            u = shield_u  # [B, A, K] corrected accelerations
            policy_action = actions < self.num_actions
            chosen = u.gather(2, actions.clamp(max=self.num_actions - 1).unsqueeze(-1)).squeeze(-1)
            use = policy_action & torch.isfinite(chosen)
            f_thr, f_brk = pedals_for_action(
                self.actions, vp, actions, st.speed[:, :a], torch.where(use, chosen, 0.0), *sub
            )
            cav_thr = torch.where(use, f_thr, cav_thr)
            cav_brk = torch.where(use, f_brk, cav_brk)
        if fallback_u is not None:
            # No safe action: the shield's fallback control (ShieldConfig.fallback).
            fallback = fallback_u  # [B, A]
            use = (actions == self.emergency_stop) & torch.isfinite(fallback)
            e_thr, e_brk = throttle_brake_for(vp, st.speed[:, :a], torch.nan_to_num(fallback), *sub)
            cav_thr = torch.where(use, e_thr, cav_thr)
            cav_brk = torch.where(use, e_brk, cav_brk)
        throttle = torch.cat([cav_thr, throttle[:, a:]], dim=1)
        brake = torch.cat([cav_brk, brake[:, a:]], dim=1)
        target = st.target_lane[:, :a] + self.actions.lane_delta[actions]
        target = torch.cat([target, st.target_lane[:, a:]], dim=1)
        return throttle, brake, target

    def _reward(self, new: WorldState) -> torch.Tensor:
        """r_i = sum_j mu_ij ||v_j|| over the CAVs, [B, A]."""
        return new.speed[:, : self.num_agents] @ self._mu.T

    def _cost(self, distances: torch.Tensor, new: WorldState, known: torch.Tensor) -> torch.Tensor:
        """Smallest distance, now or one step ahead, to another CAV or a known vehicle, [B, A]."""
        a = self.num_agents
        counted = known | ((new.role == ROLE_CAV) & new.alive).unsqueeze(1)
        counted = counted & ~torch.eye(a, self.num_vehicles, dtype=torch.bool, device=self.device)
        dist = torch.where(counted, distances, torch.full_like(distances, self.config.cost_cap))
        return dist.amin(-1).clamp(max=self.config.cost_cap)

    def _update_stats(
        self, old: WorldState, new: WorldState, reward, cost, dist_now, exits, stats
    ) -> dict[str, torch.Tensor]:
        """The running episode statistics `stats` after this step (a new dict)."""
        a = self.num_agents
        st = dict(stats)
        alive = old.alive[:, :a]
        exit_now = exits.exit & alive
        avoid_now = exits.avoidable & exit_now
        st["safe_set_exits"] = st["safe_set_exits"] + exit_now.sum(1)
        st["exit_onsets"] = st["exit_onsets"] + (exit_now & ~st["exiting"]).sum(1)
        st["avoidable_exits"] = st["avoidable_exits"] + avoid_now.sum(1)
        st["avoidable_onsets"] = st["avoidable_onsets"] + (avoid_now & ~st["avoiding"]).sum(1)
        st["exiting"], st["avoiding"] = exit_now, avoid_now
        standing = (old.speed[:, :a] < STANDING_SPEED) & alive
        st["standing_steps"] = st["standing_steps"] + standing.sum(1)
        st["agent_steps"] = st["agent_steps"] + alive.sum(1)
        st["return"] = st["return"] + reward.mean(1)
        st["cost"] = st["cost"] + cost.mean(1)
        others = new.alive.unsqueeze(1) & ~torch.eye(
            a, self.num_vehicles, dtype=torch.bool, device=self.device
        )
        dist = torch.where(
            others & new.alive[:, :a].unsqueeze(2), dist_now, torch.full_like(dist_now, math.inf)
        )
        st["min_gap"] = torch.minimum(st["min_gap"], dist.amin((1, 2)))
        passed = (new.s[:, :a] >= self._pass_s).all(1)
        first = passed & torch.isnan(st["time_to_pass"])
        st["time_to_pass"] = torch.where(first, new.time, st["time_to_pass"])
        noncav = new.role != ROLE_CAV
        st["noncav_collision"] = st["noncav_collision"] | (
            (new.crashed & noncav & ~old.crashed).any(1) & ~(new.crashed[:, :a].any(1))
        )
        st["hazard_started"] = st["hazard_started"] | (new.time >= new.hazard_onset)
        return st

    def _shield_stats(self, st: WorldState, actions: torch.Tensor) -> None:
        """Per-episode shield statistics of the decision just taken."""
        stats = self._stats
        alive = st.alive[:, : self.num_agents]
        stats["emergency_stops"] += ((actions == self.emergency_stop) & alive).sum(1)
        if self.shield is None:
            return
        decision = self._current_decision(st)
        result = decision["shield"]
        removed = decision["available_actions"] & ~result.safe
        stats["shield_interventions"] += (removed & alive.unsqueeze(-1)).sum((1, 2))
        h = torch.where(alive, result.h_min, torch.full_like(result.h_min, math.inf))
        stats["min_barrier"] = torch.minimum(stats["min_barrier"], h.amin(1))

    def _episode_metrics(
        self, idx: torch.Tensor, new: WorldState, stats: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        a = self.num_agents
        st = stats
        return {
            "lane": idx,
            "episode": new.episode[idx],
            "collided": new.crashed[idx, :a].any(1),
            "return": st["return"][idx],
            "mean_cost": st["cost"][idx] / new.step[idx].to(torch.float32),
            "min_gap": st["min_gap"][idx],
            "time_to_pass": st["time_to_pass"][idx],
            "length": new.step[idx],
            "noncav_collision": st["noncav_collision"][idx],
            "hazard_started": st["hazard_started"][idx],
            "shield_interventions": st["shield_interventions"][idx],
            "emergency_stops": st["emergency_stops"][idx],
            "substitutions": st["substitutions"][idx],
            "safe_set_exits": st["safe_set_exits"][idx],
            "exit_onsets": st["exit_onsets"][idx],
            "avoidable_exits": st["avoidable_exits"][idx],
            "avoidable_onsets": st["avoidable_onsets"][idx],
            "standing_steps": st["standing_steps"][idx],
            "agent_steps": st["agent_steps"][idx],
            "min_barrier": st["min_barrier"][idx],
        }

"""The batched multi-agent environment: B episodes of one scenario stepped together.

`step` returns reward and cost as separate outputs (cost is a distance, see docs/design.md),
finished episodes reset themselves in place, and `info` carries the finished episodes' metrics.

The env is composed of parts that the SUMO backend (safecav/backends/sumo.py) uses too: the
action rules (`safecav.envs.actions`), the spawns (`safecav.envs.spawn`), the drivers' controls
(`safecav.envs.drivers`), the channel and sight memory (`safecav.envs.memory`), the episode
statistics (`safecav.envs.stats`) and the pure step functions (`safecav.envs.step`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import torch

from safecav.compiling import compile_static
from safecav.envs import snapshot
from safecav.envs.actions import INVALID_ACTION_MODES, ActionRules, Decision
from safecav.envs.drivers import Drivers
from safecav.envs.memory import Memory, channel_params
from safecav.envs.snapshot import EnvSnapshot, env_signature
from safecav.envs.spaces import action_spec, observation_spec
from safecav.envs.spawn import EpisodeLanes, Spawner
from safecav.envs.stats import EpisodeStats, Stats
from safecav.envs.step import (
    Advanced,
    Obs,
    Sensed,
    Settled,
    StepFunctions,
    StepPlan,
    reward_weights,
)
from safecav.safety import SHIELD_MODES, Shield, ShieldConfig
from safecav.safety.exits import ExitCheck
from safecav.scenarios import Scenario
from safecav.sim.channel import ChannelState
from safecav.sim.sensing import Knowledge
from safecav.sim.state import WorldState
from safecav.sim.world import WorldConfig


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
        self.device = torch.device(device)
        self.road = scenario.road_map().to(self.device)
        self.num_agents = scenario.num_agents
        self.num_vehicles = scenario.num_vehicles
        self.rules = ActionRules.of_config(
            config, self.road, self.num_agents, invalid_action, self.device
        )
        self.actions, self.action_names = self.rules.table, self.rules.names
        self.num_actions, self.emergency_stop = self.rules.num_actions, self.rules.emergency_stop
        if isinstance(first_lane, bool) or not isinstance(first_lane, int) or first_lane < 0:
            raise ValueError(f"first_lane must be a non-negative integer, got {first_lane!r}")
        self.lanes = EpisodeLanes.first(seed, num_envs, first_lane, self.device)
        mu = reward_weights(config, self.num_agents, self.device)
        self.channel = channel_params(config, self.road, self.num_agents) if comm else None
        self.spawner = Spawner(scenario, self.road, config.vehicle, self.lanes, self.device)
        self.drivers = Drivers(scenario, config, self.road, self.rules, self.lanes, self.device)
        self.signal_plan = self.drivers.signal_plan
        a, n, pass_s = self.num_agents, self.num_vehicles, scenario.pass_line()
        self.episode_stats = EpisodeStats(a, n, pass_s, self.emergency_stop, self.device)
        self.steps = StepFunctions(
            config,
            self.road,
            comm,
            self.channel,
            mu,
            self.rules,
            self.drivers,
            self.spawner,
            self.episode_stats,
            self.lanes,
        )
        self.shield_mode = shield
        self.shield = None
        if shield != "off":
            self.shield = Shield(
                shield_config or ShieldConfig(),
                scenario,
                config,
                mode=shield,
                comm=comm,
                channel=self.channel,
                device=self.device,
            )
        self.memory = Memory(
            self.channel, self.num_agents, self.num_vehicles, self.lanes, self.shield, self.device
        )
        self.state: WorldState = self.spawn(torch.zeros_like(self.lanes.lane_index))
        self.memory.restart(self.state.episode)
        # The running statistics of every lane's current episode (`safecav.envs.stats`).
        self.stats: Stats = self.episode_stats.fresh(num_envs)
        self._started = False
        self._decision: Decision | None = None  # the current state's (None: not computed)
        self.compiled = compile
        # Compiled, a step spawns, senses and observes the next episodes of at most this many
        # finished lanes (fixed shapes); a step where more lanes finish settles them eagerly
        # (`StepFunctions.settle_lanes`: rare, e.g. when every lane's horizon ends at once; a
        # second graph at full width would compile, 30-40 s, in the middle of a run).
        # Spawning, sensing and observing every lane's next episode doubled the sensing and
        # observation work of a step (docs/benchmarks.md, "Compiled step before and after the
        # capped settle").
        self.fresh_capacity = max(1, math.ceil(num_envs / 4))
        steps = self.steps
        self._advance_fn = steps.advance
        self._settle_fn = steps.settle
        self._fused_fn = steps.fused
        self._solve_fn = self.shield.solve if self.shield is not None else None
        self._exits_fn = self.shield.exits if self.shield is not None else None
        if compile:
            # Static shapes: B, N, A are fixed for the env's life. Without a shield the whole
            # step is one graph; with one, four: the physics, the shield's exit check, the
            # settling (resets, next observation) and the shield's verdict on the next state.
            # The verdict's sight lines and pull-out paths run on the cases they decide
            # (`nonzero`) inside its graph: on fixed shapes every agent's pull-out path made it
            # slower than eager (highway-hard B = 512, 2 threads: 12 against 23 ms eager
            # with the subset, 26 ms for the pull-out alone without it;
            # docs/benchmarks/shield-latency.md). The eager functions are the reference.
            with_channel = self.channel is not None
            if self.shield is None:
                capped = functools.partial(steps.fused, capacity=self.fresh_capacity)
                self._fused_fn = compile_static(capped, store_shared=with_channel)
            else:
                self._advance_fn = compile_static(steps.advance)
                capped = functools.partial(steps.settle, capacity=self.fresh_capacity)
                self._settle_fn = compile_static(capped, store_shared=with_channel)
                self._solve_fn = compile_static(
                    self.shield.solve, data_dependent=True, store_shared=True
                )
                self._exits_fn = compile_static(self.shield.exits)

    @property
    def comm(self) -> bool:
        """Whether the agents share over V2X (and hear the roadside radar); fixed when the env
        is built, since the shield is built for it (`Shield(..., comm=)`)."""
        return self.steps.comm

    @property
    def seed(self) -> int:
        """The seed of the episodes the lanes play (`reset(seed=...)` changes it)."""
        return self.lanes.seed

    # --- public API -----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[Obs, dict[str, Any]]:
        """Start new episodes in every lane.

        With a `seed`, episode counters restart, so `reset(seed=s)` replays the same episodes;
        without one, every lane moves on to its next episode (the first call after construction
        starts episode 0 of the constructor's seed).
        """
        if seed is not None:
            self.lanes.reseed(seed)
            episode = torch.zeros_like(self.lanes.lane_index)
        elif not self._started:
            episode = torch.zeros_like(self.lanes.lane_index)
        else:
            episode = self.state.episode + 1
        self._started = True
        self.state = self.spawn(episode)
        self.memory.restart(episode)
        self.stats = self.episode_stats.fresh(self.num_envs)
        obs = self._observe(self.state)
        return obs, self.decide(obs, self.state)

    def observe(self, state: WorldState | None = None) -> Obs:
        """The observation dict of `state` (default: the current state)."""
        return self._observe(self.state if state is None else state)

    @property
    def observation_spec(self) -> dict[str, Any]:
        """Every key of `observe()` with its shape per agent (without [B, A]) and dtype, and
        for the feature tables every feature's name, unit, frame and bounds: a dict key ->
        `safecav.envs.spaces.FieldSpec` (docs/observation.md lists them)."""
        return observation_spec(self)

    @property
    def action_spec(self) -> Any:
        """The action set, a `safecav.envs.spaces.ActionSpec`: the K policy actions
        (`action_names`) and EMERGENCY_STOP at index K (`emergency_stop`), which lies outside
        the policy's Discrete(K) but is what the env executes when no action is safe."""
        return action_spec(self)

    def state_dict(self) -> dict[str, Any]:
        """World state, running episode statistics and the channel's memory, as tensors (for
        checkpoints)."""
        state = {f.name: getattr(self.state, f.name) for f in dataclasses.fields(self.state)}
        return {"state": state, "stats": dict(self.stats), **self.memory.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue exactly from `state_dict()` of an env built with the same arguments."""
        self.state = WorldState(**state["state"])
        self.stats = dict(state["stats"])
        self.memory.load_state_dict(state, self.num_envs)
        self._started = True
        self._decision = None

    def snapshot(self, lanes: torch.Tensor | None = None) -> EnvSnapshot:
        """The full state of batch lanes `lanes` [L] (default: all), RNG keys and channel and
        sight memory included: `restore` continues them bit-exact (`safecav.envs.snapshot`)."""
        return snapshot.take(
            self.state, self.stats, self.memory, self.lanes, env_signature(self), lanes
        )

    def restore(
        self,
        saved: EnvSnapshot,
        lanes: torch.Tensor | None = None,
        rows: torch.Tensor | None = None,
    ) -> tuple[Obs, dict[str, Any]]:
        """Continue batch lane `lanes[i]` from row `rows[i]` of the snapshot `saved` (defaults:
        row i into lane i), in this env or another built with the same arguments and seed (any
        batch size; rows may repeat, lanes may not); the other lanes go on unchanged. Returns
        the observation and action info of the new current state."""
        self.state, self.stats = snapshot.put(
            saved,
            self.state,
            self.stats,
            self.memory,
            self.lanes,
            env_signature(self),
            lanes,
            rows,
        )
        self._started = True
        self._decision = None
        return self.current()

    def current(self) -> tuple[Obs, dict[str, Any]]:
        """Observation and action info (available, safe actions) of the current state."""
        obs = self._observe(self.state)
        return obs, self.decide(obs, self.state)

    def reset_lanes(self, mask: torch.Tensor) -> None:
        """Start the next episode in the lanes where `mask` [B] is True (partial reset)."""
        mask = mask.to(device=self.device, dtype=torch.bool)
        if not bool(mask.any()):
            return
        # Every lane's next episode is spawned and the masked ones are selected: fixed shapes
        # and a few large ops instead of gathers and scatters of a data-dependent size.
        self.state = self.state.where(mask, self.spawn(self.state.episode + 1))
        self.memory.restart_lanes(mask, self.state.episode)
        self._decision = None
        self.stats = self.episode_stats.restart(self.stats, mask)

    def spawn(self, episode: torch.Tensor, lanes: torch.Tensor | None = None) -> WorldState:
        """Initial states of episode `episode` [E] of the batch lanes `lanes` [E] (default:
        all)."""
        return self.spawner.spawn(episode, lanes)

    def signal_state(self, state: WorldState) -> torch.Tensor:
        """Signal state of every road's approach, [B, R] long (all green without a signal)."""
        return self.drivers.signal_state(state)

    def available_actions(self, state: WorldState | None = None) -> torch.Tensor:
        """Which actions each agent can carry out now, [B, A, K] bool.

        A lane change needs a lane on that side, a finished previous lane change, and the car
        outside the junction box; the other actions are always available.
        """
        return self.rules.available(self.state if state is None else state)

    def action_mask(self, decision: Decision | None = None) -> torch.Tensor:
        """[B, A, K+1] bool, the mask of the Discrete(K+1) action space that the PettingZoo and
        TorchRL envs expose: the available (and, with a shield, safe) policy actions, and
        EMERGENCY_STOP exactly where none is (`ActionRules.action_mask`). `decision`: a step's
        or reset's info (default: the current state's decision)."""
        return self.rules.action_mask(self.current_decision() if decision is None else decision)

    def final_action_mask(self, info: dict[str, Any]) -> torch.Tensor:
        """[E, A, K+1] bool, the mask of a step's finished lanes (`info["final_index"]`) at
        their final state (`info["final_state"]`): the episode is over, so no shield; the
        available actions, the emergency stop only where none is."""
        final = self.available_actions(info["final_state"])
        return self.action_mask({"available_actions": final, "safe_actions": final})

    def changing_lanes(self, st: WorldState) -> torch.Tensor:
        """Which agents are still changing lanes in `st`, [B, A] bool
        (`safecav.sim.actions.lane_change_under_way`)."""
        return self.rules.changing_lanes(st)

    def substitute_actions(
        self, actions: torch.Tensor, st: WorldState | None = None
    ) -> torch.Tensor:
        """The closest allowed action to each of `actions` [B, A] -> [B, A] long, under the
        current state's decision (`ActionRules.substitute`: the same lane change first, then
        the nearest nominal acceleration, then the lower index; EMERGENCY_STOP without any
        allowed policy action). Allowed actions are returned unchanged."""
        st = self.state if st is None else st
        return self.rules.substitute(actions, self.current_decision(), st)

    def knowledge(self, state: WorldState | None = None) -> Knowledge:
        """What each agent knows of each vehicle in `state` (default: the current state; with a
        channel, a foreign state is received on the current channel memory)."""
        return self._sense(self.state if state is None else state).knowledge

    # --- sensing and memory -----------------------------------------------------------------
    def _sense(self, st: WorldState) -> Sensed:
        """Knowledge of `st` on the current channel memory; for the current state the channel
        after its receipt is kept (`Memory.after`)."""
        if self.channel is None:
            return self.steps.sense(st, None, None)
        sensed = self.steps.sense(st, self.memory.before, self.lanes.lane_hash)
        if st is self.state:
            self.memory.after = sensed.channel
        return sensed

    def _observe(self, state: WorldState) -> Obs:
        know, got, _ = self._sense(state)
        return self.steps.observe(state, know, got)

    def channel_after_receipt(self) -> ChannelState | None:
        """The channel after the current state's receipt (the next step's memory; the settle's
        `chan` argument), or None without a channel."""
        if self.channel is None:
            return None
        if self.memory.after is None:
            self._sense(self.state)
        return self.memory.after

    def carry_sight(self, decision: Decision, done: torch.Tensor) -> None:
        """After a step from the state `decision` was made for: its sight memory becomes the
        next decision's, restarted in the lanes that finished (`done` [B])."""
        self.memory.carry_sight(decision, done)

    def start_from(self, state: WorldState) -> None:
        """`state`, set from outside (the SUMO backend's read-back of its first step), as the
        start of every lane's current episode: channel, sight memory and statistics start
        empty."""
        self.state = state
        self.memory.restart(state.episode)
        self.stats = self.episode_stats.fresh(state.batch_size)
        self._started = True
        self._decision = None

    # --- the decision and the parts of a step ---------------------------------------------
    def decide(self, obs: Obs, state: WorldState, avail: torch.Tensor | None = None) -> Decision:
        """The decision info of the current state `state` (observed as `obs`; `avail` its
        available actions when known): available actions, and with a shield the safe ones,
        [B, A, K] each. Kept as the current decision, which the next `step` checks actions
        against."""
        avail = self.available_actions(state) if avail is None else avail
        if self.shield is None:
            info = {"available_actions": avail, "safe_actions": avail}
        else:
            result = self._solve_fn(obs, avail, self.memory.sight)
            info = {
                "available_actions": avail,
                "safe_actions": result.safe,
                "emergency": result.emergency,
                "shield": result,
            }
        self._decision = info
        return info

    def current_decision(self) -> Decision:
        """The decision info of the current state (computed after a manual reset)."""
        if self._decision is None:
            self.decide(self._observe(self.state), self.state)
        assert self._decision is not None
        return self._decision

    def begin_step(self, actions: torch.Tensor) -> StepPlan:
        """The first part of `step` (the SUMO backend's too): `actions` checked against the
        current decision (a ValueError, or substituted), counted in the statistics, and the
        shield's controls for the drivers."""
        st = self.state
        requested = self.rules.check(actions, self.num_envs)
        decision = self.current_decision()
        executed, substituted = self.rules.enforce(requested, decision, st)
        self.episode_stats.count_decision(self.stats, st, executed, substituted, decision)
        shield_u, fallback_u = None, None
        if self.shield is not None:
            result = decision["shield"]
            shield_u = result.u if self.shield_mode == "filter" else None
            fallback_u = result.fallback_u
        return StepPlan(st, executed, substituted, decision, shield_u, fallback_u)

    def exit_check(self, plan: StepPlan, new: WorldState) -> ExitCheck:
        """The shield's safe-set exit check of the step from `plan.state` to `new` (nothing
        exits without a shield)."""
        if self.shield is None:
            return self.steps.no_exits(plan.substituted)
        a, st = self.num_agents, plan.state
        result = plan.decision["shield"]
        return self._exits_fn(result, plan.actions, new.s[:, :a] - st.s[:, :a], new.speed[:, :a])

    def step_info(self, plan: StepPlan, exits: ExitCheck) -> dict[str, Any]:
        """The info entries every step has: the executed actions, the substitutions and the
        exit check's."""
        return {
            "executed_actions": plan.actions,
            "substituted": plan.substituted,
            **self.steps.exit_info(exits, plan.state),
        }

    def finish_step(self, plan: StepPlan, settled: Settled, done: torch.Tensor) -> None:
        """The last part of `step`: the settled state, statistics and memory become current
        (`done` [B]: the lanes whose episode finished)."""
        self.memory.pending = settled.channel
        self.stats = settled.stats
        self.state = settled.state
        self.memory.commit()
        self.carry_sight(plan.decision, done)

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
        plan = self.begin_step(actions)
        st = plan.state
        if self.shield is None and self.compiled:
            # One graph for the whole fixed-shape step.
            chan = self.channel_after_receipt()
            advanced, exits, settled = self._fused_fn(
                st, plan.actions, self.lanes.lane_hash, self.stats, chan
            )
            done = advanced.terminated | advanced.truncated
            idx = done.nonzero().squeeze(1)
            if idx.numel() > self.fresh_capacity:  # more than it had room for (see __init__)
                settled = self.steps.settle_lanes(st, advanced, idx, done, exits, self.stats, chan)
        else:
            advanced, exits, settled, idx = self._step_eager_parts(plan)
        new = advanced.state
        info = self.step_info(plan, exits)
        if idx.numel() > 0:
            info["final_index"] = idx
            info["final_state"] = new.select(idx)
            info["final_obs"] = {k: v[idx] for k, v in settled.final_obs.items()}
            info["episode"] = self.episode_stats.metrics(idx, new, settled.final_stats)
        self.finish_step(plan, settled, advanced.terminated | advanced.truncated)
        info.update(self.decide(settled.obs, settled.state, settled.available))
        return (
            settled.obs,
            advanced.reward,
            settled.cost,
            advanced.terminated,
            advanced.truncated,
            info,
        )

    def _step_eager_parts(self, plan: StepPlan):
        """The step as two parts around the shield's exit check (and, eager, with the spawn
        skipped when no lane finished); returns what the fused step does plus the finished
        lanes."""
        st = plan.state
        advanced: Advanced = self._advance_fn(
            st, plan.actions, self.lanes.lane_hash, plan.shield_u, plan.fallback_u
        )
        exits = self.exit_check(plan, advanced.state)
        done = advanced.terminated | advanced.truncated
        # One sync: which lanes finished (their final state, observation and metrics go to
        # info, and they restart). Compiled, the settle step runs on fixed shapes where it has
        # room for them (see __init__).
        idx = done.nonzero().squeeze(1)
        stats, chan = self.stats, self.channel_after_receipt()
        if self.compiled and idx.numel() <= self.fresh_capacity:
            settled = self._settle_fn(st, advanced, done, exits, stats, chan)
        elif idx.numel() > 0:
            settled = self.steps.settle_lanes(st, advanced, idx, done, exits, stats, chan)
        else:
            settled = self.steps.settle_running(st, advanced, exits, stats, chan)
        return advanced, exits, settled, idx

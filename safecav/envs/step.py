"""The pure parts of a decision step of the batched env (fixed shapes: compilable), shared with
the SUMO backend, which replaces the physics by SUMO's.

A step is: the controls and physics (`StepFunctions.advance`, or SUMO and then
`StepFunctions.outcome`), the shield's exit check, then the settle (`StepFunctions.settle` and
its eager variants): cost, statistics, resets of the finished lanes and the next observation.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from safecav.envs.actions import ActionRules, Decision
from safecav.envs.drivers import Drivers
from safecav.envs.memory import ChannelPair
from safecav.envs.spawn import EpisodeLanes, Spawner
from safecav.envs.stats import EpisodeStats, Stats
from safecav.safety.exits import ExitCheck
from safecav.safety.shield import ROW_KINDS
from safecav.sim.channel import ChannelParams, ChannelState, Received, empty_state, receive
from safecav.sim.observation import lane_nodes, observe
from safecav.sim.road import RoadMap
from safecav.sim.sensing import Knowledge, knowledge, own_detection, radar_view
from safecav.sim.state import ROLE_CAV, WorldState
from safecav.sim.world import WorldConfig, physics_step

Obs = dict[str, torch.Tensor]


class Advanced(NamedTuple):
    """The physics' part of a step: where it took the world and what that decides."""

    state: WorldState  # the new state (the finished lanes not yet reset)
    reward: torch.Tensor  # [B, A]
    distances: torch.Tensor  # [B, A, N] for the cost: the smaller of now and before [m]
    dist_now: torch.Tensor  # [B, A, N] between the vehicles of the new state [m]
    terminated: torch.Tensor  # [B] bool: an agent crashed or none is left
    truncated: torch.Tensor  # [B] bool: the horizon


class Settled(NamedTuple):
    """The settle's part of a step: what the env goes on with."""

    state: WorldState  # the next state: the finished lanes at their next episode's start
    final_obs: Obs  # observation of `Advanced.state` (the finished lanes' final ones)
    obs: Obs  # observation of the next state
    available: torch.Tensor  # [B, A, K] bool, the next state's available actions
    cost: torch.Tensor  # [B, A] [m]
    stats: Stats  # the statistics to carry on (the finished lanes' restarted)
    final_stats: Stats  # the statistics after the step (the finished episodes' final ones)
    channel: ChannelPair | None  # the next state's channel memory (before, after receipt)


class FusedStep(NamedTuple):
    """The whole step without a shield (one compiled graph)."""

    advanced: Advanced
    exits: ExitCheck
    settled: Settled


class StepPlan(NamedTuple):
    """What a step carries out from the current state (`BatchedEnv.begin_step`, in
    safecav/envs/batched.py)."""

    state: WorldState  # the state the step starts from
    actions: torch.Tensor  # [B, A] long, the actions carried out
    substituted: torch.Tensor  # [B, A] bool, where they differ from the requested ones
    decision: Decision  # the state's decision info, which the actions were checked against
    shield_u: torch.Tensor | None  # [B, A, K] the shield's corrected accelerations (filter)
    fallback_u: torch.Tensor | None  # [B, A] the shield's fallback control (any shield)


class Sensed(NamedTuple):
    """What the agents know of a state."""

    knowledge: Knowledge
    received: Received | None  # what came through the channel (None without one)
    channel: ChannelState | None  # the channel memory after this receipt (None without one)


def reward_weights(config: WorldConfig, num_agents: int, device: torch.device) -> torch.Tensor:
    """mu [A, A]: the weight of CAV j's speed in CAV i's reward (`WorldConfig.reward_weights`;
    default uniform)."""
    a, weights = num_agents, config.reward_weights
    if weights is None:
        return torch.full((a, a), 1.0 / a, device=device)
    mu = torch.tensor(weights, dtype=torch.float32, device=device)
    if mu.shape != (a, a) or (mu < 0).any():
        raise ValueError(f"reward_weights must be a non-negative {a}x{a} matrix")
    return mu


class StepFunctions:
    """The pure functions of a decision step of one env (see the module docstring)."""

    def __init__(
        self,
        config: WorldConfig,
        road: RoadMap,
        comm: bool,
        channel: ChannelParams | None,
        mu: torch.Tensor,
        rules: ActionRules,
        drivers: Drivers,
        spawner: Spawner,
        episode_stats: EpisodeStats,
        lanes: EpisodeLanes,
    ):
        """`channel`: the V2X channel's settings (None without one); `mu` [A, A]: the reward
        weights of the other CAVs' speeds."""
        self.config = config
        self.road = road
        self.comm = comm
        self.channel = channel
        self.mu = mu
        self.rules = rules
        self.drivers = drivers
        self.spawner = spawner
        self.episode_stats = episode_stats
        self.lanes = lanes
        self.num_agents = rules.num_agents
        self.num_vehicles = episode_stats.num_vehicles
        self.device = episode_stats.device
        self.lane_nodes = lane_nodes(road)

    # --- sensing and observation ----------------------------------------------------------
    def sense(
        self, st: WorldState, pre: ChannelState | None, lane_hash: torch.Tensor | None
    ) -> Sensed:
        """Knowledge of `st`. Without a channel, own sensing, V2V and the radar as they are
        now; with one, the channel memory `pre` receives this step's packets (`lane_hash` [B]:
        the lanes' `EpisodeLanes.lane_hash`)."""
        sp = self.config.sensing
        if self.channel is None:
            know = knowledge(st.pos, st.width, st.alive, self.num_agents, self.road, sp, self.comm)
            return Sensed(know, None, None)
        assert pre is not None and lane_hash is not None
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
        return Sensed(Knowledge(known=got.known, source=got.source, own=own), got, post)

    def observe(self, state: WorldState, know: Knowledge, got: Received | None) -> Obs:
        """The observation dict of `state` from what the agents know of it."""
        return observe(
            state,
            self.road,
            know,
            self.drivers.signal_state(state),
            self.num_agents,
            self.comm,
            self.config.horizon,
            self.lane_nodes,
            got,
        )

    # --- physics --------------------------------------------------------------------------
    def advance(
        self,
        st: WorldState,
        actions: torch.Tensor,
        lane_hash: torch.Tensor,
        shield_u: torch.Tensor | None,
        fallback_u: torch.Tensor | None,
    ) -> Advanced:
        """Controls and physics of one decision step (`Drivers.controls` for the arguments)."""
        throttle, brake, target_lane = self.drivers.controls(
            st, actions, lane_hash, shield_u, fallback_u
        )
        before = st.clone_shallow()
        before.target_lane = target_lane
        new = physics_step(before, self.road, self.config, throttle, brake)
        return self.outcome(st, new, actions)

    def outcome(self, st: WorldState, new: WorldState, actions: torch.Tensor) -> Advanced:
        """`new` (the physics' result from `st`) with the step's actions, time and count, and
        what the step's physics decides. Shared with the SUMO backend, whose physics is
        SUMO's."""
        a = self.num_agents
        new.last_action = torch.cat([actions, st.last_action[:, a:]], dim=1)
        new.time = st.time + self.config.dt
        new.step = st.step + 1
        reward = self.reward(new)
        dist_now = torch.cdist(new.pos[:, :a], new.pos)  # [B, A, N]
        distances = torch.minimum(torch.cdist(st.pos[:, :a], st.pos), dist_now)
        terminated = new.crashed[:, :a].any(1) | ~new.alive[:, :a].any(1)
        truncated = (new.step >= self.config.horizon_steps) & ~terminated
        return Advanced(new, reward, distances, dist_now, terminated, truncated)

    def reward(self, new: WorldState) -> torch.Tensor:
        """r_i = sum_j mu_ij ||v_j|| over the CAVs, [B, A]."""
        return new.speed[:, : self.num_agents] @ self.mu.T

    def cost(self, distances: torch.Tensor, new: WorldState, known: torch.Tensor) -> torch.Tensor:
        """Smallest distance, now or one step ahead, to another CAV or a known vehicle, [B, A]
        [m]."""
        a = self.num_agents
        counted = known | ((new.role == ROLE_CAV) & new.alive).unsqueeze(1)
        counted = counted & ~torch.eye(a, self.num_vehicles, dtype=torch.bool, device=self.device)
        dist = torch.where(counted, distances, torch.full_like(distances, self.config.cost_cap))
        return dist.amin(-1).clamp(max=self.config.cost_cap)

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

    # --- whole steps and settles ----------------------------------------------------------
    def fused(
        self,
        st: WorldState,
        actions: torch.Tensor,
        lane_hash: torch.Tensor,
        stats: Stats,
        chan: ChannelState | None,
        capacity: int | None = None,
    ) -> FusedStep:
        """The whole step without a shield, on fixed shapes (compiled as one graph); `chan` is
        the channel memory after the current state's receipt (None without a channel), and
        `capacity` that of `settle`."""
        advanced = self.advance(st, actions, lane_hash, None, None)
        exits = self.no_exits(actions)
        done = advanced.terminated | advanced.truncated
        settled = self.settle(st, advanced, done, exits, stats, chan, capacity)
        return FusedStep(advanced, exits, settled)

    def settle(
        self,
        st: WorldState,
        advanced: Advanced,
        done: torch.Tensor,
        exits: ExitCheck,
        stats: Stats,
        chan: ChannelState | None,
        capacity: int | None = None,
    ) -> Settled:
        """Cost, statistics, resets and the next observation after the step from `st` (pure,
        fixed shapes: compilable).

        The finished lanes (`done` [B]) take their next episode; the lanes that go on keep
        `advanced.state`. With `capacity` C < B, only C lanes' next episodes are spawned,
        sensed and observed: the finished ones first, in lane order, then lanes that go on as
        padding (fixed shapes; B + C episodes of sensing instead of 2B). The result is then
        valid only where at most C lanes finished, which the caller checks. `chan` is the
        channel memory after the current state's receipt (None without a channel).
        """
        new = advanced.state
        b = new.batch_size
        if capacity is None or capacity >= b:
            lanes, slot = None, None
            fresh = self.spawner.spawn(new.episode + 1)
        else:
            # A stable sort puts the finished lanes first, each once; `slot` maps a finished
            # lane to its row of `fresh` (the padding rows' entries are never read).
            lanes = torch.sort((~done).to(torch.uint8), stable=True).indices[:capacity]
            slot = torch.zeros_like(done, dtype=torch.long).scatter(
                0, lanes, torch.arange(capacity, device=self.device)
            )
            fresh = self.spawner.spawn(new.episode[lanes] + 1, lanes)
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
        return self._settle_tail(
            st, advanced, post, done, know_new, obs_new, obs_post, exits, stats, chan_next
        )

    def settle_lanes(
        self,
        st: WorldState,
        advanced: Advanced,
        idx: torch.Tensor,
        done: torch.Tensor,
        exits: ExitCheck,
        stats: Stats,
        chan: ChannelState | None,
    ) -> Settled:
        """`settle` for eager mode: only the finished lanes `idx` [E] are spawned, sensed and
        observed (B + E episodes of work instead of 2B; the same results)."""
        new = advanced.state
        fresh = self.spawner.spawn(new.episode[idx] + 1, idx)
        post = new.index_copy(idx, fresh)
        know_new, obs_new, obs_fresh, chan_next = self._sense_both(new, fresh, chan, lanes=idx)
        obs_post = {k: v.index_copy(0, idx, obs_fresh[k]) for k, v in obs_new.items()}
        return self._settle_tail(
            st, advanced, post, done, know_new, obs_new, obs_post, exits, stats, chan_next
        )

    def settle_running(
        self,
        st: WorldState,
        advanced: Advanced,
        exits: ExitCheck,
        stats: Stats,
        chan: ChannelState | None,
    ) -> Settled:
        """`settle` when no lane finished (eager only; the SUMO backend's, which restarts its
        finished episode itself): the same results, without the spawn."""
        new = advanced.state
        if self.channel is None:
            know, got, _ = self.sense(new, None, None)
            chan_next = None
        else:
            assert chan is not None
            know, got, post = self.sense(new, chan, self.lanes.lane_hash)
            chan_next = (chan, post)
        obs = self.observe(new, know, got)
        cost = self.cost(advanced.distances, new, know.known)
        stats = self.episode_stats.after_step(
            st, new, advanced.reward, cost, advanced.dist_now, exits, stats
        )
        avail = self.rules.available(new)
        return Settled(new, obs, obs, avail, cost, stats, stats, chan_next)

    def _sense_both(
        self,
        new: WorldState,
        fresh: WorldState,
        chan: ChannelState | None,
        lanes: torch.Tensor | None = None,
        done: torch.Tensor | None = None,
        slot: torch.Tensor | None = None,
    ) -> tuple[Knowledge, Obs, Obs, ChannelPair | None]:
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
            know, got, _ = self.sense(both, None, None)
            chan_next = None
        else:
            assert chan is not None
            hashed = self.lanes.lane_hash
            idx = self.lanes.lane_index if lanes is None else lanes
            pre_fresh = empty_state(
                self.channel,
                fresh.episode.shape[0],
                self.num_agents,
                self.num_vehicles,
                hashed[idx],
                fresh.episode,
                self.device,
            )
            know, got, post = self.sense(
                both, ChannelState.concat([chan, pre_fresh]), torch.cat([hashed, hashed[idx]])
            )
            assert post is not None
            post_new = post.select(torch.arange(b, device=self.device))
            post_fresh = post.select(torch.arange(b, post.sent.shape[0], device=self.device))
            if done is not None:
                if slot is not None:
                    pre_fresh, post_fresh = pre_fresh.select(slot), post_fresh.select(slot)
                chan_next = (chan.where(done, pre_fresh), post_new.where(done, post_fresh))
            else:
                chan_next = (chan.index_copy(idx, pre_fresh), post_new.index_copy(idx, post_fresh))
        obs = self.observe(both, know, got)
        know_new = Knowledge(known=know.known[:b], source=know.source[:b], own=know.own[:b])
        obs_new = {k: v[:b] for k, v in obs.items()}
        return know_new, obs_new, {k: v[b:] for k, v in obs.items()}, chan_next

    def _settle_tail(
        self,
        st: WorldState,
        advanced: Advanced,
        post: WorldState,
        done: torch.Tensor,
        know_new: Knowledge,
        obs_new: Obs,
        obs_post: Obs,
        exits: ExitCheck,
        stats: Stats,
        chan_next: ChannelPair | None,
    ) -> Settled:
        """Cost, statistics and available actions after a step."""
        new = advanced.state
        cost = self.cost(advanced.distances, new, know_new.known)
        final_stats = self.episode_stats.after_step(
            st, new, advanced.reward, cost, advanced.dist_now, exits, stats
        )
        carried = self.episode_stats.restart(final_stats, done)
        avail = self.rules.available(post)
        return Settled(post, obs_new, obs_post, avail, cost, carried, final_stats, chan_next)

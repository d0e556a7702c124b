"""What the batched env remembers from step to step besides the world state and the episode
statistics: the V2X channel's memory (packets in flight, what each agent received) and the
shield's sight memory at a junction."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from safecav.config import ConfigError
from safecav.envs.actions import Decision
from safecav.envs.spawn import EpisodeLanes
from safecav.safety.phantoms import SightMemory
from safecav.sim.channel import ChannelParams, ChannelState, empty_state
from safecav.sim.road import RoadMap
from safecav.sim.world import WorldConfig

ChannelPair = tuple[ChannelState, ChannelState]
"""The channel memory of a state before and after that state's receipt."""


def channel_params(config: WorldConfig, road: RoadMap, num_agents: int) -> ChannelParams | None:
    """The V2X channel's settings of `config` on `road`, None for the perfect channel
    (ConfigError for a fault sender that is no agent)."""
    params = config.channel
    if params is None:
        return None
    # How fast a vehicle can move sideways, from this road and the path tracker (see
    # `ChannelParams.lateral_speed`).
    params = dataclasses.replace(
        params,
        lateral_speed=road.lane_width / config.control.lookahead_time,
        progress_ratio=config.control.lookahead_min
        / math.hypot(config.control.lookahead_min, road.lane_width),
        max_age=config.max_age(has_radar=road.radar_position is not None),
    )
    if config.v2x_fault_sender >= num_agents:
        raise ConfigError(
            f"v2x_fault_sender must be an agent index in [0, {num_agents - 1}], "
            f"got {config.v2x_fault_sender}"
        )
    return params


class Memory:
    """The channel and sight memory of the current state of every lane.

    `before` is the channel memory before the current state's receipt (None without a
    channel), `after` the memory after it (a cache, None until computed: it is what the next
    step starts from), `pending` the next state's (before, after) as the step computed it,
    which `commit` makes current once the step is over. `sight` is the shield's sight memory
    for the current state's decision (None: nothing to remember, no shield or no junction
    phantoms).
    """

    def __init__(
        self,
        channel: ChannelParams | None,
        num_agents: int,
        num_vehicles: int,
        lanes: EpisodeLanes,
        shield: Any,
        device: torch.device,
    ):
        """`channel`: the channel's settings, None without V2X communication; `shield`: the
        shield whose sight memory is kept (its `empty_sight`), None without one."""
        self.channel = channel
        self.num_agents = num_agents
        self.num_vehicles = num_vehicles
        self.lanes = lanes
        self.shield = shield
        self.device = device
        self.before: ChannelState | None = None
        self.after: ChannelState | None = None
        self.pending: ChannelPair | None = None
        self.sight: SightMemory | None = None

    # --- channel --------------------------------------------------------------------------
    def empty_channel(
        self, episode: torch.Tensor, lanes: torch.Tensor | None = None
    ) -> ChannelState | None:
        """The channel at the start of episodes `episode` [E] of the batch lanes `lanes`
        (default: all); None without a channel."""
        if self.channel is None:
            return None
        hashed = self.lanes.lane_hash if lanes is None else self.lanes.lane_hash[lanes]
        return empty_state(
            self.channel,
            episode.shape[0],
            self.num_agents,
            self.num_vehicles,
            hashed,
            episode,
            self.device,
        )

    def commit(self) -> None:
        """After a step: the channel memory the step computed becomes the current one."""
        if self.pending is not None:
            (self.before, self.after), self.pending = self.pending, None

    # --- sight ----------------------------------------------------------------------------
    def empty_sight(self, batch: int) -> SightMemory | None:
        """The shield's sight memory at the start of `batch` episodes (None: none kept)."""
        return None if self.shield is None else self.shield.empty_sight(batch)

    def restart_sight(self, sight: SightMemory | None, mask: torch.Tensor) -> SightMemory | None:
        """`sight` [B, ...] with the lanes where `mask` [B] is True back at nothing remembered
        (their episode restarts)."""
        if sight is None:
            return None
        empty = self.empty_sight(mask.shape[0])
        assert empty is not None
        m = mask.view(-1, 1, 1)
        return SightMemory(*(torch.where(m, e, x) for e, x in zip(empty, sight, strict=True)))

    def carry_sight(self, decision: Decision, done: torch.Tensor) -> None:
        """After a step from the state `decision` was made for: its sight memory becomes the
        next decision's, restarted in the lanes that finished (`done` [B])."""
        if self.shield is not None:
            self.sight = self.restart_sight(decision["shield"].sight, done)

    # --- episodes -------------------------------------------------------------------------
    def restart(self, episode: torch.Tensor) -> None:
        """Every lane at the start of its episode `episode` [B]: nothing sent, received or
        remembered."""
        self.before, self.after = self.empty_channel(episode), None
        self.sight = self.empty_sight(episode.shape[0])

    def restart_lanes(self, mask: torch.Tensor, episode: torch.Tensor) -> None:
        """The lanes where `mask` [B] is True at the start of their episode `episode` [B]."""
        if self.before is not None:
            self.before = self.before.where(mask, self.empty_channel(episode))
            self.after = None
        self.sight = self.restart_sight(self.sight, mask)

    # --- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The channel memory before the current state's receipt and the sight memory, as
        tensors (the keys "channel" and "sight" of `BatchedEnv.state_dict`, where kept)."""
        out: dict[str, Any] = {}
        if self.before is not None:
            pre = self.before
            out["channel"] = {f.name: getattr(pre, f.name) for f in dataclasses.fields(pre)}
        if self.sight is not None:
            out["sight"] = self.sight._asdict()
        return out

    def load_state_dict(self, state: dict[str, Any], batch: int) -> None:
        """Continue from `state_dict()`'s "channel" and "sight" entries (`batch` lanes)."""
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
            self.before, self.after = ChannelState(**state["channel"]), None
        self.sight = self.empty_sight(batch)
        if self.sight is not None and "sight" in state:
            # (A state saved before the memory existed restarts it: nothing remembered.)
            self.sight = SightMemory(**state["sight"])

"""Snapshots of chosen lanes of a batched env: save and restore their full state, bit-exact.

A lane's future is a function of what a snapshot holds: the world state, the running episode
statistics, the V2X channel's memory before the current state's receipt, the shield's sight
memory, and the lane's place in the seeded episode stream (its index, whose hash keys every
random number it draws; `safecav.sim.rng`). Restoring a snapshot's lane into any lane of an env
built with the same arguments (any batch size) therefore replays the same film under the same
actions: a planner restores B lanes into B x K lanes of a second env and tries K action
sequences at once (`safecav.policies.planner`).

Everything else the env keeps is derived from these (the current decision, the channel after
the current receipt) and is recomputed after a restore.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from safecav.envs.memory import Memory
from safecav.envs.spawn import EpisodeLanes
from safecav.envs.stats import Stats
from safecav.safety.phantoms import SightMemory
from safecav.scenarios.base import lane_hash
from safecav.sim.channel import ChannelState
from safecav.sim.state import WorldState


@dataclass(frozen=True)
class EnvSnapshot:
    """The full state of L lanes of an env (copies: the env moving on leaves it unchanged)."""

    state: WorldState
    stats: Stats
    channel: ChannelState | None
    """Channel memory before the current state's receipt (None: no channel)."""
    sight: SightMemory | None
    """The shield's sight memory for the current decision (None: none kept)."""
    lane_index: torch.Tensor
    """[L] each lane's index in the seeded episode stream."""
    seed: int
    signature: tuple[Any, ...]
    """What the env that took it was built with (`env_signature`); restoring checks it."""

    @property
    def num_lanes(self) -> int:
        return int(self.lane_index.shape[0])


def env_signature(env: Any) -> tuple[Any, ...]:
    """What two envs must share for a lane of one to continue in the other: scenario, world
    config, sizes, communication and shield (not `invalid_action`, which only decides what
    happens to an action outside the safe set)."""
    shield_config = None if env.shield is None else env.shield.config
    return (
        type(env.scenario).__name__,
        env.scenario.config,
        env.config,
        env.num_agents,
        env.num_vehicles,
        env.comm,
        env.shield_mode,
        shield_config,
        str(env.device),
    )


def replica(env: Any, num_envs: int, invalid_action: str | None = None) -> Any:
    """An env built with the same arguments and seed as `env` but with `num_envs` lanes (and
    `invalid_action` if given): any lane of `env` can be restored into any of its lanes."""
    return type(env)(
        env.scenario,
        env.config,
        num_envs=num_envs,
        seed=env.seed,
        comm=env.comm,
        device=env.device,
        shield=env.shield_mode,
        shield_config=None if env.shield is None else env.shield.config,
        invalid_action=env.invalid_action if invalid_action is None else invalid_action,
        compile=env.compiled,
    )


def _lanes(index: torch.Tensor | None, size: int, name: str, device) -> torch.Tensor:
    if index is None:
        return torch.arange(size, device=device)
    index = torch.as_tensor(index, device=device)
    if index.dtype == torch.bool or index.dim() != 1:
        raise ValueError(f"{name} must be a 1-d tensor of lane indices, got shape {index.shape}")
    index = index.long()
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= size):
        raise ValueError(f"{name} must lie in [0, {size - 1}], got {index.tolist()}")
    return index


def _select_sight(sight: SightMemory | None, index: torch.Tensor) -> SightMemory | None:
    return None if sight is None else SightMemory(*(x[index] for x in sight))


def take(
    state: WorldState,
    stats: Stats,
    memory: Memory,
    lanes: EpisodeLanes,
    signature: tuple[Any, ...],
    index: torch.Tensor | None,
) -> EnvSnapshot:
    """The snapshot of batch lanes `index` [L] (default: all)."""
    index = _lanes(index, state.batch_size, "lanes", state.pos.device)
    return EnvSnapshot(
        state=state.select(index),
        stats={k: v[index].clone() for k, v in stats.items()},
        channel=None if memory.before is None else memory.before.select(index),
        sight=_select_sight(memory.sight, index),
        lane_index=lanes.lane_index[index].clone(),
        seed=lanes.seed,
        signature=signature,
    )


def put(
    snapshot: EnvSnapshot,
    state: WorldState,
    stats: Stats,
    memory: Memory,
    lanes: EpisodeLanes,
    signature: tuple[Any, ...],
    index: torch.Tensor | None,
    rows: torch.Tensor | None,
) -> tuple[WorldState, Stats]:
    """Write row `rows[i]` of `snapshot` into batch lane `index[i]` (defaults: row i into lane
    i); `memory` and `lanes` are updated in place, the new state and statistics returned."""
    if snapshot.signature != signature:
        differ = [
            i for i, (a, b) in enumerate(zip(snapshot.signature, signature, strict=True)) if a != b
        ]
        names = ("scenario", "scenario config", "world config", "agents", "vehicles", "comm",
                 "shield", "shield config", "device")  # fmt: skip
        raise ValueError(
            "the snapshot was taken from an env built otherwise (it differs in "
            f"{', '.join(names[i] for i in differ)}); restore it into an env of the same "
            "scenario, config, comm and shield"
        )
    if snapshot.seed != lanes.seed:
        raise ValueError(
            f"the snapshot's seed is {snapshot.seed}, this env's {lanes.seed}: reset(seed="
            f"{snapshot.seed}) first, so that the lanes draw the same random numbers"
        )
    device = state.pos.device
    batch = state.batch_size
    rows = _lanes(rows, snapshot.num_lanes, "rows", device)
    if index is None:  # row i into lane i
        if rows.numel() > batch:
            raise ValueError(f"{rows.numel()} snapshot rows do not fit into {batch} lanes")
        index = torch.arange(rows.numel(), device=device)
    else:
        index = _lanes(index, batch, "lanes", device)
    if index.numel() != rows.numel():
        raise ValueError(
            f"lanes ({index.numel()}) and rows ({rows.numel()}) must have the same length"
        )
    if torch.unique(index).numel() != index.numel():
        raise ValueError(f"lanes must not repeat a lane, got {index.tolist()}")
    new_state = state.index_copy(index, snapshot.state.select(rows))
    new_stats = {k: v.index_copy(0, index, snapshot.stats[k][rows]) for k, v in stats.items()}
    if memory.before is not None:
        assert snapshot.channel is not None
        memory.before = memory.before.index_copy(index, snapshot.channel.select(rows))
    memory.after, memory.pending = None, None
    if memory.sight is not None and snapshot.sight is not None:
        memory.sight = SightMemory(
            *(
                m.index_copy(0, index, s[rows])
                for m, s in zip(memory.sight, snapshot.sight, strict=True)
            )
        )
    # Rebound, not written in place: the spawner, drivers and steps share this object.
    lanes.lane_index = lanes.lane_index.index_copy(0, index, snapshot.lane_index[rows])
    lanes.lane_hash = lane_hash(lanes.seed, lanes.lane_index)
    return new_state, new_stats

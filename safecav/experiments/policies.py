"""Fixed reference policies for a `BatchedEnv`: always keep the lane, or act uniformly at random.

A policy is a callable `(obs, info) -> actions`, actions a LongTensor [B, A] on the env's device,
so that rollout code (renderer, evaluation) treats learned and reference policies alike.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from safecav.sim.actions import KEEP_LANE_SPEED

Policy = Callable[[dict[str, torch.Tensor], dict[str, Any]], torch.Tensor]
"""(obs, info) -> actions [B, A] long."""


def keep_lane_policy(env) -> Policy:
    """Every agent keeps its lane and speed (KEEP_LANE_SPEED) at every step."""
    shape = (env.num_envs, env.num_agents)
    device = env.device

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:  # [B, A]
        return torch.full(shape, KEEP_LANE_SPEED, dtype=torch.long, device=device)

    return act


def random_policy(env, seed: int) -> Policy:
    """Each agent picks uniformly among its available actions (info["available_actions"]).

    Draws come from a private generator seeded with `seed`, so a rollout is reproducible and
    does not disturb torch's global random state.
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    gen = torch.Generator(device=env.device)
    gen.manual_seed(seed)
    b, a, k = env.num_envs, env.num_agents, env.num_actions

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:  # [B, A]
        if "available_actions" not in info:
            raise ValueError("random_policy needs info['available_actions'] ([B, A, K] bool)")
        avail = info["available_actions"]  # [B, A, K]
        if tuple(avail.shape) != (b, a, k):
            raise ValueError(
                f"info['available_actions'] must have shape [B, A, K] = [{b}, {a}, {k}], "
                f"got {list(avail.shape)}"
            )
        weights = avail.reshape(b * a, k).to(torch.float32)
        # multinomial rejects all-zero rows; keep-lane is the harmless choice for such an agent.
        empty = weights.sum(1) == 0
        weights[:, KEEP_LANE_SPEED] += empty.to(torch.float32)
        return torch.multinomial(weights, 1, generator=gen).view(b, a)

    return act

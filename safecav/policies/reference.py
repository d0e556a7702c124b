"""Fixed reference policies for a `BatchedEnv`: keep the lane, act at random, or aggressively.

Each is a policy factory `(env, seed) -> Policy` of the registry (safecav/policies/__init__.py).
"""

from __future__ import annotations

from typing import Any

import torch

from safecav.policies.base import Policy, safe_set
from safecav.sim.actions import (
    BRAKE,
    CHANGE_LANE_LEFT,
    CHANGE_LANE_RIGHT,
    FIRST_THROTTLE,
    KEEP_LANE_SPEED,
)


def first_safe_in_order(env, order: list[int]) -> Policy:
    """Each agent takes the first safe action (the available ones without a shield) of
    `order`, the emergency stop where none is safe; deterministic."""
    k = env.num_actions
    # score: higher for earlier preference, so argmax over safe actions picks the first one
    preference = torch.zeros(k, device=env.device)
    preference[torch.tensor(order, device=env.device)] = torch.arange(
        k, k - len(order), -1, device=env.device
    ).float()

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:  # [B, A]
        safe = safe_set(info)
        choice = torch.where(safe, preference, torch.zeros_like(preference)).argmax(-1)
        return torch.where(safe.any(-1), choice, env.emergency_stop)

    return act


def keep_lane_policy(env, seed: int = 0) -> Policy:
    """Every agent keeps its lane and speed (KEEP_LANE_SPEED); deterministic (`seed` unused).

    With a shield, an agent whose KEEP_LANE_SPEED is unsafe takes the first safe action in the
    order BRAKE, THROTTLE_1..k, lane changes, and the emergency stop when none is safe.
    """
    shape = (env.num_envs, env.num_agents)
    k = env.num_actions
    order = [KEEP_LANE_SPEED, BRAKE, *range(FIRST_THROTTLE, k), CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT]
    shielded = first_safe_in_order(env, order)

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:  # [B, A]
        if env.shield is None:
            return torch.full(shape, KEEP_LANE_SPEED, dtype=torch.long, device=env.device)
        return shielded(obs, info)

    return act


def random_policy(env, seed: int) -> Policy:
    """Each agent picks uniformly among its safe actions (info["safe_actions"], which without
    a shield are the available ones); an agent with no safe action makes an emergency stop.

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
        safe = safe_set(info)  # [B, A, K]
        if tuple(safe.shape) != (b, a, k):
            raise ValueError(
                f"info['safe_actions'] must have shape [B, A, K] = [{b}, {a}, {k}], "
                f"got {list(safe.shape)}"
            )
        weights = safe.reshape(b * a, k).to(torch.float32)
        # multinomial rejects all-zero rows; those agents get the emergency stop below.
        empty = weights.sum(1) == 0
        weights[:, KEEP_LANE_SPEED] += empty.to(torch.float32)
        choice = torch.multinomial(weights, 1, generator=gen).view(b, a)
        return torch.where(empty.view(b, a), env.emergency_stop, choice)

    return act


def aggressive_policy(env, seed: int) -> Policy:
    """Each agent takes the first kind of safe action (the available ones without a shield) in
    the order: a lane change (left or right at random), the strongest throttle band, the other
    throttle bands (at random), keep lane, brake; the emergency stop where nothing is safe. A
    stress test for the shield: it changes lanes whenever it may and otherwise speeds up.
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    gen = torch.Generator(device=env.device)
    gen.manual_seed(seed)
    k = env.num_actions
    preference = torch.full((k,), 2.0, device=env.device)  # throttle bands
    preference[KEEP_LANE_SPEED], preference[BRAKE] = 1.0, 0.0
    preference[k - 1] = 3.0
    preference[[CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT]] = 4.0

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:  # [B, A]
        safe = safe_set(info)
        # Noise below 1 only breaks ties within a preference level.
        noise = torch.rand(safe.shape, generator=gen, device=env.device)
        score = torch.where(safe, preference + 0.9 * noise, -1.0)
        return torch.where(safe.any(-1), score.argmax(-1), env.emergency_stop)

    return act

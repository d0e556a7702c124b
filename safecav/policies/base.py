"""What a policy is: a callable `(obs, info) -> actions`, actions a LongTensor [B, A] on the
env's device, so that rollout code (evaluation, rendering, the harness) treats learned and
reference policies alike; and the factory that builds one for an env."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

Policy = Callable[[dict[str, torch.Tensor], dict[str, Any]], torch.Tensor]
"""(obs, info) -> actions [B, A] long."""

PolicyFactory = Callable[[Any, int], Policy]
"""(env, seed) -> Policy: a policy for `env`, its own random draws seeded by `seed`."""


def safe_set(info: dict[str, Any]) -> torch.Tensor:
    """The actions a policy may pick, [B, A, K] bool: the shield's safe set, or the available
    actions without a shield."""
    return info["safe_actions"] if "safe_actions" in info else info["available_actions"]


__all__ = ["Policy", "PolicyFactory", "safe_set"]

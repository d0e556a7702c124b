"""The rollout of one CMAA2C cycle: S decisions over B episodes and A agents, preallocated once
per cycle and filled step by step, so that the update takes one object."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from safecav.models.graph import Graph


@dataclass
class Rollout:
    """One cycle's transitions; `frames` are the encoder's inputs, the first T-1 of them the
    context before the cycle's first decision."""

    actions: torch.Tensor
    """[S, B, A] long, the action carried out (the emergency stop included)."""
    safe: torch.Tensor
    """[S, B, A, K] bool, the safe set the policy chose from (empty at an emergency stop)."""
    rewards: torch.Tensor
    """[S, B, A] the env's reward [m/s]."""
    costs: torch.Tensor
    """[S, B, A] the cost the constraint measures (distance [m] or collision indicator)."""
    dones: torch.Tensor
    """[S, B] bool, the episode ended after step s."""
    truncated: torch.Tensor
    """[S, B] bool, it ended by the horizon."""
    present: torch.Tensor
    """[S, B, A] bool, the agent's vehicle was in the scene when it decided."""
    decided: torch.Tensor
    """[S, B, A] bool, the action was decided at step s (not held from an earlier step)."""
    frames: list[Graph] = field(default_factory=list)
    """The graphs of the T-1 context frames and of steps 0..S-1 [B, A, ...] each."""
    epsilon: float = 0.0
    """The exploration epsilon the actions were drawn with."""

    @classmethod
    def empty(cls, steps: int, num_envs: int, num_agents: int, num_actions: int, device) -> Rollout:
        shape = (steps, num_envs, num_agents)
        return cls(
            actions=torch.empty(shape, dtype=torch.long, device=device),
            safe=torch.empty((*shape, num_actions), dtype=torch.bool, device=device),
            rewards=torch.empty(shape, device=device),
            costs=torch.empty(shape, device=device),
            dones=torch.empty(shape[:2], dtype=torch.bool, device=device),
            truncated=torch.empty(shape[:2], dtype=torch.bool, device=device),
            present=torch.empty(shape, dtype=torch.bool, device=device),
            decided=torch.empty(shape, dtype=torch.bool, device=device),
        )

    def record(
        self,
        step: int,
        action: torch.Tensor,
        safe: torch.Tensor,
        reward: torch.Tensor,
        cost: torch.Tensor,
        done: torch.Tensor,
        truncated: torch.Tensor,
        present: torch.Tensor,
        decided: torch.Tensor,
    ) -> None:
        """Store decision `step` of every lane and agent."""
        self.actions[step] = action
        self.safe[step] = safe
        self.rewards[step] = reward
        self.costs[step] = cost
        self.dones[step] = done
        self.truncated[step] = truncated
        self.present[step] = present
        self.decided[step] = decided


__all__ = ["Rollout"]

"""Consensus over the agents' parameters with gradient tracking (Lu et al., safe Dec-PG).

Each agent i holds a flat parameter vector theta_i and a gradient tracker vartheta_i:
  theta_i   <- sum_j W_ij theta_j - sigma vartheta_i
  vartheta_i <- sum_j W_ij vartheta_j + g_i(new) - g_i(old)
with W doubly stochastic, so the agents' mean of vartheta always equals the mean of their
latest gradients, and consensus pulls the agents' parameters together.
"""

from __future__ import annotations

import torch


def uniform_weights(num_agents: int, self_weight: float) -> torch.Tensor:
    """Doubly stochastic W [A, A]: `self_weight` on the diagonal, the rest shared evenly."""
    if not 0.0 < self_weight <= 1.0:
        raise ValueError(f"consensus self_weight must be in (0, 1], got {self_weight!r}")
    if num_agents == 1:
        return torch.ones(1, 1)
    off = (1.0 - self_weight) / (num_agents - 1)
    w = torch.full((num_agents, num_agents), off)
    w.fill_diagonal_(self_weight)
    return w


def metropolis_weights(adjacency: torch.Tensor) -> torch.Tensor:
    """Metropolis-Hastings weights of an undirected graph [A, A] bool: doubly stochastic W."""
    adj = adjacency.bool() & ~torch.eye(adjacency.shape[0], dtype=torch.bool)
    adj = adj | adj.T
    deg = adj.sum(1).to(torch.float32)
    w = torch.where(adj, 1.0 / (1.0 + torch.maximum(deg.unsqueeze(0), deg.unsqueeze(1))), 0.0)
    w = w + torch.diag(1.0 - w.sum(1))
    return w


def is_doubly_stochastic(w: torch.Tensor, tol: float = 1e-6) -> bool:
    return bool(
        (w >= -tol).all()
        and torch.allclose(w.sum(0), torch.ones(w.shape[0]), atol=tol)
        and torch.allclose(w.sum(1), torch.ones(w.shape[0]), atol=tol)
    )


class GradientTracker:
    """The consensus and tracking state of A agents' flat parameter vectors [A, P]."""

    def __init__(self, weights: torch.Tensor, num_params: int):
        if not is_doubly_stochastic(weights):
            raise ValueError("consensus weights W must be doubly stochastic")
        self.weights = weights
        a = weights.shape[0]
        self.tracker = torch.zeros(a, num_params)  # vartheta, initially 0
        self.last_grad = torch.zeros(a, num_params)  # g(old), 0 before the first gradient

    def mix(self, params: torch.Tensor) -> torch.Tensor:
        """sum_j W_ij theta_j for every agent: params [A, P] -> [A, P]."""
        return self.weights.to(params) @ params

    def track(self, new_grad: torch.Tensor) -> torch.Tensor:
        """vartheta <- W vartheta + g(new) - g(old); returns vartheta [A, P]."""
        self.tracker = self.mix(self.tracker) + new_grad - self.last_grad
        self.last_grad = new_grad.clone()
        return self.tracker

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"weights": self.weights, "tracker": self.tracker, "last_grad": self.last_grad}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.weights = state["weights"]
        self.tracker = state["tracker"]
        self.last_grad = state["last_grad"]

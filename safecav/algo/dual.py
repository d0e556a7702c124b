"""The per-agent dual variable of a cost constraint: J^C_i >= zeta_i or J^C_i <= zeta_i."""

from __future__ import annotations

import torch


class DualVariable:
    """lambda_i >= 0, fed the measured cost return J^C_i once per training cycle.

    lambda <- max(0, (1 - rho decay^tau) lambda + rho (zeta - J^C)) for a lower bound (the cost
    is a distance): lambda grows while J^C < zeta and shrinks to 0 once the constraint holds
    with room to spare. With `upper` (the cost is a collision indicator, J^C <= zeta) the step
    is rho (J^C - zeta) instead. `decay` in [0, 1) is the paper's regularising gamma;
    0 gives the plain projected update (0^0 = 1 at tau = 0 is avoided: tau counts from 1).
    """

    def __init__(
        self,
        num_agents: int,
        zeta: float,
        step_size: float,
        decay: float = 0.0,
        upper: bool = False,
    ):
        if step_size <= 0:
            raise ValueError(f"dual step_size rho must be positive, got {step_size!r}")
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"dual decay must be in [0, 1), got {decay!r}")
        self.zeta = float(zeta)
        self.step_size = float(step_size)
        self.decay = float(decay)
        self.upper = bool(upper)
        self.value = torch.zeros(num_agents)
        self.updates = 0

    def update(self, measured_cost: torch.Tensor) -> torch.Tensor:
        """One projected dual step from J^C_i [A]; returns the new lambda [A]."""
        self.updates += 1
        shrink = 1.0 - self.step_size * self.decay**self.updates
        grad = self.shortfall(measured_cost)
        self.value = (shrink * self.value + self.step_size * grad).clamp(min=0.0)
        return self.value

    def shortfall(self, measured_cost: torch.Tensor) -> torch.Tensor:
        """How far each J^C_i [A] is on the wrong side of zeta (negative: room to spare)."""
        gap = self.zeta - measured_cost.detach().to(self.value)
        return -gap if self.upper else gap

    def state_dict(self) -> dict[str, torch.Tensor | int]:
        return {"value": self.value, "updates": torch.tensor(self.updates)}

    def load_state_dict(self, state: dict) -> None:
        self.value = state["value"].clone()
        self.updates = int(state["updates"])


def lagrangian_advantage(
    reward_adv: torch.Tensor,
    cost_adv: torch.Tensor,
    lam: torch.Tensor,
    weight: float,
    valid: torch.Tensor,
    scaling: str,
) -> torch.Tensor:
    """The advantage the policy ascends, standardised over the `valid` decisions.

    reward_adv, cost_adv [S, B, A]; lam [A] >= 0; weight the constraint's signed weight of the
    cost term (positive for a lower bound, negative for an upper one; its size the constraint
    form's scale). "paper": A^R + lambda weight A^C. "normalised": both advantages standardised
    first, then (A^R + lambda sign(weight) A^C) / (1 + lambda), a convex combination whatever
    lambda grows to.
    """

    def standardised(x: torch.Tensor) -> torch.Tensor:
        mean = x[valid].mean() if valid.any() else x.mean()
        std = x[valid].std() if valid.sum() > 1 else x.new_tensor(1.0)
        return (x - mean) / (std + 1e-8)

    if scaling == "paper":
        return standardised(reward_adv + lam * weight * cost_adv)
    sign = 1.0 if weight >= 0 else -1.0
    mixed = (standardised(reward_adv) + lam * sign * standardised(cost_adv)) / (1.0 + lam)
    return standardised(mixed)

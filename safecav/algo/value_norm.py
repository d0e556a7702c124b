"""Value normalisation: the critics learn standardised return targets (MAPPO's ValueNorm)."""

from __future__ import annotations

import torch


class ValueNorm:
    """Running mean and variance of every return target seen so far, over all agents.

    The critic predicts (G - mean) / std; `denormalize` turns its output back into a return for
    the advantages. Targets of order 1 keep the critic's loss, and so its share of the shared
    encoder's gradient, the same size whatever the reward's units and discount. The statistics
    are exact (Chan et al.'s parallel update of count, mean and sum of squares), not an
    exponential average, so that a run resumed from a checkpoint continues them exactly.
    """

    def __init__(self) -> None:
        self.count = torch.zeros((), dtype=torch.float64)
        self.mean = torch.zeros((), dtype=torch.float64)
        self.m2 = torch.zeros((), dtype=torch.float64)

    @property
    def std(self) -> torch.Tensor:
        var = self.m2 / self.count.clamp(min=1.0)
        return var.clamp(min=1e-8).sqrt() if self.count > 1 else torch.ones((), dtype=var.dtype)

    def update(self, targets: torch.Tensor) -> None:
        """Fold the returns `targets` (any shape) into the statistics."""
        x = targets.detach().to(torch.float64).flatten()
        n = float(x.numel())
        if n == 0:
            return
        batch_mean = x.mean()
        batch_m2 = ((x - batch_mean) ** 2).sum()
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + batch_m2 + delta**2 * self.count * n / total
        self.count = total

    def normalize(self, returns: torch.Tensor) -> torch.Tensor:
        return ((returns - self.mean.to(returns)) / self.std.to(returns)).to(returns.dtype)

    def denormalize(self, values: torch.Tensor) -> torch.Tensor:
        return (values * self.std.to(values) + self.mean.to(values)).to(values.dtype)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"count": self.count, "mean": self.mean, "m2": self.m2}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.count = state["count"].clone().to(torch.float64)
        self.mean = state["mean"].clone().to(torch.float64)
        self.m2 = state["m2"].clone().to(torch.float64)


class IdentityNorm:
    """No normalisation: the critics learn the (scaled) returns themselves."""

    def update(self, targets: torch.Tensor) -> None:
        pass

    def normalize(self, returns: torch.Tensor) -> torch.Tensor:
        return returns

    def denormalize(self, values: torch.Tensor) -> torch.Tensor:
        return values

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        pass

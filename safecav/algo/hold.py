"""Decisions held over several simulator steps, with the shield still checking every step."""

from __future__ import annotations

import torch


class DecisionHold:
    """Each agent's decision is kept for `steps` simulator steps [B, A], unless it stops being
    safe: an agent decides anew when its hold has run out, when its held action is no longer in
    the shield's safe set, and at the start of an episode. With steps = 1 every step is a
    decision (the paper's). Holding shortens the horizon the policy gradient must assign credit
    over (gt-cppo: a decision every 0.4 s instead of every 0.1 s) without giving up a step of the
    shield.

    With `release="safe-set"` an agent also decides anew whenever its safe set changes (an
    option interrupted when the choices it was taken among change): a car held waiting at a
    junction goes in the step its crossing becomes safe, not up to `steps` - 1 steps later.
    """

    def __init__(self, steps: int, num_envs: int, num_agents: int, device, release="unsafe"):
        self.steps = int(steps)
        self.release = release
        self.action = torch.zeros(num_envs, num_agents, dtype=torch.long, device=device)
        self.left = torch.zeros(num_envs, num_agents, dtype=torch.long, device=device)
        self.safe: torch.Tensor | None = None  # [B, A, K] the last step's safe set

    def apply(
        self, fresh: torch.Tensor, safe: torch.Tensor, emergency: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(actions [B, A], decided [B, A] bool): the held action where it is still due and
        safe, else `fresh` (the policy's new decision, the emergency stop included).
        `emergency` [B, A]: agents without a safe action, whose next step decides anew."""
        if self.steps == 1:
            return fresh, torch.ones_like(fresh, dtype=torch.bool)
        still_safe = safe.gather(-1, self.action.unsqueeze(-1)).squeeze(-1)
        decided = (self.left <= 0) | ~still_safe
        if self.release == "safe-set":
            if self.safe is not None:
                decided = decided | (safe != self.safe).any(-1)
            self.safe = safe.clone()
        action = torch.where(decided, fresh, self.action)
        left = torch.where(decided, torch.full_like(self.left, self.steps - 1), self.left - 1)
        # an emergency stop (action K) is never held: the agent decides again next step
        self.action = torch.where(emergency, torch.zeros_like(action), action)
        self.left = torch.where(emergency, torch.zeros_like(left), left)
        return action, decided

    def restart(self, lanes: torch.Tensor) -> None:
        """Lanes [B] bool whose episode just ended: their agents decide at the next step."""
        if self.steps == 1:  # every step decides anyway
            return
        self.left = torch.where(lanes.unsqueeze(-1), torch.zeros_like(self.left), self.left)

    def state_dict(self) -> dict[str, torch.Tensor]:
        state = {"action": self.action, "left": self.left}
        if self.safe is not None:
            state["safe"] = self.safe
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.action = state["action"].clone()
        self.left = state["left"].clone()
        self.safe = state["safe"].clone() if "safe" in state else None

"""A planning ceiling: receding-horizon search over the discrete actions, with the simulator
itself as the model.

At every decision the planner snapshots the env's lanes (`BatchedEnv.snapshot`) and restores
each into K lanes of a second env of B x K lanes built alike (`safecav.envs.snapshot.replica`),
so the B episodes x K candidates run as one batch. Candidate k holds a joint first action for
`hold` steps, then every agent drives IDM-MOBIL to the end of the horizon; candidate 0 is
IDM-MOBIL throughout, so the planner never scores below the classical driver on its own
model. The candidate whose team return over the horizon is highest (rewards after the lane's
episode ends do not count, so a collision costs the rest of the horizon) is followed for the
next `replan` steps: its held action (the closest safe one where it stops being safe), or
IDM-MOBIL for candidate 0; then the planner searches again.

Its knowledge is privileged: the restored lanes are the true world, hidden vehicles and the
hazard's future included (the copies draw the same random numbers as the real lanes). Its
actions go through the same shield: the first actions are drawn from the agents' safe sets,
and the plan env substitutes the closest safe action where a held one stops being safe. It
is an upper reference for the policies under that shield, not a driver one could deploy.

Cost: `horizon` steps of an env of B x `candidates` lanes every `replan` decisions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from safecav.config import ConfigError, require
from safecav.envs.snapshot import replica
from safecav.policies.base import Policy
from safecav.policies.idm_mobil import idm_mobil_policy
from safecav.sim.actions import KEEP_LANE_SPEED


@dataclass(frozen=True)
class PlannerBudget:
    """How much the planner searches per decision."""

    candidates: int = 8
    """Joint first actions tried per episode (candidate 0: IDM-MOBIL throughout) [-]."""
    horizon: int = 20
    """Decision steps simulated per candidate (0.1 s each by default) [steps]."""
    hold: int = 5
    """Steps a candidate holds its first action before IDM-MOBIL takes over [steps]."""
    replan: int = 5
    """Decisions between two searches, during which the chosen candidate is followed [steps]."""

    def validate(self) -> PlannerBudget:
        require(self.candidates >= 1, "candidates", "at least 1")
        require(self.horizon >= 1, "horizon", "at least 1 step")
        require(1 <= self.hold <= self.horizon, "hold", "in [1, horizon] steps")
        require(1 <= self.replan <= self.hold, "replan", "in [1, hold] steps")
        return self


def planner_policy(env, seed: int = 0, budget: PlannerBudget | None = None) -> Policy:
    """(obs, info) -> actions [B, A] of the planner on `env` (see the module doc); the
    candidates' first actions are drawn from a private generator seeded with `seed`."""
    if not hasattr(env, "snapshot"):
        raise ConfigError(
            "policy 'planner' simulates ahead from snapshots of the env's lanes; it needs the "
            f"embedded simulator (safecav.make), not {type(env).__name__}"
        )
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    p = (budget or PlannerBudget()).validate()
    b, a, k, c = env.num_envs, env.num_agents, env.num_actions, p.candidates
    dev = env.device
    plan_env = replica(env, b * c, invalid_action="substitute")
    rows = torch.arange(b, device=dev).repeat_interleave(c)
    drive_real, drive_plan = idm_mobil_policy(env, seed), idm_mobil_policy(plan_env, seed)
    follows_idm = (torch.arange(b * c, device=dev) % c == 0).unsqueeze(-1)  # [B*C, 1]
    gen = torch.Generator(device=dev)
    gen.manual_seed(seed)

    def search(obs: dict[str, torch.Tensor], info: dict[str, Any], safe: torch.Tensor):
        """The best candidate of every lane: (its first actions [B, A], whether it is
        IDM-MOBIL [B])."""
        none_safe = ~safe.any(-1)  # [B, A]
        weights = safe.to(torch.float32).repeat_interleave(c, 0).reshape(b * c * a, k)
        weights[:, KEEP_LANE_SPEED] += none_safe.repeat_interleave(c, 0).reshape(-1).float()
        first = torch.multinomial(weights, 1, generator=gen).view(b, c, a)
        first[:, 0] = drive_real(obs, info)
        first = torch.where(none_safe.unsqueeze(1), env.emergency_stop, first)
        if plan_env.seed != env.seed:  # the env was reset with another seed
            plan_env.reset(seed=env.seed)
        plan_obs, plan_info = plan_env.restore(env.snapshot(), rows=rows)
        held = first.reshape(b * c, a)
        score = torch.zeros(b * c, device=dev)
        running = torch.ones(b * c, dtype=torch.bool, device=dev)
        for t in range(p.horizon):
            idm = drive_plan(plan_obs, plan_info)
            actions = idm if t >= p.hold else torch.where(follows_idm, idm, held)
            plan_obs, reward, _, terminated, truncated, plan_info = plan_env.step(actions)
            score += reward.sum(-1) * running
            running &= ~(terminated | truncated)
        best = score.view(b, c).argmax(1)  # ties: the lowest candidate, IDM-MOBIL first
        return first[torch.arange(b, device=dev), best], best == 0

    plan: dict[str, Any] = {"age": p.replan}  # decisions since the last search

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:  # [B, A]
        safe = info["safe_actions"] if "safe_actions" in info else info["available_actions"]
        if plan["age"] >= p.replan:
            plan["held"], plan["idm"] = search(obs, info, safe)
            plan["age"] = 0
            actions = plan["held"]
        else:
            # Between searches: the chosen candidate's held action where still safe, else
            # the closest safe one; IDM-MOBIL for lanes whose best candidate was IDM-MOBIL.
            held = env.substitute_actions(plan["held"])
            actions = torch.where(plan["idm"].unsqueeze(-1), drive_real(obs, info), held)
        plan["age"] += 1
        return actions

    return act

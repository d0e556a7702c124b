"""A planning ceiling: receding-horizon search over the discrete actions, with the simulator
itself as the model.

Every `replan` decisions the planner snapshots the env's lanes (`BatchedEnv.snapshot`) and
restores each into C lanes of a second env of B x C lanes built alike
(`safecav.envs.snapshot.replica`), so the B episodes x C candidates run as one batch. The
candidates: IDM-MOBIL for every agent (candidate 0); every single deviation from it (one
agent holds one of its safe actions for `hold` steps while the others drive IDM-MOBIL: A x K
candidates, searched exhaustively); and `random_candidates` joint deviations (every agent
holds an action drawn from its safe set). After the hold, every agent drives IDM-MOBIL to the
end of the horizon. Since candidate 0 is IDM-MOBIL, the planner never scores below the
classical driver on its own model. The candidate whose team return over the horizon is
highest (rewards after the lane's episode ends do not count, so a collision costs the rest of
the horizon) is followed until the next search: its held actions (the closest safe one where
a held action stops being safe) and IDM-MOBIL for the other agents.

Its knowledge is privileged: the restored lanes are the true world, hidden vehicles and the
hazard's future included (the copies draw the same random numbers as the real lanes). Its
actions go through the same shield: a candidate holds only actions safe when it is chosen,
and the plan env substitutes the closest safe action where a held one stops being safe. It
is an upper reference for the policies under that shield, not a driver one could deploy.

Cost: `horizon` steps of an env of B x (1 + A x K + `random_candidates`) lanes every `replan`
decisions (`PlannerBudget.steps_per_decision`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from safecav.config import ConfigError, require
from safecav.envs.snapshot import replica
from safecav.policies.base import Policy, safe_set
from safecav.policies.idm_mobil import idm_mobil_policy
from safecav.sim.actions import KEEP_LANE_SPEED


@dataclass(frozen=True)
class PlannerBudget:
    """How much the planner searches."""

    horizon: int = 40
    """Decision steps simulated per candidate (0.1 s each by default) [steps]."""
    hold: int = 8
    """Steps a candidate holds its deviation before IDM-MOBIL takes over [steps]."""
    replan: int = 4
    """Decisions between two searches, during which the chosen candidate is followed [steps]."""
    random_candidates: int = 8
    """Joint deviations drawn at random per search, besides the exhaustive single ones [-]."""

    def validate(self) -> PlannerBudget:
        require(self.horizon >= 1, "horizon", "at least 1 step")
        require(1 <= self.hold <= self.horizon, "hold", "in [1, horizon] steps")
        require(1 <= self.replan <= self.hold, "replan", "in [1, hold] steps")
        require(self.random_candidates >= 0, "random_candidates", "at least 0")
        return self

    def candidates(self, num_agents: int, num_actions: int) -> int:
        """Candidates per episode and search: IDM-MOBIL, the single deviations, the random."""
        return 1 + num_agents * num_actions + self.random_candidates

    def steps_per_decision(self, num_agents: int, num_actions: int) -> float:
        """Simulated episode-steps per decision of one episode [-]."""
        return self.candidates(num_agents, num_actions) * self.horizon / self.replan


IDM = -1
"""A candidate's entry for an agent that drives IDM-MOBIL."""


class Planner:
    """The planner on `env` (see the module doc); a policy: `planner(obs, info) -> [B, A]`."""

    def __init__(self, env, seed: int = 0, budget: PlannerBudget | None = None):
        if not hasattr(env, "snapshot"):
            raise ConfigError(
                "policy 'planner' simulates ahead from snapshots of the env's lanes; it needs "
                f"the embedded simulator (safecav.make), not {type(env).__name__}"
            )
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.env, self.budget = env, (budget or PlannerBudget()).validate()
        b, a, k = env.num_envs, env.num_agents, env.num_actions
        self.num_candidates = self.budget.candidates(a, k)
        dev = env.device
        self.plan_env = replica(env, b * self.num_candidates, invalid_action="substitute")
        self.rows = torch.arange(b, device=dev).repeat_interleave(self.num_candidates)
        self.drive_real = idm_mobil_policy(env, seed)
        self.drive_plan = idm_mobil_policy(self.plan_env, seed)
        # The single deviations [A*K, A]: agent i holds action j, the others IDM-MOBIL.
        single = torch.full((a * k, a), IDM, dtype=torch.long, device=dev)
        agent = torch.arange(a, device=dev).repeat_interleave(k)
        single[torch.arange(a * k, device=dev), agent] = torch.arange(k, device=dev).repeat(a)
        self.single = single
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(seed)
        self.held: torch.Tensor | None = None  # the candidate followed now [B, A]
        self.age = self.budget.replan  # decisions since the last search

    def candidates(self, safe: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every lane's candidates [B, C, A] (IDM where an agent drives IDM-MOBIL) under the
        safe sets `safe` [B, A, K], and which are possible [B, C] (every held action safe)."""
        env, r = self.env, self.budget.random_candidates
        b, a, k = env.num_envs, env.num_agents, env.num_actions
        parts = [
            torch.full((b, 1, a), IDM, dtype=torch.long, device=env.device),
            self.single.unsqueeze(0).expand(b, -1, -1),
        ]
        if r:
            weights = safe.to(torch.float32).reshape(b * a, k)
            weights[:, KEEP_LANE_SPEED] += (weights.sum(1) == 0).float()  # (impossible below)
            drawn = torch.multinomial(weights, r, replacement=True, generator=self.gen)
            parts.append(drawn.view(b, a, r).transpose(1, 2))
        cand = torch.cat(parts, dim=1)
        held_safe = (
            safe.unsqueeze(1)
            .expand(-1, cand.shape[1], -1, -1)
            .gather(-1, cand.clamp(min=0).unsqueeze(-1))
            .squeeze(-1)
        )
        return cand, ((cand == IDM) | held_safe).all(-1)

    def imagined_returns(self, cand: torch.Tensor) -> torch.Tensor:
        """The team return over the horizon of each candidate [B, C, A] from the env's current
        state, on the plan env (the model) -> [B, C]."""
        env, plan_env, p = self.env, self.plan_env, self.budget
        if plan_env.seed != env.seed:  # the env was reset with another seed
            plan_env.reset(seed=env.seed)
        plan_obs, plan_info = plan_env.restore(env.snapshot(), rows=self.rows)
        held = cand.reshape(plan_env.num_envs, env.num_agents)
        score = torch.zeros(plan_env.num_envs, device=env.device)
        running = torch.ones(plan_env.num_envs, dtype=torch.bool, device=env.device)
        for t in range(p.horizon):
            idm = self.drive_plan(plan_obs, plan_info)
            actions = idm if t >= p.hold else torch.where(held == IDM, idm, held)
            plan_obs, reward, _, terminated, truncated, plan_info = plan_env.step(actions)
            score += reward.sum(-1) * running
            running &= ~(terminated | truncated)
        return score.view(env.num_envs, self.num_candidates)

    def search(self, safe: torch.Tensor) -> torch.Tensor:
        """The best possible candidate of every lane [B, A] (IDM where IDM-MOBIL drives)."""
        cand, possible = self.candidates(safe)
        score = self.imagined_returns(cand).masked_fill(~possible, -torch.inf)
        best = score.argmax(1)  # ties: the lowest candidate, IDM-MOBIL first
        return cand[torch.arange(self.env.num_envs, device=self.env.device), best]

    def __call__(self, obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:
        env = self.env
        safe = safe_set(info)
        if self.held is None or self.age >= self.budget.replan:
            self.held, self.age = self.search(safe), 0
        self.age += 1
        # The chosen candidate: its held actions (the closest safe one where a held action
        # stopped being safe since the search), IDM-MOBIL for the other agents.
        actions = torch.where(self.held == IDM, self.drive_real(obs, info), self.held)
        actions = env.substitute_actions(actions)
        return torch.where(safe.any(-1), actions, env.emergency_stop)


def planner_policy(env, seed: int = 0, budget: PlannerBudget | None = None) -> Policy:
    """The planner as a registered policy factory `(env, seed)` (default budget)."""
    return Planner(env, seed, budget)

"""Per-episode statistics of the batched env: what is counted while an episode runs, and the
metrics a finished episode reports in `info["episode"]` (docs/design.md)."""

from __future__ import annotations

import math
from typing import Any

import torch

from safecav.safety.exits import ExitCheck
from safecav.sim.state import ROLE_CAV, WorldState

Stats = dict[str, torch.Tensor]
"""Running statistics: one [B] tensor per episode statistic, [B, A] per agent statistic."""

FRESH_STATS: dict[str, float | bool] = {
    "return": 0.0,
    "cost": 0.0,
    "min_gap": math.inf,
    "time_to_pass": math.nan,
    "noncav_collision": False,
    "hazard_started": False,
    "shield_interventions": 0.0,
    "emergency_stops": 0.0,
    "substitutions": 0.0,
    "safe_set_exits": 0.0,
    "exit_onsets": 0.0,
    "avoidable_exits": 0.0,
    "avoidable_onsets": 0.0,
    "standing_steps": 0.0,
    "agent_steps": 0.0,
    "min_barrier": math.inf,
}
"""Per-episode statistics at the start of an episode (their dtype follows the value)."""

AGENT_STATS: dict[str, bool] = {"exiting": False, "avoiding": False}
"""Per-agent statistics [B, A] carried from step to step: whether the agent's last step was a
safe-set exit (an avoidable one), so that an exit's onset is told from its continuation."""

STANDING_SPEED = 0.5
"""A CAV slower than this stands, for the episode metric `standing_steps` [m/s]."""


class EpisodeStats:
    """The rules of the running statistics of one scenario's episodes (the values themselves
    are the env's `stats`, a `Stats` dict, so that the compiled step can take and return them).
    """

    def __init__(
        self,
        num_agents: int,
        num_vehicles: int,
        pass_s: float,
        emergency_stop: int,
        device: torch.device,
    ):
        """`pass_s`: progress every agent must reach for `time_to_pass` [m]; `emergency_stop`:
        the action index of the emergency stop."""
        self.num_agents = num_agents
        self.num_vehicles = num_vehicles
        self.pass_s = pass_s
        self.emergency_stop = emergency_stop
        self.device = device

    def fresh(self, e: int) -> Stats:
        """Statistics of `e` episodes that have not started."""
        stats = {
            key: torch.full((e,), value, device=self.device) for key, value in FRESH_STATS.items()
        }
        for key, value in AGENT_STATS.items():
            stats[key] = torch.full((e, self.num_agents), value, device=self.device)
        return stats

    @staticmethod
    def restart(stats: Stats, mask: torch.Tensor) -> Stats:
        """`stats` with the episodes where `mask` [B] is True back at their start values."""
        fresh = {**FRESH_STATS, **AGENT_STATS}
        return {
            key: torch.where(mask.view(-1, *([1] * (v.dim() - 1))), fresh[key], v)
            for key, v in stats.items()
        }

    def count_decision(
        self,
        stats: Stats,
        st: WorldState,
        actions: torch.Tensor,
        substituted: torch.Tensor,
        decision: dict[str, Any],
    ) -> None:
        """Add the decision just taken in `st` to `stats` (in place): substitutions, emergency
        stops and, with a shield (`decision["shield"]`), its interventions and the smallest
        barrier value."""
        stats["substitutions"] += substituted.sum(1)
        alive = st.alive[:, : self.num_agents]
        stats["emergency_stops"] += ((actions == self.emergency_stop) & alive).sum(1)
        result = decision.get("shield")
        if result is None:
            return
        removed = decision["available_actions"] & ~result.safe
        stats["shield_interventions"] += (removed & alive.unsqueeze(-1)).sum((1, 2))
        h = torch.where(alive, result.h_min, torch.full_like(result.h_min, math.inf))
        stats["min_barrier"] = torch.minimum(stats["min_barrier"], h.amin(1))

    def after_step(
        self,
        old: WorldState,
        new: WorldState,
        reward: torch.Tensor,
        cost: torch.Tensor,
        dist_now: torch.Tensor,
        exits: ExitCheck,
        stats: Stats,
    ) -> Stats:
        """The running statistics `stats` after the step from `old` to `new` (a new dict; pure,
        fixed shapes: part of the compiled settle). `dist_now` [B, A, N] are the distances
        between the vehicles in `new` [m]."""
        a = self.num_agents
        st = dict(stats)
        alive = old.alive[:, :a]
        exit_now = exits.exit & alive
        avoid_now = exits.avoidable & exit_now
        st["safe_set_exits"] = st["safe_set_exits"] + exit_now.sum(1)
        st["exit_onsets"] = st["exit_onsets"] + (exit_now & ~st["exiting"]).sum(1)
        st["avoidable_exits"] = st["avoidable_exits"] + avoid_now.sum(1)
        st["avoidable_onsets"] = st["avoidable_onsets"] + (avoid_now & ~st["avoiding"]).sum(1)
        st["exiting"], st["avoiding"] = exit_now, avoid_now
        standing = (old.speed[:, :a] < STANDING_SPEED) & alive
        st["standing_steps"] = st["standing_steps"] + standing.sum(1)
        st["agent_steps"] = st["agent_steps"] + alive.sum(1)
        st["return"] = st["return"] + reward.mean(1)
        st["cost"] = st["cost"] + cost.mean(1)
        others = new.alive.unsqueeze(1) & ~torch.eye(
            a, self.num_vehicles, dtype=torch.bool, device=self.device
        )
        dist = torch.where(
            others & new.alive[:, :a].unsqueeze(2), dist_now, torch.full_like(dist_now, math.inf)
        )
        st["min_gap"] = torch.minimum(st["min_gap"], dist.amin((1, 2)))
        passed = (new.s[:, :a] >= self.pass_s).all(1)
        first = passed & torch.isnan(st["time_to_pass"])
        st["time_to_pass"] = torch.where(first, new.time, st["time_to_pass"])
        noncav = new.role != ROLE_CAV
        st["noncav_collision"] = st["noncav_collision"] | (
            (new.crashed & noncav & ~old.crashed).any(1) & ~(new.crashed[:, :a].any(1))
        )
        st["hazard_started"] = st["hazard_started"] | (new.time >= new.hazard_onset)
        return st

    def metrics(self, idx: torch.Tensor, new: WorldState, stats: Stats) -> dict[str, torch.Tensor]:
        """`info["episode"]`: the metrics of the episodes of lanes `idx` [E] that finished in
        `new`, from their final statistics `stats`."""
        a = self.num_agents
        st = stats
        return {
            "lane": idx,
            "episode": new.episode[idx],
            "collided": new.crashed[idx, :a].any(1),
            "return": st["return"][idx],
            "mean_cost": st["cost"][idx] / new.step[idx].to(torch.float32),
            "min_gap": st["min_gap"][idx],
            "time_to_pass": st["time_to_pass"][idx],
            "length": new.step[idx],
            "noncav_collision": st["noncav_collision"][idx],
            "hazard_started": st["hazard_started"][idx],
            "shield_interventions": st["shield_interventions"][idx],
            "emergency_stops": st["emergency_stops"][idx],
            "substitutions": st["substitutions"][idx],
            "safe_set_exits": st["safe_set_exits"][idx],
            "exit_onsets": st["exit_onsets"][idx],
            "avoidable_exits": st["avoidable_exits"][idx],
            "avoidable_onsets": st["avoidable_onsets"][idx],
            "standing_steps": st["standing_steps"][idx],
            "agent_steps": st["agent_steps"][idx],
            "min_barrier": st["min_barrier"][idx],
        }

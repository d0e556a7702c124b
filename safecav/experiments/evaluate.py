"""Evaluate a policy over a fixed number of seeded episodes and summarise with intervals."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import torch
from tqdm import tqdm

from safecav.experiments.stats import mean_interval, wilson_interval
from safecav.policies.base import Policy


@dataclass
class EvalResult:
    """Per-episode outcomes and their summary."""

    collided: torch.Tensor  # [E] bool
    returns: torch.Tensor  # [E]
    metrics: dict[
        str, torch.Tensor
    ]  # every per-episode metric, [E] each, ordered by (lane, episode)
    shielded: bool = False  # the env had a shield (safe-set exits are measured)

    @staticmethod
    def from_rows(rows: list[dict[str, torch.Tensor]], shielded: bool) -> EvalResult:
        """The result of per-episode metric rows (dicts of [E_i] tensors), ordered by
        (lane, episode)."""
        metrics = {k: torch.cat([r[k] for r in rows]) for k in rows[0]}
        order = torch.argsort(metrics["lane"] * (1 << 32) + metrics["episode"])
        metrics = {k: v[order] for k, v in metrics.items()}
        return EvalResult(
            collided=metrics["collided"],
            returns=metrics["return"],
            metrics=metrics,
            shielded=shielded,
        )

    @property
    def episodes(self) -> int:
        return int(self.collided.numel())

    def summary(self) -> dict[str, Any]:
        free = int((~self.collided).sum())
        n = self.episodes
        mean, lo, hi = mean_interval(self.returns)
        steps = float(self.metrics["agent_steps"].sum()) if "agent_steps" in self.metrics else 0.0

        def per_1000(key: str) -> float:
            if not steps or key not in self.metrics:
                return float("nan")
            return 1000.0 * float(self.metrics[key].sum()) / steps

        return {
            "collision_free_rate": free / n if n else float("nan"),
            "collision_free_ci": list(wilson_interval(free, n)),
            "mean_return": mean,
            "return_ci": [lo, hi],
            "episodes": n,
            # Agent-steps whose next state broke a barrier row the agent had to keep (nan
            # without a shield), and the share of agent-steps in an emergency stop.
            "safe_set_exits_per_1000_steps": (
                per_1000("safe_set_exits") if self.shielded else float("nan")
            ),
            # The same counted per event (an exit that does not continue one of the step
            # before), and the avoidable ones: some control of the ego would have kept the
            # broken row, so the guarantee was lost there (the others are rows no control
            # could keep, e.g. against an unconnected car behind at full throttle).
            "exit_onsets_per_1000_steps": (
                per_1000("exit_onsets") if self.shielded else float("nan")
            ),
            "avoidable_exits_per_1000_steps": (
                per_1000("avoidable_exits") if self.shielded else float("nan")
            ),
            "avoidable_onsets_per_1000_steps": (
                per_1000("avoidable_onsets") if self.shielded else float("nan")
            ),
            "emergency_share": per_1000("emergency_stops") / 1000.0,
            # Share of agent-steps a CAV stood (slower than 0.5 m/s).
            "standing_share": per_1000("standing_steps") / 1000.0,
        }


def run_episodes(env, policy: Policy, episodes: int, progress: bool | None = None) -> EvalResult:
    """Run exactly `episodes` episodes spread over the env's lanes and collect their metrics.

    Each lane b contributes a fixed quota of episodes (its first ones), decided before running,
    so the sample is not biased towards short episodes. Lanes past their quota keep stepping
    (the batch moves together) but their extra episodes are discarded.
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    b = env.num_envs
    quota = torch.full((b,), episodes // b, dtype=torch.long)
    quota[: episodes % b] += 1
    done = torch.zeros(b, dtype=torch.long)
    rows: list[dict[str, torch.Tensor]] = []
    show = sys.stderr.isatty() if progress is None else progress
    bar = None
    if show:
        bar = tqdm(total=episodes, unit="ep", desc=env.scenario.name, leave=False)
    obs, info = env.reset()
    while bool((done < quota).any()):
        actions = policy(obs, info)
        obs, _, _, _, _, info = env.step(actions)
        if "episode" in info:
            ep = {k: v.cpu() for k, v in info["episode"].items()}
            lanes = ep["lane"]
            keep = done[lanes] < quota[lanes]
            done.index_add_(0, lanes[keep], torch.ones_like(lanes[keep]))
            rows.append({k: v[keep] for k, v in ep.items()})
            if bar is not None:
                bar.update(int(keep.sum()))
                free = torch.cat([~r["collided"] for r in rows]).float().mean()
                bar.set_postfix(collision_free=f"{float(free):.3f}")
    if bar is not None:
        bar.close()
    return EvalResult.from_rows(rows, shielded=getattr(env, "shield", None) is not None)

"""Evaluation episodes in SUMO, in parallel processes (libsumo is one simulation per process).

The episodes are laid out as `run_episodes` lays them out over an embedded env of `lanes`
batch lanes (lane b plays its first `quota_b` episodes), so `evaluate --backend sumo` and
`--backend embedded` with the same `--num-envs` and `--seed` run the same spawns. A job is one
lane; the jobs are spread over `workers` processes.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any

import torch

from safecav.backends.routes import make_routes
from safecav.backends.sumo import make_sumo
from safecav.experiments.evaluate import EvalResult, run_episodes
from safecav.policies import make_policy


@dataclass(frozen=True)
class SumoJob:
    """The episodes of one batch lane in SUMO (picklable: built again in the worker)."""

    scenario: str
    """Scenario name."""
    seed: int
    """Episode seed (the embedded env's)."""
    lane: int
    """Batch lane whose episodes are played [-]."""
    episodes: int
    """Number of episodes of the lane [-]."""
    policy: str | None = "random"
    """Registered policy name (None with `checkpoint`)."""
    checkpoint: str | None = None
    """Run folder of a trained policy."""
    greedy: bool = True
    """A trained policy's most likely safe action (False: sampled, draws seeded per lane)."""
    comm: bool = True
    """V2X on."""
    shield: str = "off"
    """Shield mode."""
    shield_preset: str = "safecav"
    """Shield preset."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Scenario / world / shield settings (`--set`)."""
    sumo: Any = None
    """`SumoConfig` (None: defaults)."""
    network: str | None = None
    """User network file (None: generated from the road map)."""
    routes: str | None = None
    """User routes file in `network` (None: the scenario's seeded spawns)."""
    cav_type: str = "cav"
    """vType id of the agents in `routes`."""
    ucv_slots: int = 16
    """UCV slots with `routes` [-]."""


def lane_quotas(episodes: int, lanes: int) -> list[int]:
    """Episodes per lane as `run_episodes` splits them over `lanes` lanes."""
    return [episodes // lanes + (1 if b < episodes % lanes else 0) for b in range(lanes)]


def run_job(job: SumoJob) -> dict[str, torch.Tensor]:
    """Run one lane's episodes in SUMO; their metrics, with `lane` set to the job's lane."""
    torch.set_num_threads(1)  # one core per worker process
    env = _make_env(job)
    try:
        name = None if job.checkpoint else job.policy
        policy = make_policy(
            name, env, job.seed + job.lane, checkpoint=job.checkpoint, greedy=job.greedy
        )
        result = run_episodes(env, policy, job.episodes, progress=False)
    finally:
        env.close()
    metrics = dict(result.metrics)
    metrics["lane"] = torch.full_like(metrics["lane"], job.lane)
    return metrics


def _make_env(job: SumoJob):
    """The SUMO env of a job: the user's demand with --routes, else the scenario's seeded
    spawns."""
    common = dict(
        seed=job.seed,
        comm=job.comm,
        shield=job.shield,
        shield_preset=job.shield_preset,
        lane=job.lane,
        sumo=job.sumo,
        **job.overrides,
    )
    if job.routes is not None:
        assert job.network is not None
        return make_routes(
            job.scenario,
            job.network,
            job.routes,
            cav_type=job.cav_type,
            ucv_slots=job.ucv_slots,
            **common,
        )
    return make_sumo(job.scenario, network=job.network, **common)


def evaluate_sumo(jobs: list[SumoJob], workers: int = 1) -> EvalResult:
    """Run `jobs` over `workers` processes (1: in this process) and merge their episodes."""
    if workers <= 1 or len(jobs) <= 1:
        parts = [run_job(job) for job in jobs]
    else:
        ctx = get_context("spawn")  # no fork of a process that holds torch threads or libsumo
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            parts = list(pool.map(run_job, jobs))
    return EvalResult.from_rows(parts, shielded=jobs[0].shield != "off")


def jobs_for(episodes: int, lanes: int, **common: Any) -> list[SumoJob]:
    """One job per lane that has episodes (fields of `SumoJob` in `common`)."""
    quotas = lane_quotas(episodes, min(lanes, episodes))
    return [SumoJob(lane=b, episodes=q, **common) for b, q in enumerate(quotas) if q > 0]


__all__ = ["SumoJob", "evaluate_sumo", "jobs_for", "lane_quotas", "run_job"]

"""Information that matters: the GCN-Transformer against the FC encoder, both trained by
gt-cppo's learner, in the test cells where what an agent knows should decide how it drives:
more vehicles than in training (highway-hard's 5 CAVs among 10, and highway's 3 CAVs among 10,
the trained agents themselves), and the hazard ahead known only through V2X (on-board sight
cut to 25 m, so that a follower learns of the braking car only from the CAVs ahead), with and
without communication.

Run: python -m benchmarks.studies.information [--steps 150000] [--seeds 3] [--episodes 100]
[--jobs 2]. The training runs are the ablation study's rows "gt-cppo" and "fc-cppo" in the
same --runs (default runs/ablation, reused when they are finished), trained on highway with
communication; every test is a call job. Writes the section "information" of
docs/benchmarks/ablation.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import torch

import safecav
from benchmarks.common import (
    ROOT,
    after,
    call_job,
    command_line,
    jobs_span,
    load_average,
    machine_line,
    page,
    run_cells,
    write_section,
)
from benchmarks.studies import ablation
from benchmarks.studies.learning import EVAL_SEED
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.stats import mean_interval
from safecav.policies import make_policy
from safecav.policies.base import safe_set
from safecav.policies.reference import first_safe_in_order
from safecav.sim.actions import (
    BRAKE,
    CHANGE_LANE_LEFT,
    CHANGE_LANE_RIGHT,
    FIRST_THROTTLE,
    KEEP_LANE_SPEED,
)

SIGHT = 25.0
"""On-board detection range of the V2X cells [m] (the radio's range stays 100 m)."""

DENSE = {"num_ucvs": 6, "rows": 4, "row_spacing": 16.0, "spawn_jitter": 1.5}
"""Highway with twice its vehicles (3 CAVs, 6 unconnected, the HAZV) in highway-hard's spawn
rows: more vehicles than in training, and the trained agents, no parameters averaged for
added CAVs."""

CELLS: dict[str, tuple[str, bool, dict[str, Any]]] = {
    "highway, as trained": ("highway", True, {}),
    "highway-hard: 5 CAVs, denser traffic": ("highway-hard", True, {}),
    f"highway, sight {SIGHT:g} m: the hazard via V2X": ("highway", True, {"sensor_range": SIGHT}),
    f"highway, sight {SIGHT:g} m, no V2X": ("highway", False, {"sensor_range": SIGHT}),
    f"highway-hard, sight {SIGHT:g} m: via V2X": ("highway-hard", True, {"sensor_range": SIGHT}),
    # Appended: a cell's position names its folders.
    "highway, 3 CAVs among 10 vehicles": ("highway", True, DENSE),
}
"""Test cells: (scenario, communication, safecav.make overrides)."""

ENCODERS = {"GT": "gt-cppo", "FC": "fc-cppo (the FC encoder)"}
"""The two encoders, by the ablation row that trained them."""

EVALUATE = "benchmarks.studies.information:evaluate_cell"
AGREE = "benchmarks.studies.information:agreement_cell"
AGREEMENT_STEPS = 200
"""Steps of the agreement drive (one episode's length on highway) [-]."""


def evaluate_cell(
    scenario: str,
    comm: bool,
    env: dict[str, Any],
    episodes: int,
    folder: Path,
    run: str | None = None,
    policy: str | None = None,
) -> dict:
    """The trained run `run` (greedy) or the driver `policy` on the cell's test episodes, with
    the mask shield; its summary."""
    test_env = safecav.make(
        scenario, num_envs=min(episodes, 100), seed=EVAL_SEED, shield="mask", comm=comm, **env
    )
    act = make_policy(policy, test_env, 0, checkpoint=run)
    return run_episodes(test_env, act, episodes, progress=False).summary()


def fastest_safe(env):
    """A rule for reference: the strongest safe throttle, else keep the lane and speed, else a
    lane change, else brake (the emergency stop where nothing is safe)."""
    throttles = list(range(env.num_actions - 1, FIRST_THROTTLE - 1, -1))
    order = [*throttles, KEEP_LANE_SPEED, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, BRAKE]
    return first_safe_in_order(env, order)


REFERENCES = {
    "idm-mobil": lambda env: make_policy("idm-mobil", env, 0),
    "fastest-safe": fastest_safe,
}
"""Drivers the trained policies are compared with in `agreement_cell`, by name."""


def agreement_cell(
    scenario: str,
    comm: bool,
    env: dict[str, Any],
    episodes: int,
    folder: Path,
    runs: list[str],
    references: list[str],
) -> dict:
    """How often the greedy policies of `runs` and IDM-MOBIL pick the same action, on the
    states the first run drives into (mask shield, the cell's test episodes, `episodes` lanes
    for AGREEMENT_STEPS steps): over the agent-steps where the safe set leaves a choice (two
    or more safe actions), [R + F, R + F] shares for the F `references` (REFERENCES' names) after
    the runs."""
    test_env = safecav.make(
        scenario, num_envs=episodes, seed=EVAL_SEED, shield="mask", comm=comm, **env
    )
    policies = [make_policy(None, test_env, 0, checkpoint=r) for r in runs]
    unknown = [name for name in references if name not in REFERENCES]
    if unknown:
        raise ValueError(f"references: unknown {unknown}; valid: {', '.join(REFERENCES)}")
    policies += [REFERENCES[name](test_env) for name in references]
    obs, info = test_env.reset()
    same = torch.zeros(len(policies), len(policies), dtype=torch.long)
    choices = 0
    for _ in range(AGREEMENT_STEPS):
        actions = torch.stack([p(obs, info) for p in policies])  # [R + F, B, A]
        choice = safe_set(info).sum(-1) >= 2  # [B, A]
        picks = actions[:, choice]  # [R + F, C]
        same += (picks.unsqueeze(0) == picks.unsqueeze(1)).sum(-1)
        choices += int(choice.sum())
        obs, _, _, _, _, info = test_env.step(actions[0])
    return {"agreement": (same.double() / max(choices, 1)).tolist(), "choices": choices}


def agreement_lines(value: dict, seeds: int) -> list[str]:
    """The agreement table's rows: mean share over pairs of distinct runs, by kind of pair."""
    share = torch.tensor(value["agreement"])
    gt, fc, idm, rule = list(range(seeds)), list(range(seeds, 2 * seeds)), 2 * seeds, 2 * seeds + 1

    def mean(pairs: list[tuple[int, int]]) -> str:
        values = [float(share[i, j]) for i, j in pairs if i != j]
        return f"{sum(values) / len(values):.1%}" if values else "-"

    return [
        f"| GT with GT (seeds apart) | {mean([(i, j) for i in gt for j in gt if i < j])} |",
        f"| FC with FC (seeds apart) | {mean([(i, j) for i in fc for j in fc if i < j])} |",
        f"| GT with FC (same seed) | {mean([(i, i + seeds) for i in gt])} |",
        f"| GT with FC (any seeds) | {mean([(i, j) for i in gt for j in fc])} |",
        f"| GT with IDM-MOBIL | {mean([(i, idm) for i in gt])} |",
        f"| FC with IDM-MOBIL | {mean([(j, idm) for j in fc])} |",
        f"| GT with the fastest safe action | {mean([(i, rule) for i in gt])} |",
        f"| FC with the fastest safe action | {mean([(j, rule) for j in fc])} |",
        f"| IDM-MOBIL with the fastest safe action | {mean([(idm, rule)])} |",
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=150_000, help="transitions per training run")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--runs", default=str(ROOT / "runs" / "ablation"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--note", default="", help="a sentence for the section (e.g. the load)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    load_before = load_average()
    root = Path(args.runs).resolve()
    trains = {
        (enc, k): ablation.train_job("highway", row, k, args)
        for enc, row in ENCODERS.items()
        for k in range(args.seeds)
    }
    tests = {}
    for c, (cell, (scenario, comm, env)) in enumerate(CELLS.items()):
        where = dict(scenario=scenario, comm=comm, env=env, episodes=args.episodes)
        for (enc, k), train in trains.items():
            slug = f"info{c}-{enc}-s{k}-e{args.episodes}"
            run = str(root / train.folder)
            job = call_job(f"eval-{slug}", f"evals/{slug}", EVALUATE, run=run, **where)
            tests[(cell, enc, k)] = after(job, train)
        slug = f"info{c}-idm-mobil-e{args.episodes}"
        tests[(cell, "IDM-MOBIL")] = call_job(
            f"eval-{slug}", f"evals/{slug}", EVALUATE, policy="idm-mobil", **where
        )
    order = [trains[(enc, k)] for enc in ENCODERS for k in range(args.seeds)]
    scenario, comm, env = CELLS["highway, as trained"]
    agree = call_job(
        f"agree-info0-e{args.episodes}",
        f"evals/agree-info0-e{args.episodes}",
        AGREE,
        scenario=scenario,
        comm=comm,
        env=env,
        episodes=args.episodes,
        runs=[str(root / t.folder) for t in order],
        references=["idm-mobil", "fastest-safe"],
    )
    agree = dataclasses.replace(
        agree, deps=tuple(t.id for t in order), dep_folders=tuple(t.folder for t in order)
    )
    jobs = [*trains.values(), *tests.values(), agree]
    results = run_cells(jobs, root, threads=1, workers=args.jobs)
    parts = [
        "## Information that matters: GT against FC",
        "",
        f"Measured by `{command_line(argv)}`, {jobs_span(results)}: gt-cppo and fc-cppo "
        f"(the same learner on the GCN-Transformer and on the FC encoder), each trained on "
        f"highway with communication for {args.steps:,} transitions, {args.seeds} seeds (the "
        "ablation's runs), tested greedily with the mask shield on the same "
        f"{args.episodes} held-out episodes of each cell (test seed {EVAL_SEED}). Return: "
        "mean over seeds of each seed's mean return, 95% t interval over the seeds. "
        + machine_line(load_before, load_average())
        + (f" {args.note}" if args.note else ""),
        "",
        "| cell | GT return | FC return | GT over FC | intervals apart | IDM-MOBIL | "
        "collision-free (GT, FC) |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: |",
    ]
    for cell in CELLS:
        stats = {}
        for enc in ENCODERS:
            cells = [results[tests[(cell, enc, k)].id]["value"] for k in range(args.seeds)]
            returns = torch.tensor([x["mean_return"] for x in cells])
            free = sum(x["collision_free_rate"] for x in cells) / len(cells)
            stats[enc] = (*mean_interval(returns), free)
        gt, fc = stats["GT"], stats["FC"]
        apart = "yes" if gt[1] > fc[2] or fc[1] > gt[2] else "no"
        idm = results[tests[(cell, "IDM-MOBIL")].id]["value"]["mean_return"]
        parts.append(
            f"| {cell} | {gt[0]:.0f} ({gt[1]:.0f}-{gt[2]:.0f}) | {fc[0]:.0f} ({fc[1]:.0f}-"
            f"{fc[2]:.0f}) | {gt[0] / fc[0] - 1:+.1%} | {apart} | {idm:.0f} | "
            f"{gt[3]:.3f}, {fc[3]:.3f} |"
        )
    value = results[agree.id]["value"]
    parts += [
        "",
        "Do the two encoders learn different drivers? How often two greedy policies pick the "
        "same action, on the states GT seed 0 drives into on highway as trained "
        f"({args.episodes} test episodes x {AGREEMENT_STEPS} steps, test seed {EVAL_SEED}), "
        f"over the {value['choices']:,} agent-steps where the shield leaves two or more safe "
        "actions (`agreement_cell`):",
        "",
        "| pair | same action |",
        "| --- | ---: |",
        *agreement_lines(value, args.seeds),
    ]
    body = "\n".join(parts)
    print(body)
    if not args.no_write:
        write_section("information", body, page("ablation"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

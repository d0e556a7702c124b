"""The improved learner, choice by choice: gt-cppo (safecav/algo/config.py) against the
paper's gt-ca2c and against gt-cppo with one of its choices taken back, each row trained on the
same budget of transitions with 3 seeds and tested on the same held-out episodes, beside
IDM-MOBIL and the planner's figure where the planning-ceiling study has one.

Run: python -m benchmarks.studies.ablation [--steps 150000] [--seeds 3] [--episodes 100]
[--scenarios highway] [--rows all] [--jobs 2]. Every (scenario, row, seed) is a training job
and every test a call job of the harness's job engine in --runs (default runs/ablation), so a
cut run continues where it stopped. A row's figure is the mean over seeds of each seed's mean
test return, with a Student t interval over the seeds (3 seeds: wide; the per-seed figures are
in the table), and the collision-free rate of all its test episodes together.
Writes the section "ablation_SCENARIO_STEPSk" of docs/benchmarks/ablation.md (STEPS the budget
in thousands of transitions). With --validation the same runs are tested greedily on
validation episodes instead, and only printed: a setting is chosen there, then reported on
the test episodes (gt-cppo's hold, 4 or 2 steps: `--rows 1,11 --validation`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

import torch

from benchmarks.common import (
    ROOT,
    command_line,
    jobs_span,
    load_average,
    machine_line,
    page,
    run_cells,
    write_section,
)
from benchmarks.studies.learning import EVAL_SEED, eval_job
from safecav.algo.config import method_config
from safecav.experiments.harness.jobs import Job
from safecav.experiments.stats import gap_share, mean_interval
from safecav.protocol import VALIDATION_SEED_BASE

ROWS: dict[str, tuple[str, dict[str, Any]]] = {
    "gt-ca2c (the paper's)": ("gt-ca2c", {}),
    "gt-cppo": ("gt-cppo", {}),
    "gt-cppo, a2c update": ("gt-cppo", {"update": "a2c", "rollout_steps": 16}),
    "gt-cppo, no value normalisation": ("gt-cppo", {"value_norm": False}),
    "gt-cppo, no agent id": ("gt-cppo", {"agent_id": False}),
    "gt-cppo, no centralised critic": ("gt-cppo", {"central_critic": False}),
    "gt-cppo, the paper's dual term": ("gt-cppo", {"dual_scaling": "paper"}),
    "gt-cppo, epsilon 0.2 held": ("gt-cppo", {"epsilon_start": 0.2, "epsilon_end": 0.2}),
    "gt-cppo, a decision every step": ("gt-cppo", {"hold": 1}),
    "fc-cppo (the FC encoder)": ("fc-cppo", {}),
    "gt-cppo, released when the safe set changes": ("gt-cppo", {"hold_release": "safe-set"}),
    "gt-cppo, decisions held 2 steps": ("gt-cppo", {"hold": 2}),
    "fc-cppo, decisions held 2 steps": ("fc-cppo", {"hold": 2}),
}
"""Each row: (method preset, TrainConfig overrides); a gt-cppo row without one choice, or with
another hold (rows 10-12)."""

SLUGS = {name: str(i) for i, name in enumerate(ROWS)}
"""Folder names of the rows (their position in ROWS)."""


def train_job(scenario: str, row: str, seed: int, args) -> Job:
    method, overrides = ROWS[row]
    cfg = method_config(
        method,
        scenario=scenario,
        seed=seed,
        num_envs=args.num_envs,
        total_steps=args.steps,
        threads=1,
        **overrides,
    )
    folder = f"{scenario}-r{SLUGS[row]}-s{seed}"
    return Job(f"train-{folder}", "train", folder, {"config": dataclasses.asdict(cfg)})


def seeds_text(values: list[float]) -> str:
    mean = sum(values) / len(values)
    if len(values) < 2:
        return f"{mean:.0f}"
    _, lo, hi = mean_interval(torch.tensor(values))
    return f"{mean:.0f} ({lo:.0f}-{hi:.0f})"


VALIDATION_SEED = VALIDATION_SEED_BASE + 7
"""Episodes a setting is chosen on (--validation): a validation seed, neither a training seed
nor a test seed, nor any training run's own checkpoint-choosing seed (VALIDATION_SEED_BASE +
its training seed, 0..2 here)."""


def choose_on_validation(scenarios, names, trains, root: Path, args) -> int:
    """Every row's runs tested greedily on the validation episodes; prints each row's mean
    over seeds and the seeds' figures, writes no section."""
    tests = {
        key: eval_job(
            key[0],
            f"r{SLUGS[key[1]]}-s{key[2]}-v{VALIDATION_SEED}",
            args.episodes,
            train,
            run=str(root / train.folder),
            seed=VALIDATION_SEED,
        )
        for key, train in trains.items()
    }
    results = run_cells([*trains.values(), *tests.values()], root, threads=1, workers=args.jobs)
    for s in scenarios:
        print(f"{s}, greedy on {args.episodes} validation episodes (seed {VALIDATION_SEED}):")
        for r in names:
            g = [results[tests[(s, r, k)].id]["value"]["mean_return"] for k in range(args.seeds)]
            print(f"  {r}: {seeds_text(g)}; per seed {', '.join(f'{x:.0f}' for x in g)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=150_000, help="transitions per training run")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=100, help="test episodes per run")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--scenarios", default="highway")
    ap.add_argument("--rows", default="all", help="comma-separated row numbers (0-based)")
    ap.add_argument("--runs", default=str(ROOT / "runs" / "ablation"))
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes, one thread each")
    ap.add_argument(
        "--planner",
        action="store_true",
        help="test the planning ceiling on the same episodes too (about 12 s per episode)",
    )
    ap.add_argument(
        "--validation",
        action="store_true",
        help=f"test greedily on validation episodes (seed {VALIDATION_SEED}) to choose a "
        "setting, not on test episodes; prints only",
    )
    ap.add_argument("--note", default="", help="a sentence for the section (e.g. the load)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    names = list(ROWS)
    if args.rows != "all":
        try:
            names = [names[int(i)] for i in args.rows.split(",")]
        except (ValueError, IndexError):
            ap.error(f"--rows: numbers in 0..{len(ROWS) - 1} or 'all', got {args.rows!r}")
    scenarios = args.scenarios.split(",")
    load_before = load_average()
    trains = {
        (s, r, k): train_job(s, r, k, args)
        for s in scenarios
        for r in names
        for k in range(args.seeds)
    }
    root = Path(args.runs).resolve()
    if args.validation:
        return choose_on_validation(scenarios, names, trains, root, args)
    tests: dict[tuple, Job] = {}
    for (s, r, k), train in trains.items():
        run = str(root / train.folder)
        slug = f"r{SLUGS[r]}-s{k}"
        tests[(s, r, k, "greedy")] = eval_job(s, slug, args.episodes, train, run=run)
        sampled = f"{slug}-sampled"
        tests[(s, r, k, "sampled")] = eval_job(
            s, sampled, args.episodes, train, run=run, greedy=False
        )
    for s in scenarios:
        tests[(s, "idm-mobil")] = eval_job(s, "idm-mobil", args.episodes, policy="idm-mobil")
        if args.planner:
            tests[(s, "planner")] = eval_job(s, "planner", args.episodes, policy="planner")
    results = run_cells([*trains.values(), *tests.values()], root, threads=1, workers=args.jobs)
    for s in scenarios:
        idm = results[tests[(s, "idm-mobil")].id]["value"]
        ceiling = results[tests[(s, "planner")].id]["value"] if args.planner else None
        parts = [
            f"## Ablation of gt-cppo on {s}, {args.steps:,} transitions per run",
            "",
            f"Measured by `{command_line(argv)}`, {jobs_span(results)}: every row trained "
            f"{args.steps:,} transitions (B = {args.num_envs}) for each of {args.seeds} seeds "
            f"(0..{args.seeds - 1}), one torch thread per run, {args.jobs} runs at a time; each "
            f"seed's policy tested with the mask shield on the same {args.episodes} held-out "
            f"episodes (test seed {EVAL_SEED}), greedily and sampled. Return: mean over seeds of "
            "each seed's mean return (95% t interval over the seeds); per seed in the last "
            "column. Collision-free: all test episodes of the row. "
            + machine_line(load_before, load_average())
            + (f" {args.note}" if args.note else ""),
            "",
            f"IDM-MOBIL on the same episodes: return {idm['mean_return']:.0f}, collision-free "
            f"{idm['collision_free_rate']:.3f}"
            + (
                f"; the planning ceiling (safecav/policies/planner.py at its default budget): "
                f"{ceiling['mean_return']:.0f}, collision-free "
                f"{ceiling['collision_free_rate']:.3f}. Share of the gap: (row - IDM-MOBIL) / "
                "(planner - IDM-MOBIL), of the better of greedy and sampled."
                if ceiling
                else "."
            ),
            "",
            "| row | greedy return | sampled return | vs IDM-MOBIL (best of the two) | "
            + ("share of the gap | " if ceiling else "")
            + "collision-free (greedy, sampled) | minutes per run | greedy per seed |",
            "| --- | ---: | ---: | ---: | "
            + ("---: | " if ceiling else "")
            + "---: | ---: | --- |",
        ]
        for r in names:
            seeds = range(args.seeds)
            greedy = [results[tests[(s, r, k, "greedy")].id]["value"] for k in seeds]
            sampled = [results[tests[(s, r, k, "sampled")].id]["value"] for k in seeds]
            g = [x["mean_return"] for x in greedy]
            p = [x["mean_return"] for x in sampled]
            best = max(sum(g), sum(p)) / len(g)
            free = [
                sum(x["collision_free_rate"] for x in side) / len(side)
                for side in (greedy, sampled)
            ]
            minutes = [results[trains[(s, r, k)].id]["seconds"] / 60 for k in seeds]
            share = (
                f"{gap_share(best, idm['mean_return'], ceiling['mean_return']):.0%} | "
                if ceiling
                else ""
            )
            parts.append(
                f"| {r} | {seeds_text(g)} | {seeds_text(p)} | "
                f"{best / idm['mean_return'] - 1:+.1%} | "
                + share
                + f"{free[0]:.3f}, {free[1]:.3f} | "
                f"{sum(minutes) / len(minutes):.1f} | {', '.join(f'{x:.0f}' for x in g)} |"
            )
        body = "\n".join(parts)
        print(body)
        if not args.no_write and not math.isnan(idm["mean_return"]):
            write_section(f"ablation_{s}_{args.steps // 1000}k", body, page("ablation"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

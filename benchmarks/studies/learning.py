"""Learning within a wall-time budget: gt-ca2c and fc-ca2c (same budget each) on highway and
intersection against the shielded random, keep-lane and IDM-MOBIL drivers on the same
held-out episodes, with learning curves and what each policy does (action shares).

Run: python -m benchmarks.studies.learning [--minutes 30] [--episodes 500] [--jobs 2] [--reuse]
Each trained method is evaluated twice: greedily (the policy's most likely safe action, as
`safecav evaluate` does) and sampled (its distribution over the safe set), since a greedy
policy that has not learned state-dependence collapses onto one action. `--reuse` keeps the
runs already trained in the runs folder (their note.txt) and only evaluates.
Writes the section "learning" of docs/benchmarks/learning.md and
docs/figures/learning_<scenario>.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

import safecav
from benchmarks.common import FIGURES, ROOT, page, save_figure, write_section
from safecav.algo.config import method_config
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.overrides import add_set_option
from safecav.experiments.train import train
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE
from safecav.sim.actions import BRAKE, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT
from safecav.sim.features import EGO

EVAL_SEED = TEST_SEED_BASE
"""Evaluation seed: a test seed, whose episodes never appear in training (seed 0)."""
METHODS = ("gt-ca2c", "fc-ca2c")
BASELINES = ("random", "keep-lane", "idm-mobil")
CHECKPOINT_EVERY = 25
"""Cycles between checkpoints; a --cycles budget ends on one."""
NOTE_FILE = "learning_note.txt"
"""A finished run's training summary, kept in its folder for `--reuse`."""


def counting(policy, k: int, counts: torch.Tensor):
    """`policy` that also adds each step's chosen actions into `counts` [K + 1]."""

    def act(obs, info):
        action = policy(obs, info)
        alive = obs["ego"][..., EGO["alive"]] > 0.5
        counts.add_(torch.bincount(action[alive], minlength=k + 1))
        return action

    return act


def plot(runs: dict[str, Path], scenario: str, out: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3.2))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    for method, run in runs.items():
        _curves(run, method, ax1, ax2)
    ax1.set(xlabel="environment transitions", ylabel="episode return", title=scenario)
    ax2.set(xlabel="environment transitions", ylabel="collision-free rate (training)")
    ax2.set_ylim(0.0, 1.02)
    ax1.legend(fontsize=7)
    fig.suptitle(
        "moving average over 25 training cycles, weighted by finished episodes", fontsize=8
    )
    fig.tight_layout()
    save_figure(fig, out)


def _curves(run: Path, label: str, ax1, ax2) -> None:
    with (run / "metrics.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["charts/return"]]
    if not rows:
        return  # no episode finished yet
    steps = [int(r["step"]) for r in rows]
    episodes = torch.tensor([float(r["charts/episodes"]) for r in rows])

    def smooth(key: str, window: int = 25) -> list[float]:
        # episode-weighted moving average: a cycle ends only a few episodes
        x = torch.tensor([float(r[key]) for r in rows]) * episodes
        k = torch.ones(1, 1, window)
        num = torch.nn.functional.conv1d(x.view(1, 1, -1), k, padding=window - 1)[0, 0]
        den = torch.nn.functional.conv1d(episodes.view(1, 1, -1), k, padding=window - 1)[0, 0]
        return (num / den.clamp(min=1e-9))[: len(rows)].tolist()

    ax1.plot(steps, smooth("charts/return"), lw=1.2, label=label)
    ax2.plot(steps, smooth("charts/collision_free_rate"), lw=1.2, label=label)


def _tail(run: Path) -> tuple[float, float]:
    """Mean J^C and lambda over the last quarter of a run's training cycles."""
    with (run / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    tail = rows[-max(1, len(rows) // 4) :]
    jc = sum(float(r["charts/cost_return"]) for r in tail) / len(tail)
    lam = sum(float(r["charts/lambda"]) for r in tail) / len(tail)
    return jc, lam


def row(name: str, s: dict) -> str:
    lo, hi = s["collision_free_ci"]
    rlo, rhi = s["return_ci"]
    share = s["action_share"]
    return (
        f"| {name} | {s['collision_free_rate']:.3f} ({lo:.3f}-{hi:.3f}) | "
        f"{s['mean_return']:.0f} ({rlo:.0f}-{rhi:.0f}) | {s['mean_speed']:.1f} | "
        f"{share['throttle']:.2f} | {share['keep']:.2f} | {share['brake']:.2f} | "
        f"{share['lane_change']:.2f} | {share['emergency']:.3f} | {s['mean_min_gap']:.1f} | "
        f"{s['mean_distance']:.1f} |"
    )


def shares(counts: torch.Tensor) -> dict[str, float]:
    c = counts.float() / counts.sum().clamp(min=1)
    k = counts.numel() - 1
    return {
        "keep": float(c[0]),
        "lane_change": float(c[CHANGE_LANE_LEFT] + c[CHANGE_LANE_RIGHT]),
        "brake": float(c[BRAKE]),
        "throttle": float(c[BRAKE + 1 : k].sum()),
        "emergency": float(c[k]),
    }


def _train_job(job: tuple) -> str:
    """Train one (scenario, method) for `minutes` (or `cycles`) in its own process; returns
    its note."""
    scenario, method, num_envs, minutes_budget, runs, reuse, overrides, cycles = job
    torch.set_num_threads(1)
    run = Path(runs) / f"{scenario}-{method}"
    if reuse and (run / NOTE_FILE).exists():
        return (run / NOTE_FILE).read_text()
    shutil.rmtree(run, ignore_errors=True)
    cfg = method_config(
        method,
        scenario=scenario,
        num_envs=num_envs,
        total_steps=10**9,
        checkpoint_every=CHECKPOINT_EVERY,
        **overrides,
    )
    t0 = time.perf_counter()
    if cycles:  # a budget in transitions: the same for every run whatever the load
        trainer = train(cfg, run, progress=False, stop_after_cycles=cycles)
    else:
        trainer = train(cfg, run, progress=False, max_seconds=minutes_budget * 60)
    minutes = (time.perf_counter() - t0) / 60
    jc, lam = _tail(run)
    note = (
        f"{method}: {trainer.steps:,} transitions in {minutes:.1f} min, J^C {jc:.1f} m "
        f"and lambda {lam:.2f} over the last quarter of training (zeta {cfg.zeta:g} m), "
        f"{trainer.num_params:,} parameters per agent, parameter spread at the end "
        f"{trainer.agents.spread():.2e}"
    )
    print(scenario, note, flush=True)
    (run / NOTE_FILE).write_text(note)
    return note


def _evaluate_job(job: tuple[str, list[str], int, str]) -> dict[str, dict]:
    """Evaluate the trained methods and the baselines of one scenario on the test episodes."""
    scenario, methods, episodes, runs = job
    torch.set_num_threads(1)
    n = min(episodes, 100)
    results = {}
    for name in (*methods, *(f"{m} (sampled)" for m in methods), *BASELINES):
        env = safecav.make(scenario, num_envs=n, seed=EVAL_SEED, shield="mask")
        if name in methods:
            policy = make_policy(None, env, 0, checkpoint=Path(runs) / f"{scenario}-{name}")
        elif name.endswith(" (sampled)"):
            method = name.removesuffix(" (sampled)")
            run = Path(runs) / f"{scenario}-{method}"
            policy = make_policy(None, env, 0, checkpoint=run, greedy=False)
        else:
            policy = make_policy(name, env, 0)
        counts = torch.zeros(env.num_actions + 1, dtype=torch.long)
        result = run_episodes(
            env, counting(policy, env.num_actions, counts), episodes, progress=False
        )
        summary = result.summary()
        steps = result.metrics["length"].float()
        summary["mean_speed"] = float((result.returns / steps).mean())
        summary["mean_min_gap"] = float(result.metrics["min_gap"].mean())
        summary["mean_distance"] = float(result.metrics["mean_cost"].mean())
        summary["action_share"] = shares(counts)
        results[name] = summary
        print(scenario, name, summary, flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="per method and scenario")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--scenarios", default="highway,intersection")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--runs", default=str(ROOT / "runs" / "learning"))
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="keep finished runs, only evaluate")
    ap.add_argument(
        "--cycles", type=int, default=0, help="train this many cycles instead of --minutes"
    )
    add_set_option(ap)  # TrainConfig overrides of every run, e.g. --set dual_update=false
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes, one torch thread each")
    args = ap.parse_args(argv)
    if args.cycles % CHECKPOINT_EVERY:
        ap.error(f"--cycles must be a multiple of {CHECKPOINT_EVERY} (the checkpoint period)")
    torch.set_num_threads(1)
    methods = args.methods.split(",")
    sets = dict(args.overrides)
    budget = f"--cycles {args.cycles}" if args.cycles else f"--minutes {args.minutes:g}"
    extra = "".join(f" --set {k}={json.dumps(v)}" for k, v in sets.items())
    parts = [
        "## Learning within a wall-time budget, against IDM-MOBIL",
        "",
        f"Measured by `python -m benchmarks.studies.learning {budget} --episodes "
        f"{args.episodes} --num-envs {args.num_envs} --jobs {args.jobs}{extra}`: "
        f"{', '.join(methods)} each trained for "
        + (
            f"{args.cycles} cycles of 16 steps"
            if args.cycles
            else f"at most {args.minutes:g} minutes of wall time"
        )
        + " on this CPU (seed 0, "
        f"one torch thread per run, {args.jobs} runs at a time in their own processes), "
        "then evaluated with the mask shield, greedily and sampled (the rows "
        "marked sampled draw from the policy's distribution over the safe set), on "
        f"{args.episodes} held-out episodes (test seed {EVAL_SEED}), next to the shielded "
        "random, keep-lane and IDM-MOBIL drivers on the same episodes. Intervals: 95% Wilson "
        "(collision-free rate) and Student t (mean return). Speed: mean over episodes of the "
        "episode's mean team speed (return / steps) [m/s]; action shares over the decisions of "
        "agents still in the scene; min gap: mean over episodes of the smallest CAV distance; "
        "mean cost: mean over episodes of the per-step cost (distance to the closest vehicle), "
        "the undiscounted counterpart of J^C.",
    ]
    scenarios = args.scenarios.split(",")
    jobs = [(scenario, method) for scenario in scenarios for method in methods]
    with ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn")) as pool:
        trained = dict(
            zip(
                jobs,
                pool.map(
                    _train_job,
                    [
                        (
                            s,
                            m,
                            args.num_envs,
                            args.minutes,
                            args.runs,
                            args.reuse,
                            sets,
                            args.cycles,
                        )
                        for s, m in jobs
                    ],
                ),
                strict=True,
            )
        )
        evaluated = dict(
            zip(
                scenarios,
                pool.map(
                    _evaluate_job,
                    [(s, methods, args.episodes, args.runs) for s in scenarios],
                ),
                strict=True,
            )
        )
    for scenario in scenarios:
        runs = {m: Path(args.runs) / f"{scenario}-{m}" for m in methods}
        notes = [trained[(scenario, m)] for m in methods]
        fig = FIGURES / f"learning_{scenario}.png"
        if not args.no_write:
            plot(runs, scenario, fig)
        results = evaluated[scenario]
        best_name = max(BASELINES, key=lambda k: results[k]["mean_return"])
        best = results[best_name]["mean_return"]
        gains = ", ".join(f"{m} {results[m]['mean_return'] / best - 1:+.1%}" for m in methods)
        vs_fc = ""
        if "gt-ca2c" in results and "fc-ca2c" in results:
            vs_fc = (
                f"; gt-ca2c over fc-ca2c "
                f"{results['gt-ca2c']['mean_return'] / results['fc-ca2c']['mean_return'] - 1:+.1%}"
            )
        parts += [
            "",
            f"**{scenario}**: " + "; ".join(notes) + ". Return against the best baseline "
            f"({best_name}): {gains}{vs_fc}.",
            "",
            "| policy (mask shield) | collision-free rate (95% CI) | mean return (95% CI) | "
            "speed [m/s] | throttle | keep | brake | lane change | emergency | min gap [m] | "
            "mean cost [m] |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
            *(row(k, v) for k, v in results.items()),
            "",
            f"![learning curve {scenario}](../figures/learning_{scenario}.png)",
        ]
    body = "\n".join(parts)
    print(body)
    if not args.no_write:
        write_section("learning", body, page("learning"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

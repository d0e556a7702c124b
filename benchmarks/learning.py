"""Learning within a wall-time budget: gt-ca2c on highway and intersection against the
shielded random and keep-lane policies on held-out episodes, with learning curves.

Run: python benchmarks/learning.py [--minutes 30] [--episodes 500]
Writes docs/benchmarks.md's "learning" section and docs/figures/learning_<scenario>.png.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

import safecav  # noqa: E402
from safecav.algo.cmaa2c import method_config  # noqa: E402
from safecav.experiments.evaluate import run_episodes  # noqa: E402
from safecav.experiments.policies import keep_lane_policy, random_policy  # noqa: E402
from safecav.experiments.train import train, trained_policy  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
EVAL_SEED = 100_000
"""Evaluation seed: its episodes' random keys never appear in training (seed 0)."""


def plot(run: Path, scenario: str, out: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with (run / "metrics.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["charts/return"]]
    steps = [int(r["step"]) for r in rows]
    episodes = torch.tensor([float(r["charts/episodes"]) for r in rows])

    def smooth(key: str, window: int = 25) -> list[float]:
        # episode-weighted moving average: a cycle ends only a few episodes
        x = torch.tensor([float(r[key]) for r in rows]) * episodes
        k = torch.ones(1, 1, window)
        num = torch.nn.functional.conv1d(x.view(1, 1, -1), k, padding=window - 1)[0, 0]
        den = torch.nn.functional.conv1d(episodes.view(1, 1, -1), k, padding=window - 1)[0, 0]
        return (num / den.clamp(min=1e-9))[: len(rows)].tolist()

    fig = Figure(figsize=(8, 3.2))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(steps, smooth("charts/return"), lw=1.2)
    ax1.set(xlabel="environment transitions", ylabel="episode return", title=scenario)
    ax2.plot(steps, smooth("charts/collision_free_rate"), lw=1.2)
    ax2.set(xlabel="environment transitions", ylabel="collision-free rate (training)")
    ax2.set_ylim(0.0, 1.02)
    fig.suptitle(
        "moving average over 25 training cycles, weighted by finished episodes", fontsize=8
    )
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def row(name: str, s: dict) -> str:
    lo, hi = s["collision_free_ci"]
    rlo, rhi = s["return_ci"]
    return (
        f"| {name} | {s['collision_free_rate']:.3f} ({lo:.3f}-{hi:.3f}) | "
        f"{s['mean_return']:.0f} ({rlo:.0f}-{rhi:.0f}) |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--scenarios", default="highway,intersection")
    ap.add_argument("--runs", default=str(ROOT / "runs" / "learning"))
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    parts = [
        f"Measured by `python benchmarks/learning.py --minutes {args.minutes:g} --episodes "
        f"{args.episodes} --num-envs {args.num_envs}`: gt-ca2c trained for at most "
        f"{args.minutes:g} minutes of wall time on this CPU (seed 0), then evaluated greedily "
        f"with the mask shield on {args.episodes} held-out episodes (seed {EVAL_SEED}), next to "
        "the shielded random and keep-lane policies on the same episodes. Intervals: 95% Wilson "
        "(collision-free rate) and Student t (mean return).",
    ]
    for scenario in args.scenarios.split(","):
        run = Path(args.runs) / f"{scenario}-gt-ca2c"
        shutil.rmtree(run, ignore_errors=True)
        cfg = method_config(
            "gt-ca2c",
            scenario=scenario,
            num_envs=args.num_envs,
            total_steps=10**9,
            checkpoint_every=25,
        )
        t0 = time.perf_counter()
        trainer = train(cfg, run, progress=False, max_seconds=args.minutes * 60)
        minutes = (time.perf_counter() - t0) / 60
        fig = ROOT / "docs" / "figures" / f"learning_{scenario}.png"
        plot(run, scenario, fig)
        n = min(args.episodes, 100)
        results = {}
        for name in ("gt-ca2c", "random", "keep-lane"):
            env = safecav.make(scenario, num_envs=n, seed=EVAL_SEED, shield="mask")
            if name == "gt-ca2c":
                policy = trained_policy(run, env)
            elif name == "random":
                policy = random_policy(env, 0)
            else:
                policy = keep_lane_policy(env)
            results[name] = run_episodes(env, policy, args.episodes, progress=False).summary()
            print(scenario, name, results[name])
        best = max(results["random"]["mean_return"], results["keep-lane"]["mean_return"])
        gain = results["gt-ca2c"]["mean_return"] / best - 1
        parts += [
            "",
            f"**{scenario}**: {trainer.steps:,} transitions in {minutes:.1f} min; agents' "
            f"parameter spread at the end {trainer.agents.spread():.2e}; return "
            f"{gain:+.1%} over the better baseline.",
            "",
            "| policy (mask shield) | collision-free rate (95% CI) | mean return (95% CI) |",
            "| --- | ---: | ---: |",
            *(row(k, v) for k, v in results.items()),
            "",
            f"![learning curve {scenario}](figures/learning_{scenario}.png)",
        ]
    body = "\n".join(parts)
    print(body)
    if not args.no_write:
        write_section("learning", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())

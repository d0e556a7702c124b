"""Third-party MARL on safecav: BenchMARL's MAPPO and IPPO trained on the shielded batched env
within a wall-time budget, then tested beside IDM-MOBIL on the same held-out episodes.

Each (scenario, algorithm, training seed) trains through BenchMARL's own `Experiment` on
`safecav.envs.benchmarl_tasks.SafeCAVTask` (mask shield, comm on; BenchMARL's default MAPPO /
IPPO and MLP settings except those of `ThirdPartySettings`, as the harness trains them). The
number of iterations is fitted to `--minutes` from two timed short runs of the same settings
(2 and 6 iterations: the time per iteration and the run's start-up).
Testing: `--episodes` episodes, the first of each lane of test seed TEST_SEED_BASE + training
seed (`safecav.envs.torchrl_env.evaluate_policy`), greedy and sampled, and IDM-MOBIL on the
same episodes (`run_episodes` with one episode per lane, the same seed). Intervals: 95% Wilson
for the collision-free rate, 95% t for the mean return.

    python -m benchmarks.studies.third_party [--minutes 30] [--seeds 3] [--episodes 500]

Appends each cell to benchmarks/results/third_party.jsonl and writes the section
`third_party` of docs/benchmarks/learning.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from typing import Any

import torch

import safecav
from benchmarks.common import (
    ROOT,
    append_jsonl,
    command_line,
    load_average,
    machine_line,
    page,
    read_jsonl,
    utc_now,
    write_section,
)
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.third_party import (
    THIRD_PARTY,
    ThirdPartySettings,
    evaluate_policy,
    experiment,
)
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE

RESULTS = ROOT / "benchmarks" / "results" / "third_party.jsonl"
ALGORITHMS = THIRD_PARTY
NUM_ENVS = 64
"""Training lanes B (BenchMARL's `on_policy_n_envs_per_worker`)."""
ROLLOUT = 50
"""Steps per lane and iteration: 64 x 50 = 3,200 frames per iteration."""
FIT_ITERATIONS = (2, 6)
"""The two short runs whose times fit the iteration count to the budget [iterations]."""


def train(scenario: str, algorithm: str, seed: int, minutes: float) -> tuple[Any, dict]:
    """The trained BenchMARL policy and what the training took."""

    def settings(iterations: int) -> ThirdPartySettings:
        frames = iterations * NUM_ENVS * ROLLOUT
        return ThirdPartySettings(scenario, algorithm, seed, frames, NUM_ENVS, ROLLOUT)

    def timed_run(iterations: int, folder: str) -> tuple[Any, float]:
        torch.manual_seed(seed)
        exp = experiment(settings(iterations), folder)
        start = time.perf_counter()
        exp.run()
        return exp, time.perf_counter() - start

    with tempfile.TemporaryDirectory() as folder:
        # The marginal time per iteration, from two short runs: a run pays its collector's
        # start once, which a single short run would count against every iteration (a fit on
        # 2 iterations alone trained 20.7 of 30 minutes).
        short, long = FIT_ITERATIONS
        seconds = {n: timed_run(n, folder)[1] for n in FIT_ITERATIONS}
        per_iteration = max((seconds[long] - seconds[short]) / (long - short), 1e-3)
        start_up = max(seconds[short] - short * per_iteration, 0.0)
        iterations = max(1, int((minutes * 60 - start_up) / per_iteration))
        exp, wall = timed_run(iterations, folder)
    frames = settings(iterations).frames
    return exp.policy, {"iterations": iterations, "frames": frames, "minutes": wall / 60}


def cell(scenario: str, algorithm: str, seed: int, minutes: float, episodes: int) -> dict:
    policy, trained = train(scenario, algorithm, seed, minutes)
    test_seed = TEST_SEED_BASE + seed
    out = {"scenario": scenario, "algorithm": algorithm, "seed": seed, **trained}
    for mode, greedy in (("greedy", True), ("sampled", False)):
        result = evaluate_policy(
            policy, scenario, episodes, seed=test_seed, deterministic=greedy, shield="mask"
        )
        out[mode] = result.summary()
    env = safecav.make(scenario, num_envs=episodes, seed=test_seed, shield="mask")
    idm = run_episodes(env, make_policy("idm-mobil", env, test_seed), episodes, progress=False)
    out["idm-mobil"] = idm.summary()
    return out


def _fmt(s: dict) -> str:
    lo, hi = s["collision_free_ci"]
    rlo, rhi = s["return_ci"]
    return (
        f"{s['collision_free_rate']:.3f} ({lo:.3f}-{hi:.3f}) / {s['mean_return']:.0f} "
        f"({rlo:.0f}-{rhi:.0f})"
    )


def table(records: list[dict]) -> str:
    rows = [
        "| scenario | algorithm | seed | frames | minutes | greedy | sampled | IDM-MOBIL |",
        "| --- | --- | ---: | ---: | ---: | --- | --- | --- |",
    ]
    for r in records:
        rows.append(
            f"| {r['scenario']} | {r['algorithm']} | {r['seed']} | {r['frames']:,} | "
            f"{r['minutes']:.1f} | {_fmt(r['greedy'])} | {_fmt(r['sampled'])} | "
            f"{_fmt(r['idm-mobil'])} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenarios", default="highway,intersection")
    ap.add_argument("--algorithms", default=",".join(ALGORITHMS))
    ap.add_argument("--seeds", type=int, default=3, help="training seeds 0 .. N-1")
    ap.add_argument("--minutes", type=float, default=30.0, help="training budget per run")
    ap.add_argument("--episodes", type=int, default=500, help="held-out episodes per cell")
    ap.add_argument("--jsonl", default=str(RESULTS), help="results appended here")
    ap.add_argument("--note", default="", help="free text appended to the section")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    algorithms = [a for a in args.algorithms.split(",") if a]
    bad = [a for a in algorithms if a not in ALGORITHMS]
    if bad:
        ap.error(f"--algorithms: a subset of {', '.join(ALGORITHMS)}, got {bad}")
    scenarios = [s for s in args.scenarios.split(",") if s]
    bad = [s for s in scenarios if s not in safecav.SCENARIO_NAMES]
    if bad:
        ap.error(f"--scenarios: a subset of {', '.join(safecav.SCENARIO_NAMES)}, got {bad}")
    load_before = load_average()
    for scenario in scenarios:
        for algorithm in algorithms:
            for seed in range(args.seeds):
                record = {
                    **cell(scenario, algorithm, seed, args.minutes, args.episodes),
                    "run": utc_now(),
                    "command": command_line(argv),
                    "episodes": args.episodes,
                }
                append_jsonl(args.jsonl, record)
                print(table([record]).splitlines()[-1], flush=True)
    load_after = load_average()
    records = read_jsonl(args.jsonl)
    body = "\n".join(
        [
            "## Third-party MARL: BenchMARL MAPPO and IPPO on the shielded env",
            "",
            f"Last command: `{command_line(argv)}`; "
            + machine_line(load_before, load_after, ("benchmarl", "torchrl")),
            "",
            "Every record of benchmarks/results/third_party.jsonl. BenchMARL trains on "
            f"{NUM_ENVS} lanes x {ROLLOUT} steps per iteration, with the settings of "
            "`safecav.experiments.third_party.ThirdPartySettings` (BenchMARL's default MAPPO / "
            "IPPO and MLP otherwise), mask shield, comm on, for the "
            "wall-time budget; each cell is then tested on its held-out episodes (the first "
            "episode of each lane of test seed 1000000 + training seed), greedy and sampled, "
            "beside IDM-MOBIL on the same episodes. Each entry: collision-free rate (Wilson "
            "95%) / mean return (95%).",
            "",
            table(records),
            *(["", args.note] if args.note else []),
        ]
    )
    print(body)
    if not args.no_write:
        write_section("third_party", body, page("learning"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

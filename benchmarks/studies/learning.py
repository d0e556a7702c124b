"""Learning within a wall-time budget: safecav's methods (gt-ca2c and fc-ca2c by default, the
same budget each) on highway and intersection against the shielded random, keep-lane and
IDM-MOBIL drivers on the same held-out episodes, with learning curves and what each policy
does (action shares).

Run: python -m benchmarks.studies.learning [--minutes 30] [--episodes 500] [--jobs 2]
[--methods gt-ca2c,fc-ca2c] [--seeds 1] [--planner-episodes 0] [--section learning]
With --seeds N every method trains seeds 0..N-1 and each seed's policy is tested on the same
held-out episodes. With --planner-episodes N the planner (the planning ceiling,
safecav/policies/planner.py), IDM-MOBIL and every run greedily also drive the first N
episodes of the planning-ceiling study's test seed, where each run's share of the gap from
IDM-MOBIL to the planner is taken (issue 30's goal: 30 minutes, 3 seeds, 500 episodes).
Each trained method is evaluated twice: greedily (the policy's most likely safe action, as
`safecav evaluate` does) and sampled (its distribution over the safe set), since a greedy
policy that has not learned state-dependence collapses onto one action.

Every (scenario, method) is a training job and every row of a scenario's table (a method
greedy, a method sampled, a baseline) a call job of the harness's job engine
(safecav/experiments/harness/jobs.py) in --runs: runs/learning/SCENARIO-METHOD and
runs/learning/evals/SCENARIO-ROW-eEPISODES. Each writes its result.json last and atomically
and a later call reuses it (other settings in the same --runs are an error), so only what is
missing runs (`--reuse` is no longer needed and is ignored), and a finished run is evaluated
as soon as it is done. A training run stopped half-way resumes from its last checkpoint, with
its whole budget (--minutes or --cycles, per call) again. The training summary of the section
(transitions, minutes, J^C, lambda, parameters, spread) is read from the training job's
result and the run's metrics.csv.
Writes the section --section (default "learning") of docs/benchmarks/learning.md, and for
the default section docs/figures/learning_<scenario>.png.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import sys
from pathlib import Path
from typing import Any

import torch

import safecav
from benchmarks.common import (
    FIGURES,
    ROOT,
    after,
    call_job,
    command_line,
    jobs_span,
    load_average,
    machine_line,
    page,
    run_cells,
    save_figure,
    write_section,
)
from safecav.algo.config import method_config
from safecav.algo.runs import BEST_FILE
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.harness.jobs import Job
from safecav.experiments.overrides import add_set_option
from safecav.experiments.stats import gap_share
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE
from safecav.sim.actions import BRAKE, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT
from safecav.sim.features import EGO

EVAL_SEED = TEST_SEED_BASE
"""Evaluation seed: a test seed, whose episodes never appear in training (seed 0)."""
PLANNER_SEED = TEST_SEED_BASE + 21
"""Test seed of the planner's cells: the planning-ceiling study's episodes
(benchmarks/studies/planner_ceiling.py), so its budget check applies to the same episodes."""
METHODS = ("gt-ca2c", "fc-ca2c")
BASELINES = ("random", "keep-lane", "idm-mobil")
CHECKPOINT_EVERY = 25
"""Cycles between checkpoints; a --cycles budget ends on one."""
EVALUATE = "benchmarks.studies.learning:evaluate_cell"
"""The function of the evaluation call jobs."""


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


def _tail(run: Path) -> tuple[float, float, float]:
    """Mean J^C and lambda over the last quarter of a run's training cycles, and the parameter
    spread after its last cycle."""
    with (run / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    tail = rows[-max(1, len(rows) // 4) :]
    jc = sum(float(r["charts/cost_return"]) for r in tail) / len(tail)
    lam = sum(float(r["charts/lambda"]) for r in tail) / len(tail)
    return jc, lam, float(rows[-1]["consensus/param_spread"])


def note(method: str, trained: dict, run: Path) -> str:
    """The training summary of a finished run, from its training job's result and the run's
    metrics.csv; the minutes are the last call's (a resumed run says from which cycle)."""
    jc, lam, spread = _tail(run)
    resumed = trained.get("resumed_from_cycle")
    return (
        f"{method}: {trained['steps']:,} transitions in {trained['seconds'] / 60:.1f} min"
        + (f" (resumed at cycle {resumed})" if resumed else "")
        + f", J^C {jc:.1f} m and lambda {lam:.2f} over the last quarter of training (zeta "
        f"{trained['spec']['config']['zeta']:g} m), {trained['num_params']:,} parameters per "
        f"agent, parameter spread at the end {spread:.2e}"
    )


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


def evaluate_cell(
    scenario: str,
    episodes: int,
    folder: Path,
    policy: str | None = None,
    run: str | None = None,
    greedy: bool = True,
    seed: int = EVAL_SEED,
) -> dict:
    """One row of a scenario's table (a call job; `folder` is its own and stays empty): the
    driver `policy`, or the trained run folder `run` greedily or sampled (`greedy`), with the
    mask shield on the episodes of `seed` (the test episodes; a validation seed to choose a
    setting); its summary with speed, min gap, mean cost and action shares."""
    env = safecav.make(scenario, num_envs=min(episodes, 100), seed=seed, shield="mask")
    policy_fn = make_policy(policy, env, 0, checkpoint=run, greedy=greedy)
    counts = torch.zeros(env.num_actions + 1, dtype=torch.long)
    result = run_episodes(
        env, counting(policy_fn, env.num_actions, counts), episodes, progress=False
    )
    summary = result.summary()
    steps = result.metrics["length"].float()
    summary["mean_speed"] = float((result.returns / steps).mean())
    summary["mean_min_gap"] = float(result.metrics["min_gap"].mean())
    summary["mean_distance"] = float(result.metrics["mean_cost"].mean())
    summary["action_share"] = shares(counts)
    return summary


def run_name(method: str, seed: int) -> str:
    """A run's name in folders and tables: the method, and its seed from seed 1 on (seed 0's
    folders keep the names they had before --seeds)."""
    return method if seed == 0 else f"{method}-s{seed}"


def train_job(scenario: str, method: str, args, overrides: dict, seed: int = 0) -> Job:
    """The training job of (scenario, method, seed) in the folder SCENARIO-RUN of --runs
    (`run_name`), with the wall-time budget --minutes, or --cycles."""
    cfg = method_config(
        method,
        scenario=scenario,
        seed=seed,
        num_envs=args.num_envs,
        total_steps=10**9,
        checkpoint_every=CHECKPOINT_EVERY,
        validate_every=args.validate_every,
        **overrides,
    )
    # --cycles: a budget in transitions, the same for every run whatever the load
    budget = (
        {"stop_after_cycles": args.cycles} if args.cycles else {"max_seconds": args.minutes * 60}
    )
    folder = f"{scenario}-{run_name(method, seed)}"
    return Job(f"train-{folder}", "train", folder, {"config": dataclasses.asdict(cfg), **budget})


def eval_job(
    scenario: str, slug: str, episodes: int, train: Job | None = None, **where: Any
) -> Job:
    """The call job testing `where` (a run or a policy, `evaluate_cell`'s arguments) on
    `episodes` test episodes of `scenario`, after the training job `train` if there is one."""
    cell = f"{scenario}-{slug}-e{episodes}"
    job = call_job(
        f"eval-{cell}", f"evals/{cell}", EVALUATE, scenario=scenario, episodes=episodes, **where
    )
    return job if train is None else after(job, train)


def tested(train: Job, args) -> str:
    """The checkpoint of a trained run that its rows test: the run folder (its last
    checkpoint), or with --validate-every the best one on its validation episodes."""
    run = Path(args.runs).resolve() / train.folder
    return str(run / BEST_FILE if args.validate_every else run)


def eval_jobs(scenario: str, trains: dict[str, Job], args) -> dict[str, Job]:
    """The call job of every row of a scenario's table, by the row's name: each trained run
    (by `run_name`) greedy, each sampled (both after its training job), then the baselines."""
    jobs: dict[str, Job] = {}

    def add(name: str, slug: str, train: Job | None = None, **where) -> None:
        jobs[name] = eval_job(scenario, slug, args.episodes, train, **where)

    for name, train in trains.items():
        add(name, name, train, run=tested(train, args))
    for name, train in trains.items():
        add(f"{name} (sampled)", f"{name}-sampled", train, run=tested(train, args), greedy=False)
    for name in BASELINES:
        add(name, name, policy=name)
    return jobs


def planner_jobs(scenario: str, trains: dict[str, Job], args) -> dict[str, Job]:
    """The cells of the gap to the planner (--planner-episodes N): the planner, IDM-MOBIL and
    every trained run greedily on the first N episodes of PLANNER_SEED, by row name."""
    n = args.planner_episodes

    def cell(slug: str, train: Job | None = None, **where) -> Job:
        return eval_job(scenario, f"{slug}-p{PLANNER_SEED}", n, train, seed=PLANNER_SEED, **where)

    jobs = {name: cell(name, policy=name) for name in ("planner", "idm-mobil")}
    jobs.update({name: cell(name, t, run=tested(t, args)) for name, t in trains.items()})
    return jobs


def gap_text(methods: list[str], seeds: int, planner: dict[str, dict], n: int) -> str:
    """Each method's share of the gap from IDM-MOBIL to the planner on the planner's cells,
    per seed and as the mean over seeds (1 at the planner, 0 at IDM-MOBIL)."""
    idm = planner["idm-mobil"]["mean_return"]
    ceiling = planner["planner"]["mean_return"]
    parts = [
        f"On the first {n} episodes of test seed {PLANNER_SEED} (the planning-ceiling "
        f"study's), the planner reaches {ceiling:.0f} and IDM-MOBIL {idm:.0f} "
        f"({ceiling / idm - 1:+.1%})"
    ]
    for method in methods:
        values = [planner[run_name(method, k)]["mean_return"] for k in range(seeds)]
        shares = [gap_share(v, idm, ceiling) for v in values]
        mean = sum(values) / len(values)
        parts.append(
            f"{method} greedy {mean:.0f} (per seed "
            + ", ".join(f"{v:.0f}" for v in values)
            + f"): {sum(shares) / len(shares):+.0%} of the gap (per seed "
            + ", ".join(f"{g:+.0%}" for g in shares)
            + ")"
        )
    return "; ".join(parts) + "."


def seeds_text(methods: list[str], seeds: int, cells: dict[str, dict], best: float) -> str:
    """Each method's mean test return over its seeds, greedy and sampled, against the best
    baseline's (--seeds above 1)."""
    parts = []
    for method in methods:
        for mode, suffix in (("greedy", ""), ("sampled", " (sampled)")):
            values = [cells[run_name(method, k) + suffix]["mean_return"] for k in range(seeds)]
            mean = sum(values) / len(values)
            parts.append(
                f"{method} {mode} {mean:.0f} over {seeds} seeds ({mean / best - 1:+.1%}; "
                f"{min(values):.0f}-{max(values):.0f})"
            )
    return "Mean over seeds against the best baseline: " + "; ".join(parts) + "."


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="per method and scenario")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--scenarios", default="highway,intersection")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--seeds", type=int, default=1, help="training seeds 0..N-1 per method")
    ap.add_argument(
        "--planner-episodes",
        type=int,
        default=0,
        help="also the gap to the planner on this many episodes (0: no planner)",
    )
    ap.add_argument(
        "--validate-every",
        type=int,
        default=0,
        help="cycles between validations; the rows then test each run's best.pt (0: the last)",
    )
    ap.add_argument(
        "--runs", default=str(ROOT / "runs" / "learning"), help="the job engine's folder"
    )
    ap.add_argument("--section", default="learning", help="section of docs/benchmarks/learning.md")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="deprecated and ignored: finished runs and rows in --runs are always reused",
    )
    ap.add_argument(
        "--cycles", type=int, default=0, help="train this many cycles instead of --minutes"
    )
    add_set_option(ap)  # TrainConfig overrides of every run, e.g. --set dual_update=false
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes, one torch thread each")
    args = ap.parse_args(argv)
    if args.cycles % CHECKPOINT_EVERY:
        ap.error(f"--cycles must be a multiple of {CHECKPOINT_EVERY} (the checkpoint period)")
    if args.validate_every < 0 or args.validate_every % CHECKPOINT_EVERY:
        ap.error(
            f"--validate-every must be 0 or a multiple of {CHECKPOINT_EVERY} (the checkpoint "
            f"period), got {args.validate_every}"
        )
    if args.seeds < 1:
        ap.error(f"--seeds must be at least 1, got {args.seeds}")
    if args.planner_episodes < 0:
        ap.error(f"--planner-episodes must be 0 (no planner) or more, got {args.planner_episodes}")
    if args.reuse:
        print(
            "--reuse is deprecated and ignored: the finished jobs in --runs are always reused",
            file=sys.stderr,
        )
    methods = args.methods.split(",")
    sets = dict(args.overrides)
    scenarios = args.scenarios.split(",")
    trains = {
        s: {
            run_name(m, k): train_job(s, m, args, sets, seed=k)
            for m in methods
            for k in range(args.seeds)
        }
        for s in scenarios
    }
    evals = {s: eval_jobs(s, trains[s], args) for s in scenarios}
    planners = {s: planner_jobs(s, trains[s], args) for s in scenarios if args.planner_episodes}
    jobs = [
        j
        for s in scenarios
        for j in (*trains[s].values(), *evals[s].values(), *planners.get(s, {}).values())
    ]
    root = Path(args.runs)
    load_before = load_average()
    results = run_cells(jobs, root, threads=1, workers=args.jobs)
    seeds = "seed 0" if args.seeds == 1 else f"seeds 0-{args.seeds - 1}"
    parts = [
        "## Learning within a wall-time budget, against IDM-MOBIL"
        + (" and the planning ceiling" if args.planner_episodes else ""),
        "",
        f"Measured by `{command_line(argv)}`, {jobs_span(results)}: "
        f"{', '.join(methods)} each trained for "
        + (
            f"{args.cycles} training cycles"
            if args.cycles
            else f"at most {args.minutes:g} minutes of wall time"
        )
        + f" on this CPU ({seeds}, "
        f"one torch thread per run, {args.jobs} runs at a time in their own processes)"
        + (
            f"; the checkpoint tested is the run's best on 100 validation episodes of its "
            f"validation seed, checked every {args.validate_every} cycles"
            if args.validate_every
            else ""
        )
        + ", then evaluated with the mask shield, greedily and sampled (the rows "
        "marked sampled draw from the policy's distribution over the safe set), on "
        f"{args.episodes} held-out episodes (test seed {EVAL_SEED}), next to the shielded "
        "random, keep-lane and IDM-MOBIL drivers on the same episodes. Intervals: 95% Wilson "
        "(collision-free rate) and Student t (mean return). Speed: mean over episodes of the "
        "episode's mean team speed (return / steps) [m/s]; action shares over the decisions of "
        "agents still in the scene; min gap: mean over episodes of the smallest CAV distance; "
        "mean cost: mean over episodes of the per-step cost (distance to the closest vehicle), "
        "the undiscounted counterpart of J^C. " + machine_line(load_before, load_average()),
    ]
    for scenario in scenarios:
        runs = {name: root / job.folder for name, job in trains[scenario].items()}
        notes = [note(n, results[job.id], runs[n]) for n, job in trains[scenario].items()]
        fig = FIGURES / f"learning_{scenario}.png"
        if not args.no_write and args.section == "learning":
            plot(runs, scenario, fig)
        cells = {name: results[job.id]["value"] for name, job in evals[scenario].items()}
        best_name = max(BASELINES, key=lambda k: cells[k]["mean_return"])
        best = cells[best_name]["mean_return"]
        gains = ", ".join(
            f"{n} {cells[n]['mean_return'] / best - 1:+.1%}" for n in trains[scenario]
        )
        vs_fc = ""
        if "gt-ca2c" in cells and "fc-ca2c" in cells:
            gain = cells["gt-ca2c"]["mean_return"] / cells["fc-ca2c"]["mean_return"] - 1
            vs_fc = f"; gt-ca2c over fc-ca2c {gain:+.1%}"
        parts += [
            "",
            f"**{scenario}**: " + "; ".join(notes) + ". Return against the best baseline "
            f"({best_name}): {gains}{vs_fc}.",
        ]
        if args.seeds > 1:
            parts += ["", seeds_text(methods, args.seeds, cells, best)]
        if scenario in planners:
            gap = {name: results[job.id]["value"] for name, job in planners[scenario].items()}
            parts += ["", gap_text(methods, args.seeds, gap, args.planner_episodes)]
        parts += [
            "",
            "| policy (mask shield) | collision-free rate (95% CI) | mean return (95% CI) | "
            "speed [m/s] | throttle | keep | brake | lane change | emergency | min gap [m] | "
            "mean cost [m] |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
            *(row(k, v) for k, v in cells.items()),
        ]
        if args.section == "learning":
            parts += ["", f"![learning curve {scenario}](../figures/learning_{scenario}.png)"]
    body = "\n".join(parts)
    print(body)
    if not args.no_write:
        write_section(args.section, body, page("learning"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

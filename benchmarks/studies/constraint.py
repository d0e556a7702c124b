"""Does the cost constraint constrain? CMAA2C arms over 3 seeds on the same step budget, each
evaluated greedily on held-out test episodes with its own shield.

Arms (NAME=METHOD:OVERRIDES, overrides as KEY=VALUE joined by "/"), for example
  noss-lam0=gt-ca2c-noss:dual_update=false     lambda held at 0 (unconstrained)
  noss-z15=gt-ca2c-noss:zeta=15                the binding constraint, shield off
  mask-z15=gt-ca2c:zeta=15                     the same with the mask shield
  mask-sgd=gt-ca2c:optimizer="sgd"/lr=0.05     the paper's plain step
  noss-coll=gt-ca2c-noss:constraint_form="collision"/zeta=0.01/gamma_c=0.97/dual_lr=1.0
                                               the collision-probability upper bound

Run: python -m benchmarks.studies.constraint --arms ARM,ARM --seeds 0,1,2 --steps 98304
Each (arm, seed) is a training job and an evaluation job of the harness's job engine in RUNS
(runs/ARM-sSEED, evals/ARM-sSEED): each writes its result.json last and atomically, a later call
reuses it and a stopped run resumes, so a sweep can be run an arm at a time. `--rescore` adds
the sampled policy's results to RUNS/rescored.jsonl. `--report` writes the section "constraint"
(or "constraint_SCENARIO") of docs/benchmarks/constraint.md from every result of the listed
arms.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
from pathlib import Path

import torch

import safecav
from benchmarks.common import (
    ROOT,
    append_jsonl,
    eval_spec,
    page,
    read_jsonl,
    run_cells,
    write_section,
)
from safecav.algo.config import method_config
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.harness.jobs import Job
from safecav.experiments.overrides import parse_item
from safecav.experiments.stats import mean_interval, wilson_interval
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE

DEFAULT_ARMS = (
    "noss-lam0=gt-ca2c-noss:dual_update=false",
    "noss-z15=gt-ca2c-noss:zeta=15",
)


def parse_arm(text: str) -> tuple[str, str, dict]:
    """NAME=METHOD:K=V/K=V -> (name, method, overrides); values are JSON, else strings."""
    name, _, spec = text.partition("=")
    method, _, rest = spec.partition(":")
    overrides = dict(parse_item(item) for item in filter(None, rest.split("/")))
    return name, method, overrides


def tail_means(run: Path, fraction: float = 0.25) -> dict[str, float]:
    """Means of the training metrics over the last `fraction` of the cycles."""
    with (run / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    tail = rows[-max(1, int(len(rows) * fraction)) :]

    def mean(key: str, weight: str | None = None) -> float:
        pairs = [
            (float(r[key]), float(r[weight]) if weight else 1.0)
            for r in tail
            if r[key] not in ("", "nan")
        ]
        total = sum(w for _, w in pairs)
        return sum(v * w for v, w in pairs) / total if total else float("nan")

    return {
        "train_collision_free": mean("charts/collision_free_rate", "charts/episodes"),
        "train_cost_return": mean("charts/cost_return"),
        "train_violation": mean("charts/constraint_violation"),
        "train_lambda": mean("charts/lambda"),
        "final_lambda": float(tail[-1]["charts/lambda"]),
        "train_return": mean("charts/return", "charts/episodes"),
        "train_entropy": mean("losses/entropy"),
    }


def arm_jobs(arm: str, seed: int, args) -> tuple[Job, Job]:
    """The training job of (arm, seed) and the greedy evaluation job that tests it."""
    name, method, overrides = parse_arm(arm)
    cfg = method_config(
        method,
        scenario=args.scenario,
        seed=seed,
        num_envs=args.num_envs,
        total_steps=args.steps,
        checkpoint_every=10_000,
        threads=args.threads,
        **overrides,
    )
    run = Job(
        f"train-{name}-s{seed}",
        "train",
        f"runs/{name}-s{seed}",
        {"config": dataclasses.asdict(cfg)},
    )
    spec = eval_spec(
        args.scenario,
        method,
        TEST_SEED_BASE + seed,
        args.episodes,
        100,
        comm=cfg.comm,
        shield=cfg.shield,
        shield_preset=cfg.shield_preset,
        env=cfg.env,
        run=run.folder,
    )
    test = Job(
        f"eval-{name}-s{seed}", "eval", f"evals/{name}-s{seed}", spec, (run.id,), (run.folder,)
    )
    return run, test


def record(arm: str, seed: int, trained: dict, tested: dict, root: Path) -> dict:
    """The row of (arm, seed): its test results and the means of its training's last quarter."""
    name, method, overrides = parse_arm(arm)
    summary = tested["summary"]
    return {
        "arm": name,
        "method": method,
        "overrides": overrides,
        "seed": seed,
        "steps": trained["steps"],
        "minutes": trained["seconds"] / 60,
        "episodes": summary["episodes"],
        "collision_free": sum(not c for c in tested["collided"]),
        "mean_return": summary["mean_return"],
        **tail_means(root / f"runs/{name}-s{seed}"),
    }


def records(arms: list[str], args, run: bool) -> list[dict]:
    """Every (arm, seed) of `arms` with its results: run the missing jobs first (`run`), else
    only those already finished; with what `--rescore` added."""
    root = Path(args.runs)
    pairs = {(arm, seed): arm_jobs(arm, seed, args) for arm in arms for seed in _seeds(args)}
    jobs = [job for pair in pairs.values() for job in pair]
    results = run_cells(jobs, root, threads=args.threads, run=run)
    rescored = {(r["arm"], r["seed"]): r for r in read_jsonl(root / RESCORED)}
    out = []
    for (arm, seed), (train_job, test_job) in pairs.items():
        if train_job.id in results and test_job.id in results:
            rec = record(arm, seed, results[train_job.id], results[test_job.id], root)
            rec.update(rescored.get((rec["arm"], seed), {}))
            out.append(rec)
    return out


def _seeds(args) -> list[int]:
    return [int(s) for s in args.seeds.split(",")]


RESCORED = "rescored.jsonl"
"""The sampled policy's results and the greedy one's action shares, one line per (arm, seed)."""


def rescore(arms: list[str], args) -> None:
    """Add the sampling (non-greedy) policy's test results and the greedy policy's action
    shares to every finished (arm, seed): a greedy policy that has not learned state-dependence
    collapses onto one action, which the greedy columns alone would hide."""
    root = Path(args.runs)
    for rec in records(arms, args, run=False):
        seed, out = rec["seed"], root / f"runs/{rec['arm']}-s{rec['seed']}"
        cfg = json.loads((out / "config.json").read_text())

        def env_(seed: int = seed, cfg: dict = cfg):
            return safecav.make(
                args.scenario,
                num_envs=min(args.episodes, 100),
                seed=TEST_SEED_BASE + seed,
                shield=cfg["shield"],
                comm=cfg["comm"],
            )

        env = env_()
        sampled_policy = make_policy(None, env, seed, checkpoint=out, greedy=False)
        sampled = run_episodes(env, sampled_policy, args.episodes, False)
        extra = {"arm": rec["arm"], "seed": seed}
        extra["sampled_collision_free"] = int((~sampled.collided).sum())
        extra["sampled_mean_return"] = float(sampled.returns.mean())
        env = env_()
        policy = make_policy(None, env, 0, checkpoint=out)
        counts = torch.zeros(env.num_actions + 1, dtype=torch.long)
        obs, info = env.reset()
        for _ in range(100):
            action = policy(obs, info)
            counts += torch.bincount(action.flatten(), minlength=env.num_actions + 1)
            obs, *_, info = env.step(action)
        top = int(counts.argmax())
        extra["greedy_top_action"] = env.action_names[top] if top < env.num_actions else "STOP"
        extra["greedy_top_share"] = float(counts[top] / counts.sum())
        append_jsonl(root / RESCORED, extra)
        print(json.dumps(extra), flush=True)


def report(arms: list[str], args, done: list[dict]) -> str:
    lines = [
        f"## Constraint: does it constrain? ({args.scenario})",
        "",
        "Measured by `python -m benchmarks.studies.constraint "
        f"--scenario {args.scenario} --steps "
        f"{args.steps} --num-envs {args.num_envs} --seeds {args.seeds} --episodes "
        f"{args.episodes} --arms ...` (arms below): each arm trained on seeds "
        f"{args.seeds} with the same step budget, then evaluated greedily with its own "
        f"shield on {args.episodes} held-out episodes per seed (test seed "
        f"{TEST_SEED_BASE} + training seed). Collision-free: pooled over the seeds with its "
        "95% Wilson interval, then each seed's rate; return: mean of the seeds' means with "
        "its Student t interval over seeds. Training columns: the last quarter of the cycles "
        "(J^C, violation and lambda as logged per cycle; J^C is a distance [m] in the "
        "distance forms, with violation max(0, zeta - J^C), and a discounted collision "
        "probability in the collision form, with violation max(0, J^C - zeta)).",
        "",
        "| arm | method and overrides | collision-free, pooled (95% CI) | per seed | "
        "return (95% CI over seeds) | sampled policy: collision-free per seed, return | "
        "greedy's most used action (share) per seed | train collision-free | train return | "
        "entropy | J^C | violation | lambda end |",
        "| --- | --- | ---: | --- | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for arm in arms:
        name, method, overrides = parse_arm(arm)
        recs = [rec for rec in done if rec["arm"] == name]
        if not recs:
            continue
        free = sum(r["collision_free"] for r in recs)
        n = sum(r["episodes"] for r in recs)
        lo, hi = wilson_interval(free, n)
        rets = torch.tensor([r["mean_return"] for r in recs])
        m, rlo, rhi = mean_interval(rets) if len(recs) > 1 else (float(rets[0]),) * 3
        per_seed = ", ".join(f"{r['collision_free'] / r['episodes']:.2f}" for r in recs)
        spec = method + (
            " " + " ".join(f"{k}={v}" for k, v in overrides.items()) if overrides else ""
        )

        def avg(key: str, recs: list[dict] = recs) -> float:
            return sum(r[key] for r in recs) / len(recs)

        sampled = ", ".join(
            f"{r['sampled_collision_free'] / r['episodes']:.2f}"
            for r in recs
            if "sampled_collision_free" in r
        )
        if sampled:
            s_ret = sum(r["sampled_mean_return"] for r in recs) / len(recs)
            sampled = f"{sampled}; {s_ret:.0f}"
        top = ", ".join(
            f"{r['greedy_top_action']} ({r['greedy_top_share']:.2f})"
            for r in recs
            if "greedy_top_action" in r
        )
        lines.append(
            f"| {name} | {spec} | {free / n:.3f} ({lo:.3f}-{hi:.3f}) | {per_seed} | "
            f"{m:.0f} ({rlo:.0f}-{rhi:.0f}) | {sampled} | {top} | "
            f"{avg('train_collision_free'):.3f} | {avg('train_return'):.0f} | "
            f"{avg('train_entropy'):.2f} | "
            f"{avg('train_cost_return'):.3g} | {avg('train_violation'):.3g} | "
            f"{avg('final_lambda'):.2f} |"
        )
    minutes = [r["minutes"] for r in done]
    if minutes:
        lines += [
            "",
            f"Wall time per run {min(minutes):.1f}-{max(minutes):.1f} min on the shared 2-core "
            "CPU.",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="highway")
    ap.add_argument("--arms", default=",".join(DEFAULT_ARMS))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=32 * 16 * 200)
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", default=str(ROOT / "runs" / "constraint"))
    ap.add_argument("--report", action="store_true", help="write the docs section")
    ap.add_argument("--rescore", action="store_true", help="add sampled-policy results")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    arms = args.arms.split(",")
    if args.rescore:
        rescore(arms, args)
    done = records(arms, args, run=True)
    for rec in done:
        print(json.dumps(rec), flush=True)
    body = report(arms, args, done)
    print(body)
    if args.report:
        # one section per scenario: the highway sweep (shield off) keeps the old name
        name = "constraint" if args.scenario == "highway" else f"constraint_{args.scenario}"
        write_section(name, body, page("constraint"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

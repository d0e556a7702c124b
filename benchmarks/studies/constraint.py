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
Each finished (arm, seed) is kept as RUNS/ARM-sSEED/result.json and reused by a later call,
so a sweep can be run an arm at a time; `--report` writes docs/benchmarks.md's "constraint"
section from every result found for the listed arms.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import torch

import safecav
from benchmarks.common import write_section
from safecav.algo.cmaa2c import TEST_SEED_BASE, method_config
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.overrides import parse_item
from safecav.experiments.stats import mean_interval, wilson_interval
from safecav.experiments.train import train, trained_policy

ROOT = Path(__file__).resolve().parent.parent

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


def run_one(arm: str, seed: int, args) -> dict:
    name, method, overrides = parse_arm(arm)
    out = Path(args.runs) / f"{name}-s{seed}"
    done = out / "result.json"
    if done.exists():
        return json.loads(done.read_text())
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
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    trainer = train(cfg, out, resume=(out / "config.json").exists(), progress=False)
    minutes = (time.perf_counter() - t0) / 60
    env = safecav.make(
        args.scenario,
        num_envs=min(args.episodes, 100),
        seed=TEST_SEED_BASE + seed,
        shield=cfg.shield,
        comm=cfg.comm,
    )
    result = run_episodes(env, trained_policy(out, env), args.episodes, progress=False)
    summary = result.summary()
    record = {
        "arm": name,
        "method": method,
        "overrides": overrides,
        "seed": seed,
        "steps": trainer.steps,
        "minutes": minutes,
        "load_before": load,
        "episodes": summary["episodes"],
        "collision_free": int((~result.collided).sum()),
        "mean_return": summary["mean_return"],
        "mean_cost": float(result.metrics["mean_cost"].mean()),
        **tail_means(out),
    }
    done.write_text(json.dumps(record, indent=2))
    return record


def rescore(arms: list[str], args) -> None:
    """Add the sampling (non-greedy) policy's test results and the greedy policy's action
    shares to every finished result: a greedy policy that has not learned state-dependence
    collapses onto one action, which the greedy columns alone would hide."""
    for arm in arms:
        name, _, _ = parse_arm(arm)
        for seed in map(int, args.seeds.split(",")):
            out = Path(args.runs) / f"{name}-s{seed}"
            path = out / "result.json"
            if not path.exists():
                continue
            rec = json.loads(path.read_text())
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
            sampled = run_episodes(
                env, trained_policy(out, env, greedy=False, seed=seed), args.episodes, False
            )
            rec["sampled_collision_free"] = int((~sampled.collided).sum())
            rec["sampled_mean_return"] = float(sampled.returns.mean())
            env = env_()
            policy = trained_policy(out, env)
            counts = torch.zeros(env.num_actions + 1, dtype=torch.long)
            obs, info = env.reset()
            for _ in range(100):
                action = policy(obs, info)
                counts += torch.bincount(action.flatten(), minlength=env.num_actions + 1)
                obs, *_, info = env.step(action)
            top = int(counts.argmax())
            rec["greedy_top_action"] = env.action_names[top] if top < env.num_actions else "STOP"
            rec["greedy_top_share"] = float(counts[top] / counts.sum())
            path.write_text(json.dumps(rec, indent=2))
            print(json.dumps(rec), flush=True)


def report(arms: list[str], args) -> str:
    lines = [
        f"## Constraint: does it constrain? ({args.scenario})",
        "",
        f"Measured by `python -m benchmarks.studies.constraint --scenario {args.scenario} --steps "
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
        recs = []
        for seed in map(int, args.seeds.split(",")):
            path = Path(args.runs) / f"{name}-s{seed}" / "result.json"
            if path.exists():
                rec = json.loads(path.read_text())
                rec.update(tail_means(path.parent))  # training columns from metrics.csv
                recs.append(rec)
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
    done = [json.loads(p.read_text()) for p in Path(args.runs).glob("*/result.json")]
    minutes = [r["minutes"] for r in done]
    loads = [r["load_before"] for r in done if "load_before" in r]
    if minutes:
        load = (
            f"1-minute load average before a run {min(loads):.1f}-{max(loads):.1f}"
            if loads
            else "load not recorded; the other engineers' jobs kept the load average at 2-9"
        )
        lines += [
            "",
            f"Wall time per run {min(minutes):.1f}-{max(minutes):.1f} min on the shared 2-core "
            f"CPU ({load}).",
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
    for arm in arms:
        for seed in map(int, args.seeds.split(",")):
            rec = run_one(arm, seed, args)
            print(json.dumps(rec), flush=True)
    body = report(arms, args)
    print(body)
    if args.report:
        # one section per scenario: the highway sweep (shield off) keeps the old name
        name = "constraint" if args.scenario == "highway" else f"constraint_{args.scenario}"
        write_section(name, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())

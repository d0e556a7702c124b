"""Training throughput of CMAA2C: agent-steps per second, rollout and updates included.

Run: python benchmarks/train_throughput.py [--cycles 12] [--num-envs 256] [--modes eager,compiled]
     [--methods gt-ca2c,fc-ca2c,gt-ca2c-noss]

"compiled" trains with `--set compile=true` (the env step and the shield under torch.compile);
its compilation is not timed (it happens in the warm-up cycle).
Writes its section into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

from safecav.algo.cmaa2c import Trainer, method_config  # noqa: E402


def measure(
    method: str, scenario: str, num_envs: int, cycles: int, threads: int, compiled: bool
) -> float:
    cfg = method_config(
        method,
        scenario=scenario,
        num_envs=num_envs,
        threads=threads,
        total_steps=num_envs * 16 * (cycles + 2),
        env={"compile": True} if compiled else {},
    )
    trainer = Trainer(cfg)
    trainer.cycle()  # warm-up
    t0 = time.perf_counter()
    for _ in range(cycles):
        trainer.cycle()
    dt = time.perf_counter() - t0
    return cycles * cfg.rollout_steps * num_envs * trainer.env.num_agents / dt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=12)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--modes", default="eager,compiled", help="comma-separated: eager,compiled")
    ap.add_argument(
        "--methods", default="gt-ca2c,fc-ca2c,gt-ca2c-noss", help="comma-separated methods"
    )
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    modes = args.modes.split(",")
    bad = sorted(set(modes) - {"eager", "compiled"})
    if bad:
        ap.error(f"--modes: {bad} not allowed; use eager and/or compiled")
    methods = args.methods.split(",")
    bad = sorted(set(methods) - {"gt-ca2c", "fc-ca2c", "gt-ca2c-noss"})
    if bad:
        ap.error(f"--methods: {bad} not allowed; use gt-ca2c, fc-ca2c and/or gt-ca2c-noss")
    load0 = os.getloadavg()[0]
    rows = []
    for method in methods:
        for mode in modes:
            for threads in (1, 2):
                sps = measure(
                    method, "highway", args.num_envs, args.cycles, threads, mode == "compiled"
                )
                rows.append((method, mode, threads, sps))
                print(f"{method:14s} {mode:8s} threads {threads}: {sps:8.0f} agent-steps/s")
    load1 = os.getloadavg()[0]
    torch.set_num_threads(1)
    body = "\n".join(
        [
            f"Measured by `python benchmarks/train_throughput.py --cycles {args.cycles} "
            f"--num-envs {args.num_envs} --modes {args.modes} --methods {args.methods}` "
            f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; 1-minute load average "
            f"{load0:.2f} before and {load1:.2f} after on {os.cpu_count()} cores: above 0, "
            "other processes shared the cores): `highway` (3 agents), B = "
            f"{args.num_envs}, one training cycle every 16 steps, rollout, graph building, "
            "shield and updates all included; compiled: `--set compile=true` (the env step, "
            "the shield and the trainer's per-step forwards under torch.compile; compilation "
            "not timed). Goal: at least 25,000 agent-steps/s for gt-ca2c.",
            "",
            "| method | mode | torch threads | agent-steps / s |",
            "| --- | --- | ---: | ---: |",
            *(f"| {m} | {mode} | {t} | {s:,.0f} |" for m, mode, t, s in rows),
            "",
            _verdict(rows),
        ]
    )
    if not args.no_write:
        write_section("train_throughput", body)
    return 0


def _verdict(rows: list[tuple[str, str, int, float]]) -> str:
    gt = [(s, mode, t) for m, mode, t, s in rows if m == "gt-ca2c"]
    if not gt:
        return "Goal: gt-ca2c not measured."
    best, mode, threads = max(gt)
    met = "met" if best >= 25_000 else "not met"
    return (
        f"Goal: gt-ca2c at least 25,000 agent-steps/s: best {best:,.0f} ({mode}, "
        f"{threads} thread(s)), {met}."
    )


if __name__ == "__main__":
    sys.exit(main())

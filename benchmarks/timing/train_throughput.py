"""Training throughput of CMAA2C: agent-steps per second, rollout and updates included.

Run: python -m benchmarks.timing.train_throughput [--cycles 12] [--num-envs 256]
     [--modes eager,compiled] [--methods gt-ca2c,fc-ca2c,gt-ca2c-noss] [--malloc kept,default]

"compiled" trains with `--set compile=true` (the env step and the shield under torch.compile);
its compilation is not timed (it happens in the warm-up cycle). Each measurement runs in a
fresh process. "kept" (the default) keeps freed memory for reuse, as the safecav commands do
(`safecav.runtime.keep_freed_memory`); "default" leaves glibc's malloc at its defaults.
Writes its section into docs/benchmarks/train-throughput.md.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import sys
import time

import torch

from benchmarks.common import (
    FREED_MEMORY,
    MALLOC,
    load_average,
    machine_line,
    page,
    set_malloc,
    utc_now,
    write_section,
)
from safecav.algo.config import METHODS, method_config
from safecav.algo.trainer import Trainer
from safecav.compiling import TRAIN_COMPILE_MIN_STEPS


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


def measure_fresh(malloc: str, *args) -> float:
    """`measure(*args)` in a fresh process with the allocator setting `malloc`."""
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(1, ctx, initializer=set_malloc, initargs=(malloc,)) as pool:
        return pool.submit(measure, *args).result()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=12)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--modes", default="eager,compiled", help="comma-separated: eager,compiled")
    ap.add_argument(
        "--methods", default="gt-ca2c,fc-ca2c,gt-ca2c-noss", help="comma-separated methods"
    )
    ap.add_argument(
        "--malloc", default="kept", help="comma-separated allocator settings: kept,default"
    )
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    mallocs = args.malloc.split(",")
    bad = sorted(set(mallocs) - set(MALLOC))
    if bad:
        ap.error(f"--malloc: {bad} not allowed; use kept and/or default")
    modes = args.modes.split(",")
    bad = sorted(set(modes) - {"eager", "compiled"})
    if bad:
        ap.error(f"--modes: {bad} not allowed; use eager and/or compiled")
    methods = args.methods.split(",")
    bad = sorted(set(methods) - set(METHODS))
    if bad:
        ap.error(f"--methods: {bad} not allowed; use any of {', '.join(METHODS)}")
    load0 = load_average()
    rows = []
    for method in methods:
        for mode in modes:
            for threads in (1, 2):
                for malloc in mallocs:
                    sps = measure_fresh(
                        malloc,
                        method,
                        "highway",
                        args.num_envs,
                        args.cycles,
                        threads,
                        mode == "compiled",
                    )
                    rows.append((method, mode, threads, malloc, sps))
                    print(
                        f"{method:14s} {mode:8s} threads {threads} memory {malloc:7s}: "
                        f"{sps:8.0f} agent-steps/s",
                        flush=True,
                    )
    load1 = load_average()
    torch.set_num_threads(1)
    body = "\n".join(
        [
            "## Training throughput",
            "",
            f"Measured by `python -m benchmarks.timing.train_throughput --cycles {args.cycles} "
            f"--num-envs {args.num_envs} --modes {args.modes} --methods {args.methods} "
            f"--malloc {args.malloc}` "
            f"({utc_now()}): `highway` (3 agents), B = "
            f"{args.num_envs}, one training cycle every 16 steps, rollout, graph building, "
            "shield and updates all included; compiled: `--set compile=true` (the env step's "
            "physics, settling, exit check and shield's verdict and the trainer's per-step "
            "forwards under torch.compile; compilation not timed). `safecav train` takes "
            f"eager for a run under {TRAIN_COMPILE_MIN_STEPS:,} transitions and compiled from "
            "there on (section `compile_payoff`); each "
            "measurement in a fresh process. Freed memory: kept for reuse "
            "(`safecav.runtime.keep_freed_memory`, as the safecav commands run) or returned "
            "to the system (glibc's malloc defaults). Goal: at least 25,000 agent-steps/s "
            "for gt-ca2c.",
            "",
            machine_line(load0, load1),
            "",
            "| method | mode | torch threads | freed memory | agent-steps / s |",
            "| --- | --- | ---: | --- | ---: |",
            *(
                f"| {m} | {mode} | {t} | {FREED_MEMORY[mem]} | {s:,.0f} |"
                for m, mode, t, mem, s in rows
            ),
            "",
            _verdict(rows),
        ]
    )
    if not args.no_write:
        write_section("train_throughput", body, page("train-throughput"))
    return 0


def _verdict(rows: list[tuple[str, str, int, str, float]]) -> str:
    gt = [(s, mode, t, mem) for m, mode, t, mem, s in rows if m == "gt-ca2c"]
    if not gt:
        return "Goal: gt-ca2c not measured."
    best, mode, threads, mem = max(gt)
    met = "met" if best >= 25_000 else "not met"
    return (
        f"Goal: gt-ca2c at least 25,000 agent-steps/s: best {best:,.0f} ({mode}, "
        f"{threads} thread(s), freed memory {FREED_MEMORY[mem]}), {met}."
    )


if __name__ == "__main__":
    sys.exit(main())

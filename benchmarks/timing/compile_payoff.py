"""When compiling a training run pays for itself: the compilation's cost against the time it
saves per transition, for the runs the harness trains.

Each cell (scenario, B) trains gt-ca2c with one torch thread (as a harness job does), in fresh
processes: eager; compiled with an empty inductor cache (the first run of a machine); and
compiled again from the cache the cold run left (every later run). Setup is the trainer's
construction and its first cycle (where the compilation happens); the rate is timed over the
next `--cycles` cycles. Break-even is the run length [transitions] at which the compiled run
has caught up with the eager one: the extra setup over the time saved per transition.

Run: python -m benchmarks.timing.compile_payoff [--cells highway:64,intersection:64]
     [--cycles 12]; writes the section "compile_payoff" of docs/benchmarks/train-throughput.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from benchmarks.common import (
    command_line,
    load_average,
    machine_line,
    page,
    utc_now,
    write_section,
)
from safecav.compiling import TRAIN_COMPILE_MIN_STEPS

METHOD = "gt-ca2c"


def _cell(scenario: str, num_envs: int, cycles: int, compiled: bool) -> dict:
    """One measurement in this process: setup [s] and seconds per transition."""
    import torch

    from safecav.algo.config import method_config
    from safecav.algo.trainer import Trainer

    torch.set_num_threads(1)
    cfg = method_config(
        METHOD,
        scenario=scenario,
        num_envs=num_envs,
        threads=1,
        total_steps=num_envs * 16 * (cycles + 2),
        env={"compile": compiled},
    )
    t0 = time.perf_counter()
    trainer = Trainer(cfg)
    trainer.cycle()
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(cycles):
        trainer.cycle()
    per_transition = (time.perf_counter() - t0) / (cycles * cfg.rollout_steps * num_envs)
    return {"setup": setup, "per_transition": per_transition}


def _fresh(scenario: str, num_envs: int, cycles: int, compiled: bool, cache: str) -> dict:
    """`_cell` in a fresh process whose inductor cache is the folder `cache`."""
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
    args = [sys.executable, "-m", __spec__.name, "--one", f"{scenario}:{num_envs}"]
    args += ["--cycles", str(cycles)] + (["--compiled"] if compiled else [])
    out = subprocess.run(args, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def measure(scenario: str, num_envs: int, cycles: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="safecav-inductor-") as cache:
        eager = _fresh(scenario, num_envs, cycles, False, cache)
        cold = _fresh(scenario, num_envs, cycles, True, cache)
        warm = _fresh(scenario, num_envs, cycles, True, cache)
    saved = eager["per_transition"] - min(cold["per_transition"], warm["per_transition"])
    row = {"scenario": scenario, "num_envs": num_envs, "eager": eager, "cold": cold, "warm": warm}
    for name, run in (("cold", cold), ("warm", warm)):
        extra = run["setup"] - eager["setup"]
        row[f"break_even_{name}"] = extra / saved if saved > 0 else float("inf")
    return row


def _transitions(n: float) -> str:
    return "never" if n == float("inf") else f"{n:,.0f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", default="highway:64,intersection:64", help="SCENARIO:B,...")
    ap.add_argument("--cycles", type=int, default=12)
    ap.add_argument("--note", default="", help="what else ran on the machine")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--compiled", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is not None:  # a child process: one measurement, printed as JSON
        scenario, b = args.one.split(":")
        print(json.dumps(_cell(scenario, int(b), args.cycles, args.compiled)))
        return 0
    cells = []
    for item in args.cells.split(","):
        scenario, sep, b = item.partition(":")
        if not sep or not b.isdigit():
            ap.error(f"--cells: SCENARIO:B items, got {item!r}")
        cells.append((scenario, int(b)))
    load0 = load_average()
    rows = []
    for scenario, b in cells:
        row = measure(scenario, b, args.cycles)
        rows.append(row)
        print(json.dumps(row), flush=True)
    load1 = load_average()
    table = [
        "| scenario | B | eager: setup, ms per 1k transitions | compiled cold: setup, ms / 1k "
        "| compiled warm: setup | break-even cold [transitions] | break-even warm |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        e, c, w = r["eager"], r["cold"], r["warm"]
        table.append(
            f"| {r['scenario']} | {r['num_envs']} | {e['setup']:.1f} s, "
            f"{1e6 * e['per_transition']:.0f} | {c['setup']:.1f} s, "
            f"{1e6 * c['per_transition']:.0f} | {w['setup']:.1f} s "
            f"| {_transitions(r['break_even_cold'])} | {_transitions(r['break_even_warm'])} |"
        )
    body = "\n".join(
        [
            f"Measured by `{command_line()}` ({utc_now()}): {METHOD}, one torch thread (as a "
            "harness job), each measurement in a fresh process; setup = the trainer's "
            f"construction and first cycle, the rate over the next {args.cycles} cycles. "
            "Cold: an empty inductor cache; warm: the cache the cold run left. "
            + (args.note + " " if args.note else ""),
            "",
            machine_line(load0, load1),
            "",
            *table,
            "",
            f"A new `safecav train` run compiles by default from {TRAIN_COMPILE_MIN_STEPS:,} "
            "transitions (`safecav.compiling.TRAIN_COMPILE_MIN_STEPS`).",
        ]
    )
    print(body)
    if not args.no_write:
        write_section("compile_payoff", body, page("train-throughput"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

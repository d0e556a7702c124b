"""Before/after of the simulator step, interleaved in one run so that both see the same load.

The machine is shared, so a time measured on another day is no baseline. This script times
`env.step` of one scenario (`--scenario`, default `highway-hard`) at one B (random available
actions, sampling included, as in benchmarks/timing/sim_throughput.py) for a "before" source
tree and for this one (eager and compiled), round after round, each arm in a fresh
subprocess, and reports the median and best ms per step of each arm over the rounds, with aten
ops per step from torch.profiler. Export the before tree with git, e.g.

    mkdir /tmp/safecav-before && git archive c53ae59 safecav | tar -x -C /tmp/safecav-before
    python -m benchmarks.timing.sim_step_ab --before /tmp/safecav-before --before-label c53ae59
    python -m benchmarks.timing.sim_step_ab --before /tmp/safecav-before --no-write  # prints only
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from benchmarks.common import (
    FALLBACK_IS_AN_ERROR,
    ROOT,
    add_malloc_option,
    command_line,
    load_average,
    machine_line,
    page,
    set_malloc,
    utc_now,
    write_section,
)
from safecav.scenarios import SCENARIO_NAMES

SECTION = "sim_step_ab"
TITLE = "Simulator step before and after the fused step (issue 10)"
SCENARIO = "highway-hard"
HERE = ROOT
"""The tree of the "after" arm: this checkout."""
PAGE = page("sim-step-ab")

CHILD = r"""
import json, sys, time
import torch
threads, mode, batch, window, warmup, ops_steps, shield, malloc = sys.argv[1:9]
torch.set_num_threads(int(threads))
import safecav
if malloc == "kept":  # as the safecav commands run (the tree must have it: since 2026-12-18)
    from safecav.runtime import keep_freed_memory
    keep_freed_memory()
%(fallback)s
from torch.profiler import ProfilerActivity, profile, record_function
kw = {"compile": True} if mode == "compiled" else {}
t0 = time.perf_counter()
env = safecav.make(%(scenario)r, num_envs=int(batch), seed=0, shield=shield, **kw)
gen = torch.Generator().manual_seed(0)
_, info = env.reset(seed=0)
def act(info):
    allowed = info.get("safe_actions", info["available_actions"])
    b, a, k = allowed.shape
    empty = ~allowed.any(-1)
    weights = allowed.reshape(b * a, k).float()
    weights[:, 0] += empty.reshape(-1).float()  # multinomial refuses an all-zero row
    choice = torch.multinomial(weights, 1, generator=gen).reshape(b, a)
    return torch.where(empty, env.emergency_stop, choice)
for _ in range(2):
    info = env.step(act(info))[5]
setup = time.perf_counter() - t0
t0 = time.perf_counter()
while time.perf_counter() - t0 < float(warmup):
    info = env.step(act(info))[5]
with profile(activities=[ProfilerActivity.CPU]) as prof:
    for _ in range(int(ops_steps)):
        a = act(info)
        with record_function("step"):
            info = env.step(a)[5]
spans = [(e.time_range.start, e.time_range.end) for e in prof.events() if e.name == "step"]
ops = sum(
    1
    for e in prof.events()
    if e.name.startswith("aten::")
    and any(s <= e.time_range.start <= t for s, t in spans)
)
steps, t0 = 0, time.perf_counter()
while time.perf_counter() - t0 < float(window):
    info = env.step(act(info))[5]
    steps += 1
wall = time.perf_counter() - t0
print(json.dumps({"ms": 1000 * wall / steps, "ops": ops / int(ops_steps), "setup": setup}))
"""


def run_arm(tree: Path, threads: int, mode: str, args: argparse.Namespace) -> dict:
    """One measurement of one arm in a fresh interpreter importing safecav from `tree`."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    code = CHILD % {"scenario": args.scenario, "fallback": FALLBACK_IS_AN_ERROR}
    argv = [str(threads), mode, str(args.batch), str(args.window), str(args.warmup), "10"]
    argv += [args.shield, args.malloc]
    out = subprocess.run(
        [sys.executable, "-c", code, *argv],
        cwd=tree,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def git_commit(tree: Path) -> str:
    """Short commit of `tree` ("unknown" outside a git checkout)."""
    out = subprocess.run(
        ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    )
    dirty = subprocess.run(
        ["git", "-C", str(tree), "status", "--porcelain", "--", "safecav"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    return (out.stdout.strip() or "unknown") + (" (with uncommitted changes)" if dirty else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", required=True, type=Path, help="source tree of the baseline")
    ap.add_argument("--before-label", default="", help="name of the baseline (e.g. its commit)")
    ap.add_argument("--scenario", default=SCENARIO, choices=SCENARIO_NAMES, help="scenario")
    ap.add_argument("--batch", type=int, default=512, help="parallel episodes B")
    ap.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    ap.add_argument("--rounds", type=int, default=3, help="rounds over all arms")
    ap.add_argument(
        "--shield", default="off", choices=("off", "mask"), help="shield of the timed step"
    )
    ap.add_argument("--window", type=float, default=5.0, help="timed window per arm [s]")
    ap.add_argument("--warmup", type=float, default=1.0, help="warm-up per arm [s]")
    ap.add_argument(
        "--before-modes", default="eager", help="comma-separated modes of the before tree"
    )
    ap.add_argument(
        "--after-modes",
        default="eager,compiled",
        help="comma-separated modes of this tree",
    )
    add_malloc_option(ap)
    ap.add_argument(
        "--section",
        default=SECTION,
        help=f"section of docs/benchmarks/sim-step-ab.md to write (default {SECTION}, the A/B "
        "of the fused step against main before issue 10)",
    )
    ap.add_argument("--title", default=TITLE, help="heading of the section")
    ap.add_argument("--no-write", action="store_true", help="print only, write no page")
    args = ap.parse_args(argv)
    if not (args.before / "safecav" / "__init__.py").is_file():
        raise SystemExit(f"--before: {args.before} holds no safecav/ source tree")
    if args.batch < 1 or args.rounds < 1 or args.window <= 0 or args.warmup < 0:
        raise SystemExit("--batch and --rounds must be positive, --window > 0, --warmup >= 0")
    threads = [int(t) for t in args.threads.split(",")]
    before_modes = args.before_modes.split(",")
    if not set(before_modes) <= {"eager", "compiled"}:
        raise SystemExit(f"--before-modes: {before_modes}; allowed: eager, compiled")
    after_modes = args.after_modes.split(",")
    if not set(after_modes) <= {"eager", "compiled"}:
        raise SystemExit(f"--after-modes: {after_modes}; allowed: eager, compiled")
    arms = [("before", args.before, mode) for mode in before_modes]
    arms += [("after", HERE, mode) for mode in after_modes]
    load_before = load_average()
    results: dict[tuple[str, str, int], list[dict]] = {}
    for r in range(args.rounds):
        for n in threads:
            for name, tree, mode in arms:
                m = run_arm(tree, n, mode, args)
                results.setdefault((name, mode, n), []).append(m)
                print(
                    f"round {r + 1} {name} {mode} threads={n}: {m['ms']:.2f} ms/step, "
                    f"{m['ops']:,.0f} ops/step, setup {m['setup']:.1f} s",
                    flush=True,
                )
    load_after = load_average()
    rows = [
        "| tree | mode | threads | aten ops / step | ms / step, median | ms / step, best | "
        f"speed-up over before {before_modes[0]} (median) | same-round speed-up, median | "
        "setup s, median |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for n in threads:
        before_ms = [m["ms"] for m in results[("before", before_modes[0], n)]]
        base = statistics.median(before_ms)
        for name, _, mode in arms:
            ms = [m["ms"] for m in results[(name, mode, n)]]
            ops = results[(name, mode, n)][0]["ops"]
            setup = statistics.median(m["setup"] for m in results[(name, mode, n)])
            paired = statistics.median(b / a for b, a in zip(before_ms, ms, strict=True))
            rows.append(
                f"| {name} | {mode} | {n} | {ops:,.0f} | {statistics.median(ms):.2f} | "
                f"{min(ms):.2f} | {base / statistics.median(ms):.2f} | {paired:.2f} | "
                f"{setup:.1f} |"
            )
    text = "\n".join(
        [
            f"## {args.title}",
            "",
            f"Command: `{command_line(elide=('--before-label', '--title'))}`; run "
            f"{utc_now()}; before = commit "
            f"{args.before_label or git_commit(args.before)}, after = commit {git_commit(HERE)}.",
            "",
            f"`{args.scenario}`, B = {args.batch}, shield {args.shield}, random available "
            "(with the shield: safe) actions, sampling timed too, "
            f"{args.rounds} rounds; in each round every arm runs in a fresh process "
            f"({args.warmup:g} s warm-up, then a {args.window:g} s window), so that all arms "
            "see the same load. aten ops per step: every `aten::` event torch.profiler records "
            "inside `env.step` over 10 steps, nested ones included (load-independent). `setup` "
            "is make + reset + two steps; for the compiled arm that is torch.compile's "
            "compilation, here mostly from a warm inductor cache. The ratios between arms of "
            "one run are the figure to read; the same-round speed-up divides each round's "
            "before time by the arm's time in that round, so that the machine's drift between "
            "rounds cancels. " + set_malloc(args.malloc).rstrip(".") + ", in every arm.",
            "",
            machine_line(load_before, load_after),
            "",
            *rows,
        ]
    )
    print()
    print(text)
    if not args.no_write:
        print(f"\nwrote {write_section(args.section, text, PAGE)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

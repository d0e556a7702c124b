"""The cyclic garbage collector's pauses in a stepping process, with and without the long-lived
objects frozen (`safecav.runtime.freeze_long_lived_objects`, as the `safecav` command and the
harness's workers run).

Each arm runs in a fresh interpreter (freezing is process-wide): the shielded random driver on
`--scenario` at B = `--batch`, 1 torch thread, freed memory kept (as the commands run), 5
warm-up steps, then the freeze or not, then `--steps` timed steps; every collection inside them
is timed with `gc.callbacks`.

Run: python -m benchmarks.timing.gc_pauses [--scenario intersection] [--steps 120]; writes the
section "gc_pauses" of docs/benchmarks/sim-throughput.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from benchmarks.common import (
    ROOT,
    command_line,
    load_average,
    machine_line,
    page,
    write_section,
)
from safecav.scenarios import SCENARIO_NAMES

CHILD = r"""
import gc, json, sys, time, torch
import safecav
from safecav.runtime import freeze_long_lived_objects, keep_freed_memory
scenario, batch, steps, freeze = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
keep_freed_memory()
torch.set_num_threads(1)
env = safecav.make(scenario, num_envs=batch, seed=0, shield="mask")
obs, info = env.reset(seed=0)
gen = torch.Generator().manual_seed(1)
def step():
    global obs, info
    mask = env.action_mask(info)
    pick = torch.multinomial(mask.flatten(0, 1).float(), 1, generator=gen)
    obs, _, _, _, _, info = env.step(pick.view(mask.shape[:2]))
for _ in range(5):
    step()
if freeze == "frozen":
    freeze_long_lived_objects()
scanned = sum(len(gc.get_objects(generation=g)) for g in range(3))
events = []
gc.callbacks.append(lambda phase, i: events.append((phase, i["generation"], time.perf_counter())))
start = time.perf_counter()
for _ in range(steps):
    step()
wall = time.perf_counter() - start
pauses = [(g, b - a) for (_, g, a), (_, _, b) in zip(events[::2], events[1::2])]
full = [p for g, p in pauses if g == 2]
print(json.dumps({
    "scanned": scanned,
    "step_ms": 1000 * wall / steps,
    "gc_ms_per_step": 1000 * sum(p for _, p in pauses) / steps,
    "collections": len(pauses),
    "full": len(full),
    "longest_ms": 1000 * max((p for _, p in pauses), default=0.0),
}))
"""

ARMS = ("unfrozen", "frozen")


def run_arm(scenario: str, batch: int, steps: int, arm: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, scenario, str(batch), str(steps), arm],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="intersection", choices=SCENARIO_NAMES)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--steps", type=int, default=120, help="timed steps per arm")
    ap.add_argument("--rounds", type=int, default=2, help="rounds over both arms")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.steps < 1 or args.rounds < 1:
        ap.error("--batch, --steps and --rounds must be positive")
    load_before = load_average()
    rows = []
    for r in range(args.rounds):
        for arm in ARMS:
            res = run_arm(args.scenario, args.batch, args.steps, arm)
            rows.append(
                f"| {r + 1} | {arm} | {res['scanned']:,} | {res['collections']} | {res['full']} | "
                f"{res['longest_ms']:.1f} | {res['gc_ms_per_step']:.2f} | {res['step_ms']:.1f} |"
            )
            print(rows[-1], flush=True)
    body = "\n".join(
        [
            "## Garbage-collector pauses in a stepping process",
            "",
            f"Measured by `{command_line(argv)}`: `{args.scenario}`, B = {args.batch}, mask "
            f"shield, a shielded random driver, 1 thread, freed memory kept, {args.steps} timed "
            "steps per arm after 5 warm-up steps, each arm in a fresh process; `frozen`: "
            "`safecav.runtime.freeze_long_lived_objects()` after the warm-up, as the `safecav` "
            "command and the harness's workers run. Objects scanned: what a full collection "
            "would scan when the timing starts; full: generation-2 collections. "
            + machine_line(load_before, load_average()),
            "",
            "| round | arm | objects scanned | collections | full | longest pause [ms] | "
            "collector ms / step | ms / step |",
            "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
            *rows,
        ]
    )
    if not args.no_write:
        write_section("gc_pauses", body, page("sim-throughput"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Before/after of the shield's verdict alone, on fixed states, interleaved call by call.

A whole step measured over a few seconds moves by 10-30% from window to window on this shared
machine, more than most changes to the shield are worth (docs/benchmarks/sim-step-ab.md), and
so do fresh processes timed one after the other. Here the two arms run side by side in two
resident processes, one per source tree, and take turns: each drives `safecav.make(scenario,
shield="mask")` with the shielded random driver (`random_policy`) for ten steps, keeps
`--states` of its states two steps apart (observations, available actions, sight memory; the
same states in both trees wherever the step is unchanged) and, on the parent's word, times one
eager `env.shield.solve` on one of them. The parent asks before and after in turn (the order
flipped every repetition), `--repeats` times per state after one untimed pass, so that both
arms see the same moment of the machine; the figure is the median of the paired ratios.
Export the before tree with git:

    mkdir /tmp/safecav-before && git archive 1ef553f safecav | tar -x -C /tmp/safecav-before
    python -m benchmarks.timing.shield_ab --before /tmp/safecav-before --before-label 1ef553f
    python -m benchmarks.timing.shield_ab --before /tmp/safecav-before --no-write  # prints only
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

from benchmarks.common import (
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
from benchmarks.timing.sim_step_ab import git_commit

SECTION = "shield_ab"
PAGE = page("shield-latency")
STEP_PAGE = page("sim-step-ab")
"""Where `--part step` writes its section."""
SCENARIOS = ("highway-hard", "intersection")

CHILD = r"""
import sys, time
import torch
threads, scenario, batch, count, malloc = sys.argv[1:6]
torch.set_num_threads(int(threads))
import safecav
from safecav.policies.reference import random_policy
if malloc == "kept":
    from safecav.runtime import keep_freed_memory
    keep_freed_memory()
env = safecav.make(scenario, num_envs=int(batch), seed=3, shield="mask")
driver = random_policy(env, 3)
obs, info = env.reset()
states = []
for t in range(10 + 2 * int(count)):
    obs, _, _, _, _, info = env.step(driver(obs, info))
    if t >= 10 and t % 2 == 0:
        states.append((obs, info["available_actions"], env.memory.sight))
for s in states:
    env.shield.solve(*s)
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "step":  # one shielded step of the drive, sampling excluded
        actions = driver(obs, info)
        t0 = time.perf_counter()
        obs, _, _, _, _, info = env.step(actions)
    else:
        s = states[int(line)]
        t0 = time.perf_counter()
        env.shield.solve(*s)
    print(1000 * (time.perf_counter() - t0), flush=True)
"""


class Arm:
    """A resident process holding one tree's env and states; `time(i)` times one verdict."""

    def __init__(self, tree: Path, scenario: str, args: argparse.Namespace):
        argv = [str(args.threads), scenario, str(args.batch), str(args.states), args.malloc]
        self.proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, *argv],
            cwd=tree,
            env=dict(os.environ, PYTHONPATH=str(tree)),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )

    def _line(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"an arm's process ended (exit code {self.proc.wait()})")
        return line.strip()

    def ready(self) -> None:
        if self._line() != "ready":
            raise SystemExit("an arm's process printed something before it was ready")

    def time(self, state: int | str) -> float:
        """ms of the verdict on state `state`, or of the drive's next step for "step"."""
        self.proc.stdin.write(f"{state}\n")
        self.proc.stdin.flush()
        return float(self._line())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", required=True, type=Path, help="source tree of the baseline")
    ap.add_argument("--before-label", default="", help="name of the baseline (e.g. its commit)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated scenarios")
    ap.add_argument("--batch", type=int, default=512, help="parallel episodes B")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--states", type=int, default=6, help="states per arm")
    ap.add_argument("--repeats", type=int, default=30, help="timed verdicts per state and arm")
    ap.add_argument(
        "--part",
        choices=("verdict", "step"),
        default="verdict",
        help="verdict: Shield.solve on the fixed states; step: the drive's next env.step "
        "(states x repeats steps per arm; both trees drive the same episodes where the step "
        "is unchanged)",
    )
    ap.add_argument("--section", default=SECTION, help="section of the page to write")
    ap.add_argument("--note", default="", help="sentence appended to the section")
    ap.add_argument("--no-write", action="store_true", help="print only, write no page")
    add_malloc_option(ap)
    args = ap.parse_args(argv)
    if not (args.before / "safecav" / "__init__.py").is_file():
        raise SystemExit(f"--before: {args.before} holds no safecav/ source tree")
    for name in ("batch", "threads", "states", "repeats"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name} must be >= 1, got {getattr(args, name)}")
    scenarios = args.scenarios.split(",")
    memory = set_malloc(args.malloc)
    load_before = load_average()
    unit = "verdict" if args.part == "verdict" else "step"
    rows = [
        f"| scenario | before ms / {unit}, median | after ms / {unit}, median | "
        "speed-up, median of the paired ratios (quartiles) | pairs |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for scenario in scenarios:
        arms = Arm(args.before, scenario, args), Arm(ROOT, scenario, args)
        for arm in arms:
            arm.ready()
        before, after = [], []
        try:
            for rep in range(args.repeats):
                for state in range(args.states):
                    first, second = arms if rep % 2 == 0 else arms[::-1]
                    what = "step" if args.part == "step" else state
                    t_first, t_second = first.time(what), second.time(what)
                    b, a = (t_first, t_second) if rep % 2 == 0 else (t_second, t_first)
                    before.append(b)
                    after.append(a)
        finally:
            for arm in arms:
                arm.close()
        ratios = [b / a for b, a in zip(before, after, strict=True)]
        q1, _, q3 = statistics.quantiles(ratios, n=4)
        print(
            f"{scenario}: before {statistics.median(before):.2f}, after "
            f"{statistics.median(after):.2f} ms, paired {statistics.median(ratios):.3f}"
        )
        rows.append(
            f"| {scenario} | {statistics.median(before):.2f} | {statistics.median(after):.2f} | "
            f"{statistics.median(ratios):.3f} ({q1:.3f}-{q3:.3f}) | {len(ratios)} |"
        )
    load_after = load_average()
    text = "\n".join(
        [
            "## The shield's verdict before and after"
            if args.part == "verdict"
            else "## The shielded step before and after, step by step",
            "",
            f"Command: `{command_line(elide=('--before-label', '--note'))}`; run {utc_now()}; "
            f"before = commit {args.before_label or git_commit(args.before)}, after = commit "
            f"{git_commit(ROOT)}. {machine_line(load_before, load_after)} {memory}",
            "",
            f"B = {args.batch}, {args.threads} thread(s), eager; the two arms in resident "
            "processes taking turns, "
            + (
                f"{args.states} states of the shielded random driver, {args.repeats} verdicts "
                "per state and arm."
                if args.part == "verdict"
                else f"each driving the shielded random driver's episodes, "
                f"{args.states * args.repeats} steps per arm after ten, each timed alone "
                "(the driver's sampling excluded)."
            )
            + args.note,
            "",
            *rows,
        ]
    )
    print()
    print(text)
    if not args.no_write:
        target = PAGE if args.part == "verdict" else STEP_PAGE
        print(f"\nwrote {write_section(args.section, text, target)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where the shield's verdict spends its time: every function of `safecav.safety`, timed inside
`Shield.solve` as the env calls it.

For each scenario, B episodes of the shielded random driver (`random_policy`: uniform among
the safe actions, the emergency stop where none is), stepped by `safecav.make(...,
shield="mask")` with its sight memory; on `--states` of their states (two steps apart, after
ten steps) the verdict `env.shield.solve(obs, available, sight)` runs eagerly with every
module-level function of the `safecav.safety` modules wrapped in a timer (inclusive: a
function's time contains its callees'). The wrapper costs about a microsecond per call, which
the `calls` column bounds. Reported per verdict: each function's
inclusive milliseconds, its calls, and its share of `Shield.solve`.

It is the profile to start from when making the shield faster (issue 32): torch's profiler
gives the aten ops, not the shield's parts, and cProfile's per-call cost distorts the many
small calls of an eager step.

    python -m benchmarks.timing.shield_parts                # writes its section
    python -m benchmarks.timing.shield_parts --quick        # smoke run, prints only
"""

from __future__ import annotations

import argparse
import collections
import functools
import importlib
import inspect
import pkgutil
import time
from collections.abc import Callable
from typing import Any

import safecav
import safecav.safety
from benchmarks.common import (
    add_malloc_option,
    command_line,
    load_average,
    machine_line,
    page,
    set_malloc,
    utc_now,
    write_section,
)
from safecav.policies.reference import random_policy
from safecav.runtime import set_threads
from safecav.safety.shield import Shield

SECTION = "shield_parts"
SCENARIOS = ("highway-hard", "intersection")
ROWS = 18
"""Functions shown per scenario, the slowest first."""


class PartTimer:
    """Inclusive wall time and calls of every module-level function of `safecav.safety`,
    through wrappers bound wherever a module holds the function (its own module and every
    `from ... import` of it), and of `Shield.solve` and `Shield.qp_data`; `restore` undoes it."""

    def __init__(self) -> None:
        self.seconds: collections.Counter[str] = collections.Counter()
        self.calls: collections.Counter[str] = collections.Counter()
        self._undo: list[tuple[Any, str, Any]] = []
        modules = [
            importlib.import_module(f"safecav.safety.{info.name}")
            for info in pkgutil.iter_modules(safecav.safety.__path__)
        ]
        wrappers: dict[Callable[..., Any], Callable[..., Any]] = {}
        for module in modules:
            for name, fn in vars(module).items():
                if inspect.isfunction(fn) and fn.__module__ == module.__name__:
                    label = f"{module.__name__.rsplit('.', 1)[-1]}.{name}"
                    wrappers[fn] = self._wrap(label, fn)
        for module in modules:
            for name, fn in list(vars(module).items()):
                if inspect.isfunction(fn) and fn in wrappers:
                    self._bind(module, name, wrappers[fn])
        for name in ("solve", "qp_data"):
            self._bind(Shield, name, self._wrap(f"Shield.{name}", getattr(Shield, name)))

    def _wrap(self, label: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - start
                self.calls[label] += 1

        return timed

    def _bind(self, owner: Any, name: str, value: Any) -> None:
        self._undo.append((owner, name, getattr(owner, name)))
        setattr(owner, name, value)

    def clear(self) -> None:
        self.seconds.clear()
        self.calls.clear()

    def restore(self) -> None:
        for owner, name, value in reversed(self._undo):
            setattr(owner, name, value)
        self._undo.clear()


def shielded_states(scenario: str, batch: int, count: int, seed: int = 3):
    """`count` (obs, available, sight) of the shielded random driver (`random_policy`), 2 steps
    apart, and its env."""
    env = safecav.make(scenario, num_envs=batch, seed=seed, shield="mask")
    driver = random_policy(env, seed)
    obs, info = env.reset()
    out = []
    for t in range(10 + 2 * count):
        obs, _, _, _, _, info = env.step(driver(obs, info))
        if t >= 10 and t % 2 == 0:
            out.append((obs, info["available_actions"], env.memory.sight))
    return env, out


def profile(scenario: str, batch: int, count: int) -> tuple[int, list[tuple[str, float, float]]]:
    """(agents, [(function, ms per verdict, calls per verdict)]), the slowest first."""
    env, snaps = shielded_states(scenario, batch, count)
    timer = PartTimer()
    try:
        for snap in snaps[:2]:
            env.shield.solve(*snap)  # warm-up
        timer.clear()
        for snap in snaps:
            env.shield.solve(*snap)
    finally:
        timer.restore()
    n = len(snaps)
    rows = [(k, 1e3 * s / n, timer.calls[k] / n) for k, s in timer.seconds.most_common()]
    return env.num_agents, rows


def table(scenario: str, batch: int, agents: int, rows: list[tuple[str, float, float]]) -> str:
    total = next(ms for name, ms, _ in rows if name == "Shield.solve")
    lines = [
        f"### {scenario}: B = {batch}, {agents} agents, {batch * agents:,} agents per verdict",
        "",
        f"`Shield.solve` {total:.1f} ms per verdict, {1e3 * total / (batch * agents):.1f} us per "
        "agent.",
        "",
        "| function (inclusive) | ms per verdict | calls | share of the verdict |",
        "| --- | ---: | ---: | ---: |",
    ]
    for name, ms, calls in rows[:ROWS]:
        lines.append(f"| `{name}` | {ms:.2f} | {calls:.0f} | {100 * ms / total:.0f}% |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-envs", type=int, default=512)
    ap.add_argument("--states", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--quick", action="store_true", help="B = 64, 4 states; prints only")
    ap.add_argument("--note", default="", help="appended to the section's first line")
    add_malloc_option(ap)
    args = ap.parse_args(argv)
    malloc = set_malloc(args.malloc)
    set_threads(args.threads)
    batch, count = (64, 4) if args.quick else (args.num_envs, args.states)
    load_before = load_average()
    tables = []
    for scenario in args.scenarios:
        agents, rows = profile(scenario, batch, count)
        tables.append(table(scenario, batch, agents, rows))
        print(tables[-1], "\n", flush=True)
    if args.quick:
        return
    head = (
        f"Command: `{command_line()}`; run {utc_now()}. "
        f"{machine_line(load_before, load_average())} {malloc} Eager, "
        f"{args.threads} thread(s), {count} states per scenario (a shielded random driver, "
        f"two steps apart after ten), the verdict with the env's sight memory.{args.note}"
    )
    write_section(SECTION, head + "\n\n" + "\n\n".join(tables), page("shield-latency"))


if __name__ == "__main__":
    main()

"""Simulator throughput: safecav's batched simulator against highway-env and SUMO, in one run.

Measures simulated vehicle-seconds per wall-clock second (vehicles in the scene times simulated
time, per second of wall time) of highway-env `highway-v0`, SUMO through libsumo and safecav
`highway-hard` at B = 1, 64, 512, 4096 parallel episodes, eager and compiled, plus aten ops per
step by part, a scaling table over vehicles per episode and B, and the memory of a state at
B = 4096. Prints the tables and writes them into the section "sim_throughput" of
docs/benchmarks/sim-throughput.md, which says how each figure is measured.

    python -m benchmarks.timing.sim_throughput            # full run, writes its page
    python -m benchmarks.timing.sim_throughput --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse
import math
import sys

import torch

import safecav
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
from benchmarks.timing.sim_measure import PARTS, Result, count_ops, measure_memory, time_safecav
from benchmarks.timing.sim_peers import (
    SUMO_ROAD,
    SUMO_STEP,
    SUMO_VEHICLES,
    highway_env_defaults,
    time_highway_env,
    time_sumo,
)

SECTION = "sim_throughput"
PAGE = page("sim-throughput")
BATCH_SIZES = (1, 64, 512, 4096)
MODES = ("eager", "compiled")
MAIN_SCENARIO = "highway-hard"
SMALL_SCENARIO = "highway"
MEMORY_BATCH = 4096
MEMORY_GOAL = 200e6  # [bytes]
HIGHWAY_ENV_GOAL = 500.0  # safecav at B = 512 over highway-env, vehicle-s per s [-]
SUMO_GOAL = 3.0  # safecav at B = 512 over SUMO, vehicle-s per s [-]
OPS_GOAL = 300  # aten ops per step on the eager path [-]
BEFORE_VEH_S_PER_S = 26_512.0
"""safecav `highway-hard` at B = 512, 2 threads, before issue 10 (this section's run of
2026-12-13, commit c53ae59: 51.8 steps/s) [vehicle-s / s]."""
SPEEDUP_GOAL = 10.0  # over BEFORE_VEH_S_PER_S [-]
SCALING = {
    10: {},
    20: {"num_ucvs": 14, "num_lanes": 4, "rows": 5},
    50: {"num_ucvs": 44, "num_lanes": 5, "rows": 10},
}
"""Vehicles per episode -> overrides of `highway-hard` (5 CAVs and the HAZV in all; more lanes
and spawn rows hold the extra UCVs)."""
SCALING_BATCHES = (64, 512)


def format_table(results: list[Result], reference: Result, sumo: Result | None) -> str:
    head = (
        "| simulator | scenario | mode | B | threads | vehicles / episode | sim s / step | "
        "steps | wall s | ms / step | vehicle-s / s | x highway-env | x SUMO | in scene | "
        "episodes ended | setup s |\n"
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | "
        "---: | ---: | ---: | ---: |"
    )
    rows = [head]
    for r in results:
        x_sumo = f"{r.veh_s_per_s / sumo.veh_s_per_s:.2f}" if sumo else "-"
        setup = "-" if math.isnan(r.setup) else f"{r.setup:.1f}"
        rows.append(
            f"| {r.simulator} | {r.scenario} | {r.mode} | {r.batch} | {r.threads} | "
            f"{r.vehicles:.1f} | {r.sim_dt:g} | {r.steps} | {r.wall:.2f} | {r.ms_per_step:.2f} | "
            f"{r.veh_s_per_s:,.0f} | {r.veh_s_per_s / reference.veh_s_per_s:.1f} | {x_sumo} | "
            f"{100 * r.alive:.0f}% | {r.finished} | {setup} |"
        )
    return "\n".join(rows)


def format_ops(ops: dict[str, dict[str, float]]) -> str:
    """Ops table: one column per measured mode."""
    modes = list(ops)
    rows = [
        "| part | " + " | ".join(f"aten ops / step, {m}" for m in modes) + " |",
        "| --- | " + " | ".join("---:" for _ in modes) + " |",
    ]
    for part in (*PARTS, "rest", "total"):
        cells = [f"{ops[m][part]:,.0f}" if part in ops[m] else "-" for m in modes]
        rows.append(f"| {part} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def format_scaling(scaling: list[Result], base: float) -> str:
    rows = [
        "| vehicles / episode | overrides of highway-hard | mode | B | ms / step | "
        "vehicle-s / s | steps / s x B (episode-steps / s) | vs 10 vehicles at B = 512 before |",
        "| ---: | --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in scaling:
        variant = r.scenario.removeprefix(MAIN_SCENARIO).strip() or "-"
        rows.append(
            f"| {r.vehicles:.0f} | {variant} | {r.mode} | {r.batch} | {r.ms_per_step:.2f} | "
            f"{r.veh_s_per_s:,.0f} | {r.steps_per_s * r.batch:,.0f} | "
            f"{r.steps_per_s * r.batch / base:.2f} |"
        )
    return "\n".join(rows)


def report(
    results: list[Result],
    reference: Result,
    sumo: Result | None,
    scaling: list[Result],
    ops: dict[str, dict[str, float]],
    he_cfg: dict[str, object],
    memory: dict[str, float],
    load: tuple[float, float],
    substeps: int,
    args: argparse.Namespace,
) -> str:
    """The section: how it was run, the settings measured with, the tables and the goals (the
    page says what each column means and how it is measured)."""
    threads = torch.get_num_threads()
    ours = [r for r in results if r.simulator == "safecav"]
    at512 = {
        r.mode: r
        for r in ours
        if r.scenario == MAIN_SCENARIO and r.batch == 512 and r.threads == threads
    }
    best = max(at512.values(), key=lambda r: r.veh_s_per_s) if at512 else None
    defaults = ", ".join(f"{k} {v}" for k, v in highway_env_defaults().items())
    sumo_text = (
        f"SUMO: {SUMO_ROAD:g} m road, {SUMO_VEHICLES} vehicles, {SUMO_STEP:g} s steps, "
        f"{sumo.steps} timed steps after {10 * args.he_warmup} warm-up steps."
        if sumo
        else "SUMO: libsumo is not installed (`pip install -c constraints.txt eclipse-sumo "
        "libsumo`), so its column is empty."
    )
    lines = [
        "## Simulator throughput",
        "",
        f"Command: `{command_line()}`"
        + (" (the note is at the end)" if args.note else "")
        + f"; run {utc_now()}.",
        "",
        machine_line(*load, packages=("highway-env", "gymnasium", "eclipse-sumo", "libsumo"))
        + " "
        + args.memory_note,
        "",
        f"Settings: highway-env simulation_frequency {he_cfg['simulation_frequency']} Hz, "
        f"policy_frequency {he_cfg['policy_frequency']} Hz (installed defaults: {defaults}), "
        f"{reference.steps} timed steps after {args.he_warmup} warm-up steps. {sumo_text} "
        f"safecav: decision step {ours[0].sim_dt:g} s in {substeps} physics sub-steps, "
        f"{args.warmup:g} s warm-up and a {args.window:g} s window per configuration; "
        f"{args.ops_steps} profiled steps for the op counts.",
        "",
        format_table(results, reference, sumo),
        "",
        f"aten ops per `env.step` of `{MAIN_SCENARIO}` at B = 512:",
        "",
        format_ops(ops),
        "",
        f"Scaling over vehicles per episode and B ({threads} threads):",
        "",
        format_scaling(scaling, BEFORE_VEH_S_PER_S / 10 / 0.1) if scaling else "(skipped)",
        "",
        f"Goals (`{MAIN_SCENARIO}`, B = 512, {threads} threads, best mode):",
        *goals(best, reference, sumo, ops),
        "",
        f"Memory: `env.state.nbytes()` of `highway-hard` at B = {MEMORY_BATCH} is "
        f"{memory['state_bytes'] / 1e6:.2f} MB (goal under {MEMORY_GOAL / 1e6:.0f} MB: "
        f"{'met' if memory['state_bytes'] < MEMORY_GOAL else 'not met'}); building it grew the "
        f"process's peak RSS by {memory['peak_rss_growth'] / 1e6:.1f} MB.",
    ]
    if args.note:
        lines += ["", f"Note: {args.note}"]
    return "\n".join(lines)


def goals(
    best: Result | None, reference: Result, sumo: Result | None, ops: dict[str, dict[str, float]]
) -> list[str]:
    """One line per goal of issue 10: measured value and verdict."""
    out = []
    if best is not None:
        x_he = best.veh_s_per_s / reference.veh_s_per_s
        x_before = best.veh_s_per_s / BEFORE_VEH_S_PER_S
        out.append(
            f"- {SPEEDUP_GOAL:g}x the vehicle-seconds per second of before this change "
            f"({BEFORE_VEH_S_PER_S:,.0f} at B = 512, 2 threads, on a quiet machine): measured "
            f"{x_before:.2f}x ({best.mode}), {'met' if x_before >= SPEEDUP_GOAL else 'not met'}."
        )
        out.append(
            f"- {HIGHWAY_ENV_GOAL:g}x highway-env side by side: {x_he:.1f}x, "
            f"{'met' if x_he >= HIGHWAY_ENV_GOAL else 'not met'}."
        )
        if sumo:
            x_sumo = best.veh_s_per_s / sumo.veh_s_per_s
            out.append(
                f"- {SUMO_GOAL:g}x SUMO side by side: {x_sumo:.2f}x, "
                f"{'met' if x_sumo >= SUMO_GOAL else 'not met'}."
            )
    if "eager" in ops:
        total = ops["eager"]["total"]
        compiled = f", compiled {ops['compiled']['total']:,.0f}" if "compiled" in ops else ""
        out.append(
            f"- at most {OPS_GOAL} aten ops per step on the eager path, or one compiled graph: "
            f"eager {total:,.0f} ops ({'met' if total <= OPS_GOAL else 'not met'}){compiled}."
        )
    return out


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short smoke run; prints, writes nothing")
    ap.add_argument("--window", type=float, default=None, help="timed window per config [s]")
    ap.add_argument("--warmup", type=float, default=None, help="warm-up per config [s]")
    ap.add_argument("--he-steps", type=int, default=None, help="timed highway-env/SUMO steps")
    ap.add_argument("--he-warmup", type=int, default=None, help="highway-env/SUMO warm-up steps")
    ap.add_argument("--ops-steps", type=int, default=10, help="profiled steps for op counts")
    ap.add_argument(
        "--batches", default=",".join(map(str, BATCH_SIZES)), help="comma-separated B values"
    )
    ap.add_argument(
        "--modes", default=",".join(MODES), help="comma-separated safecav modes (eager,compiled)"
    )
    ap.add_argument("--no-single-thread", action="store_true", help="skip the 1-thread runs")
    ap.add_argument("--no-scaling", action="store_true", help="skip the vehicles scaling table")
    ap.add_argument("--no-write", action="store_true", help="print only, write no page")
    ap.add_argument("--note", default="", help="free text appended to the docs section")
    add_malloc_option(ap)
    args = ap.parse_args(argv)
    quick = args.quick
    defaults = {
        "window": 1.0 if quick else 5.0,
        "warmup": 0.3 if quick else 1.0,
        "he_steps": 10 if quick else 150,
        "he_warmup": 2 if quick else 5,
    }
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.window <= 0 or args.warmup < 0:
        raise ValueError("--window must be positive and --warmup non-negative [s]")
    if args.he_steps < 1 or args.he_warmup < 0:
        raise ValueError("--he-steps must be at least 1 and --he-warmup non-negative")
    try:
        args.batches = tuple(int(b) for b in args.batches.split(","))
    except ValueError:
        raise ValueError(
            f"--batches must be comma-separated integers, got {args.batches!r}"
        ) from None
    if any(b < 1 for b in args.batches):
        raise ValueError("--batches must be positive")
    args.modes = tuple(m.strip() for m in args.modes.split(","))
    bad = [m for m in args.modes if m not in MODES]
    if bad:
        raise ValueError(f"--modes: unknown {bad}; allowed: {', '.join(MODES)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.memory_note = set_malloc(args.malloc)
    load_before = load_average()
    threads = torch.get_num_threads()
    # first, while the process's peak RSS is still small, so that its growth is meaningful
    memory = measure_memory(MAIN_SCENARIO, MEMORY_BATCH)
    reference, he_cfg = time_highway_env(args.he_steps, args.he_warmup)
    print(f"highway-env: {reference.veh_s_per_s:,.0f} vehicle-s/s", flush=True)
    sumo = time_sumo(10 * args.he_steps, 10 * args.he_warmup)
    if sumo:
        print(f"SUMO: {sumo.veh_s_per_s:,.0f} vehicle-s/s", flush=True)
    results = [reference] + ([sumo] if sumo else [])

    def run(scenario: str, batch: int, n: int, mode: str, **overrides) -> Result:
        r = time_safecav(scenario, batch, args.window, args.warmup, n, mode, **overrides)
        print(
            f"safecav {r.scenario} {mode} B={batch} threads={n}: {r.ms_per_step:.2f} ms/step, "
            f"{r.veh_s_per_s:,.0f} vehicle-s/s ({r.veh_s_per_s / reference.veh_s_per_s:.1f}x "
            f"highway-env), setup {r.setup:.1f} s",
            flush=True,
        )
        return r

    for mode in args.modes:
        for batch in args.batches:
            results.append(run(MAIN_SCENARIO, batch, threads, mode))
    if not args.no_single_thread and threads > 1:
        for mode in args.modes:
            results.append(run(MAIN_SCENARIO, 512, 1, mode))
    for batch in (b for b in args.batches if b <= 512):
        results.append(run(SMALL_SCENARIO, batch, threads, "eager"))
    ops = {}
    for mode in args.modes:
        ops[mode] = count_ops(MAIN_SCENARIO, 512, mode, args.ops_steps)
        print(f"aten ops per step, {mode}: {ops[mode]}", flush=True)
    scaling = []
    if not args.no_scaling:
        for count, overrides in SCALING.items():
            for batch in SCALING_BATCHES:
                # compiled only at the largest B: every shape is a new compilation
                modes = args.modes if batch == max(SCALING_BATCHES) else ("eager",)
                for mode in (m for m in modes if m in args.modes):
                    r = run(MAIN_SCENARIO, batch, threads, mode, **overrides)
                    assert int(r.vehicles) == count, (count, r.vehicles)
                    scaling.append(r)
    text = report(
        results,
        reference,
        sumo,
        scaling,
        ops,
        he_cfg,
        memory,
        (load_before, load_average()),
        int(safecav.make(MAIN_SCENARIO, num_envs=1).config.substeps),
        args,
    )
    print()
    print(text)
    if not (args.quick or args.no_write):
        print(f"\nwrote {write_section(SECTION, text, page('sim-throughput'))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

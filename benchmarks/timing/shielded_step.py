"""The step users run: shielded and unshielded, eager and compiled, against SUMO, in one run.

Every trained and evaluated policy steps with the mask shield, so this measures the step with
it: `highway-hard` and `intersection` at B = 512 (comm on, a shielded random driver: uniform
among the safe actions, the emergency stop where none is safe), the shield off beside it, in
the default configuration (`safecav.make(..., shield=...)`, eager) and with `compile=True`,
and SUMO through libsumo (`benchmarks.timing.sim_peers.time_sumo`) in the same run. Reports
vehicle-seconds per second, the ratio to SUMO, the shield's added milliseconds per step, and
the intersection's shielded cost per vehicle against highway-hard's.

Goals (issue 32): shielded highway-hard >= 3x SUMO; intersection's shielded step within 1.5x
of highway-hard's per vehicle. Writes the section `shielded_step` into
docs/benchmarks/sim-throughput.md.

    python -m benchmarks.timing.shielded_step            # full run, writes its section
    python -m benchmarks.timing.shielded_step --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse

import torch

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
from benchmarks.timing.sim_measure import Result, time_safecav
from benchmarks.timing.sim_peers import time_sumo

SECTION = "shielded_step"
PAGE = page("sim-throughput")
SCENARIOS = ("highway-hard", "intersection")
SHIELDS = ("mask", "off")


def _table(results: list[Result], sumo: Result | None) -> str:
    rows = [
        "| scenario | shield | mode | B | threads | ms / step | vehicle-s / s | x SUMO | setup s |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        x = f"{r.veh_s_per_s / sumo.veh_s_per_s:.2f}" if sumo else "-"
        name, _, shield = r.scenario.partition(" shield=")
        rows.append(
            f"| {name} | {shield} | {r.mode} | {r.batch} | {r.threads} | {r.ms_per_step:.1f} | "
            f"{r.veh_s_per_s:,.0f} | {x} | {r.setup:.1f} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--window", type=float, default=8.0, help="timed window per config [s]")
    ap.add_argument("--warmup", type=float, default=2.0, help="warm-up per config [s]")
    ap.add_argument("--threads", default="1,2", help="comma-separated intra-op thread counts")
    ap.add_argument("--modes", default="eager,compiled", help="comma-separated: eager,compiled")
    # As benchmarks.timing.sim_throughput: over longer runs SUMO's vehicles leave the road.
    ap.add_argument("--sumo-steps", type=int, default=1500, help="timed SUMO steps")
    ap.add_argument("--quick", action="store_true", help="small run, prints only")
    ap.add_argument("--note", default="", help="free text appended to the section")
    add_malloc_option(ap)
    args = ap.parse_args(argv)
    malloc = set_malloc(args.malloc)
    if args.quick:
        args.batch, args.window, args.warmup, args.sumo_steps = 16, 0.5, 0.2, 200
        args.threads, args.modes = "1", "eager"
    threads = [int(t) for t in args.threads.split(",")]
    modes = [m for m in args.modes.split(",") if m]
    load_before = load_average()
    sumo = time_sumo(args.sumo_steps, warmup=args.sumo_steps // 10)
    results: list[Result] = []
    for scenario in SCENARIOS:
        for mode in modes:
            for n in threads:
                for shield in SHIELDS:
                    r = time_safecav(
                        scenario, args.batch, args.window, args.warmup, n, mode, shield=shield
                    )
                    results.append(r)
                    print(_table([r], sumo).splitlines()[-1], flush=True)
    load_after = load_average()

    def pick(scenario: str, shield: str, mode: str, n: int) -> Result | None:
        name = f"{scenario} shield={shield}"
        found = [r for r in results if (r.scenario, r.mode, r.threads) == (name, mode, n)]
        return found[0] if found else None

    lines = []
    for mode in modes:
        for n in threads:
            hh, hh_off = pick(SCENARIOS[0], "mask", mode, n), pick(SCENARIOS[0], "off", mode, n)
            ix, ix_off = pick(SCENARIOS[1], "mask", mode, n), pick(SCENARIOS[1], "off", mode, n)
            added_hh = hh.ms_per_step - hh_off.ms_per_step
            added_ix = ix.ms_per_step - ix_off.ms_per_step
            # Cost per vehicle: ms per step per vehicle slot of an episode.
            per_vehicle = (ix.ms_per_step / ix.vehicles) / (hh.ms_per_step / hh.vehicles)
            x_sumo = f"{hh.veh_s_per_s / sumo.veh_s_per_s:.2f}x SUMO" if sumo else "no SUMO"
            lines.append(
                f"- {mode}, {n} thread(s): shielded highway-hard {x_sumo} (goal >= 3x); the "
                f"shield adds {added_hh:.1f} ms per step on highway-hard and {added_ix:.1f} ms "
                f"at the intersection; the intersection's shielded step per vehicle is "
                f"{per_vehicle:.2f}x highway-hard's (goal <= 1.5x)."
            )
    sumo_line = (
        f"SUMO (libsumo, {sumo.vehicles:.1f} vehicles in the scene on average, {sumo.steps} "
        f"steps of {sumo.sim_dt:g} s): "
        f"{sumo.veh_s_per_s:,.0f} vehicle-s / s."
        if sumo
        else "SUMO: libsumo not installed, no ratio."
    )
    body = "\n".join(
        [
            "## The shielded step against SUMO",
            "",
            f"Command: `{command_line(argv)}`; run {utc_now()}. "
            f"{machine_line(load_before, load_after)} {malloc}",
            "",
            f"B = {args.batch}, comm on, a shielded random driver (uniform among the safe "
            "actions, the emergency stop where none is safe; the shield off: among the "
            f"available ones), each configuration warmed up {args.warmup:g} s and timed over "
            f"{args.window:g} s. `eager` is what `safecav.make` gives by default; `compiled` is "
            "`compile=True` (physics, settling, exit check and the shield's verdict "
            "compiled): what `safecav train` steps by default from 500,000 transitions on, and "
            "evaluation with `--set compile=true`. `setup s`: make, reset and two steps "
            "(compiling, from the inductor "
            "cache where it is warm).",
            "",
            sumo_line,
            "",
            _table(results, sumo),
            "",
            *lines,
        ]
    )
    if args.note:
        body += "\n\n" + args.note
    print(body)
    if not args.quick:
        write_section(SECTION, body, PAGE)
        print(f"wrote section {SECTION} of {PAGE}")


if __name__ == "__main__":
    torch.manual_seed(0)
    main()

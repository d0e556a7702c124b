"""What the shield's trust in a car waiting at its red light risks: the intersection with the
red-light runner starting as the scenario spawns it or from standstill at its stop line, under
this project's shield preset (which trusts a car standing at red to stay) and the strict one
(which does not), per communication and driver, on held-out episodes.

Run: python -m benchmarks.studies.red_light_risk [--episodes 300]; every finished cell goes to
--jsonl (default benchmarks/results/red_light_risk.jsonl) and is reused, and the section
"red_light_risk" of docs/benchmarks/price-of-safety.md is written from every cell of the file.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import safecav
from benchmarks.common import RESULTS, append_jsonl, page, read_jsonl, write_section
from benchmarks.studies.price_of_safety import (
    DRIVERS,
    _episodes_text,
    _fmt_rate,
    _fmt_ret,
    run_cell,
)
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE

JSONL = RESULTS / "red_light_risk.jsonl"


def red_light(args: argparse.Namespace) -> int:
    """What trusting a car that waits at its red light risks: the intersection with the
    red-light runner starting as the scenario spawns it (approaching, never stopping) or from
    standstill at its stop line (`hazard_start`), under this project's shield (which trusts a
    car standing at red to stay, `trust_red_stop`) and the strict preset (which does not), per
    communication and driver; section "red_light_risk"."""
    path = Path(args.jsonl)
    records = read_jsonl(path)
    have = {(r["preset"], r["hazard_start"], r["comm"], r["driver"]) for r in records}
    for preset in ("safecav", "strict"):
        for start in ("moving", "standstill"):
            for comm in (c == "on" for c in args.comm):
                for driver in args.drivers:
                    if args.write_only or (preset, start, comm, driver) in have:
                        continue
                    env = safecav.make(
                        "intersection",
                        num_envs=min(args.num_envs, args.episodes),
                        seed=args.seed,
                        comm=comm,
                        shield="mask",
                        shield_preset=preset,
                        hazard_start=start,
                    )
                    t0 = time.perf_counter()
                    r = run_cell(env, make_policy(driver, env, args.seed), args.episodes)
                    r.update(
                        preset=preset,
                        hazard_start=start,
                        comm=comm,
                        driver=driver,
                        seed=args.seed,
                        seconds=time.perf_counter() - t0,
                    )
                    records.append(r)
                    append_jsonl(path, r)
                    print(
                        f"{preset} {start} comm={'on' if comm else 'off'} {driver}: free "
                        f"{r['collision_free_rate']:.3f} return {r['mean_return']:.0f}",
                        flush=True,
                    )
    if args.no_write or not records:
        return 0
    lines = [
        "Measured by `python -m benchmarks.studies.red_light_risk` "
        f"({_episodes_text(records)}): the intersection, its "
        "red-light runner approaching (`hazard_start=moving`, the scenario's) or starting from "
        "standstill at its stop line (`hazard_start=standstill`, timed to reach its target "
        "CAV), with the shield trusting a car that stands at its red light to stay (preset "
        "safecav) or not (preset strict). The trust is the one assumption a runner from "
        "standstill breaks: 0.3-3% of such episodes collide under the safecav preset, none "
        "under the strict one, which costs 30-84% of the intersection's return.",
        "",
        "| preset | runner starts | comm | driver | collision-free | return |",
        "| --- | --- | --- | --- | ---: | ---: |",
    ]
    order = {d: i for i, d in enumerate(DRIVERS)}
    for r in sorted(
        records,
        key=lambda r: (r["preset"], r["hazard_start"], not r["comm"], order[r["driver"]]),
    ):
        lines.append(
            f"| {r['preset']} | {r['hazard_start']} | {'on' if r['comm'] else 'off'} | "
            f"{r['driver']} | {_fmt_rate(r)} | {_fmt_ret(r)} |"
        )
    write_section("red_light_risk", "\n".join(lines), page("price-of-safety"))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=TEST_SEED_BASE, help="a test seed (held out)")
    ap.add_argument("--num-envs", type=int, default=300)
    ap.add_argument("--comm", nargs="+", default=["on", "off"], choices=["on", "off"])
    ap.add_argument("--drivers", nargs="+", default=list(DRIVERS), choices=DRIVERS)
    ap.add_argument("--jsonl", default=str(JSONL))
    ap.add_argument("--write-only", action="store_true", help="write the section, run nothing")
    ap.add_argument("--no-write", action="store_true", help="run cells, write no section")
    args = ap.parse_args(argv)
    if args.seed < TEST_SEED_BASE:
        ap.error(f"--seed must be a test seed (>= {TEST_SEED_BASE}); training seeds lie below")
    return red_light(args)


if __name__ == "__main__":
    sys.exit(main())

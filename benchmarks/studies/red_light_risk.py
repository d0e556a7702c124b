"""What the shield's trust in a car waiting at its red light risks: the intersection with the
red-light runner starting as the scenario spawns it or from standstill at its stop line, under
this project's shield preset (which trusts a car standing at red to stay) and the strict one
(which does not), per communication and driver, on held-out episodes.

Run: python -m benchmarks.studies.red_light_risk [--episodes 300] [--workers N] [--out DIR];
the section "red_light_risk" of docs/benchmarks/price-of-safety.md is written from every cell
of --jsonl.

Every cell is a "call" job of the harness's job engine (safecav/experiments/harness/jobs.py;
the function `cell`) in --out (default runs/red_light_risk), run by --workers processes: its
result.json is written last and atomically, and a later call reuses it, so a run can be cut
and continued. --jsonl (default benchmarks/results/red_light_risk.jsonl, the repository's
record, keyed by preset, runner start, comm and driver) holds the cells measured before, which
are not run again, and receives every new one (appended).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import safecav
from benchmarks.common import (
    RESULTS,
    ROOT,
    call_job,
    page,
    read_jsonl,
    record_results,
    run_cells,
    write_section,
)
from benchmarks.studies.price_of_safety import (
    DRIVERS,
    _episodes_text,
    _fmt_rate,
    _fmt_ret,
    run_cell,
)
from safecav.experiments.harness.jobs import Job
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE

JSONL = RESULTS / "red_light_risk.jsonl"
PRESETS = ("safecav", "strict")
"""Shield presets: this project's (trusts a car standing at its red light to stay,
`trust_red_stop`) and the strict one (does not)."""
HAZARD_STARTS = ("moving", "standstill")
"""Where the red-light runner starts (`hazard_start`): as the scenario spawns it (approaching,
never stopping) or from standstill at its stop line."""


def cell(
    preset: str,
    hazard_start: str,
    comm: bool,
    driver: str,
    seed: int,
    episodes: int,
    num_envs: int,
    folder: Path,
) -> dict:
    """One cell, run as a "call" job (`cell_job`; it writes nothing into `folder`): `episodes`
    held-out episodes of `driver` at the intersection with the runner starting `hazard_start`,
    under shield preset `preset`; returns the cell's jsonl record ("seconds": the episodes'
    time, the env's construction not counted)."""
    env = safecav.make(
        "intersection",
        num_envs=min(num_envs, episodes),
        seed=seed,
        comm=comm,
        shield="mask",
        shield_preset=preset,
        hazard_start=hazard_start,
    )
    start = time.perf_counter()
    r = run_cell(env, make_policy(driver, env, seed), episodes)
    r.update(
        preset=preset,
        hazard_start=hazard_start,
        comm=comm,
        driver=driver,
        seed=seed,
        seconds=time.perf_counter() - start,
    )
    return r


def cell_job(
    preset: str, hazard_start: str, comm: bool, driver: str, seed: int, episodes: int, num_envs: int
) -> Job:
    """The job of one cell; its id and folder name the preset, runner start, communication,
    driver, episodes and seed."""
    folder = f"{preset}/{hazard_start}/comm-{'on' if comm else 'off'}/{driver}-e{episodes}-s{seed}"
    return call_job(
        f"rlr-{folder.replace('/', '-')}",
        folder,
        "benchmarks.studies.red_light_risk:cell",
        preset=preset,
        hazard_start=hazard_start,
        comm=comm,
        driver=driver,
        seed=seed,
        episodes=episodes,
        num_envs=num_envs,
    )


def _key(r: dict) -> tuple:
    return (r["preset"], r["hazard_start"], r["comm"], r["driver"])


def section(records: list[dict]) -> str:
    """The section "red_light_risk": every cell of `records`."""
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
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=TEST_SEED_BASE, help="a test seed (held out)")
    ap.add_argument("--num-envs", type=int, default=300)
    ap.add_argument("--comm", nargs="+", default=["on", "off"], choices=["on", "off"])
    ap.add_argument("--drivers", nargs="+", default=list(DRIVERS), choices=DRIVERS)
    ap.add_argument("--jsonl", default=str(JSONL), help="cells measured before; new ones appended")
    ap.add_argument("--out", default=str(ROOT / "runs" / "red_light_risk"), help="job folder")
    ap.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    ap.add_argument("--write-only", action="store_true", help="write the section, run nothing")
    ap.add_argument("--no-write", action="store_true", help="run cells, write no section")
    args = ap.parse_args(argv)
    if args.seed < TEST_SEED_BASE:
        ap.error(f"--seed must be a test seed (>= {TEST_SEED_BASE}); training seeds lie below")
    path = Path(args.jsonl)
    records = read_jsonl(path)
    have = {_key(r) for r in records}
    jobs = []
    for preset in PRESETS:
        for start in HAZARD_STARTS:
            for comm in (c == "on" for c in args.comm):
                for driver in args.drivers:
                    if (preset, start, comm, driver) not in have:
                        jobs.append(
                            cell_job(
                                preset, start, comm, driver, args.seed, args.episodes, args.num_envs
                            )
                        )
    results = run_cells(jobs, Path(args.out), workers=args.workers, run=not args.write_only)
    for r in record_results(jobs, results, path):
        records.append(r)
        print(
            f"{r['preset']} {r['hazard_start']} comm={'on' if r['comm'] else 'off'} "
            f"{r['driver']}: free {r['collision_free_rate']:.3f} return {r['mean_return']:.0f} "
            f"({r['seconds']:.0f} s)",
            flush=True,
        )
    if not args.no_write and records:
        write_section("red_light_risk", section(records), page("price-of-safety"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

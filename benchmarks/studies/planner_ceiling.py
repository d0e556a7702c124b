"""The planning ceiling: what the planner (safecav/policies/planner.py) reaches under the
shield, at its default budget and at four times that budget, next to IDM-MOBIL, on the same
held-out episodes.

Run: python -m benchmarks.studies.planner_ceiling [--episodes 100] [--scenarios highway
intersection]; every cell is a "call" job of the harness's job engine in --out (default
runs/planner_ceiling: result.json written last and atomically, reused by a later call, so a
run can be cut and continued), and the section "planner_ceiling" of docs/benchmarks/planner.md
is written from the finished cells. The ceiling is tight when the 4x budget changes the
planner's mean return by less than 2%.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import torch

import safecav
from benchmarks.common import (
    ROOT,
    call_job,
    command_line,
    load_average,
    machine_info,
    page,
    run_cells,
    utc_now,
    write_section,
)
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.harness.jobs import Job
from safecav.experiments.stats import mean_interval, mean_text, rate_text
from safecav.policies import make_policy
from safecav.policies.planner import PlannerBudget, planner_policy
from safecav.protocol import TEST_SEED_BASE

SEED = TEST_SEED_BASE + 21
"""The test seed of the episodes (held out; no other study uses it)."""
DEFAULT = PlannerBudget()
BUDGETS: dict[str, PlannerBudget | None] = {
    "idm-mobil": None,
    "planner": DEFAULT,
    "planner-4x": dataclasses.replace(
        DEFAULT, horizon=2 * DEFAULT.horizon, replan=DEFAULT.replan // 2
    ),
}
"""The rows: IDM-MOBIL, and the planner at its default budget and at twice the horizon
searched twice as often (4x the simulated steps per decision)."""


def budget_text(budget: PlannerBudget | None) -> str:
    if budget is None:
        return "-"
    return (
        f"horizon {budget.horizon}, hold {budget.hold}, search every {budget.replan}, "
        f"{budget.random_candidates} random joint candidates"
    )


def cell(
    scenario: str,
    row: str,
    budget: dict | None,
    seed: int,
    episodes: int,
    num_envs: int,
    folder: Path,
) -> dict:
    """One row on one scenario, as a "call" job: `episodes` test episodes (mask shield, comm
    on); the summary of `safecav evaluate` plus the time per episode."""
    env = safecav.make(scenario, num_envs=min(num_envs, episodes), seed=seed, shield="mask")
    search = {}
    if budget is None:
        policy = make_policy(row, env, seed)
    else:
        plan = PlannerBudget(**budget)
        policy = planner_policy(env, seed, plan)
        search = {
            "candidates": plan.candidates(env.num_agents, env.num_actions),
            "steps_per_decision": plan.steps_per_decision(env.num_agents, env.num_actions),
        }
    load_before, start = load_average(), time.perf_counter()
    result = run_episodes(env, policy, episodes, progress=False)
    seconds = time.perf_counter() - start
    return {
        **result.summary(),
        "scenario": scenario,
        "row": row,
        "budget": budget,
        **search,
        "seconds": seconds,
        "seconds_per_episode": seconds / episodes,
        "returns": [round(float(r), 3) for r in result.returns],  # per episode, for pairing
        "finished": utc_now(),
        "load": [load_before, load_average()],
    }


def cell_job(scenario: str, row: str, episodes: int, num_envs: int) -> Job:
    budget = BUDGETS[row]
    folder = f"{scenario}/{row}-e{episodes}-b{num_envs}"
    return call_job(
        f"planner-{folder.replace('/', '-')}",
        folder,
        "benchmarks.studies.planner_ceiling:cell",
        scenario=scenario,
        row=row,
        budget=None if budget is None else dataclasses.asdict(budget),
        seed=SEED,
        episodes=episodes,
        num_envs=num_envs,
    )


def paired(plan: dict, big: dict) -> str:
    """The 4x budget's change episode by episode (the same episodes), its 95% interval, as a
    share of the planner's mean return; empty when the cells do not hold the same episodes."""
    a, b = plan.get("returns"), big.get("returns")
    if not a or not b or len(a) != len(b) or len(a) < 2:
        return ""
    diff = torch.tensor(b, dtype=torch.float64) - torch.tensor(a, dtype=torch.float64)
    change, lo, hi = (100.0 * x / plan["mean_return"] for x in mean_interval(diff))
    return f"; paired over the same episodes {change:+.2f}% ({lo:+.2f} to {hi:+.2f}%)"


def section(cells: list[dict], command: str) -> str:
    info = machine_info()
    versions = ", ".join(f"{k} {v}" for k, v in info.items() if k not in ("cpu", "cores"))
    loads = [x for c in cells for x in c.get("load", [])]
    load = (
        f"1-minute load average {min(loads):.2f}-{max(loads):.2f} at the cells' starts and ends "
        f"on {os.cpu_count()} cores (above zero, other processes shared the cores: the times "
        "are then upper bounds)"
        if loads
        else "load not recorded for these cells"
    )
    finished = sorted(c["finished"] for c in cells if "finished" in c)
    when = f", cells finished by {finished[-1]}" if finished else ""
    lines = [
        f"Measured by `{command}`{when}: the mask shield, communication on, test seed {SEED}; "
        "intervals 95% (Wilson for the collision-free rate, Student t for the mean return); "
        "time: wall time per episode of the row's batch, one torch thread per cell. Machine: "
        f"{info['cpu']}, {info['cores']} cores; {versions}; {load}.",
        "",
        "| scenario | policy | budget | candidates | simulated steps / decision | episodes | "
        "collision-free | mean return | s / episode |",
        "| --- | --- | --- | ---: | ---: | ---: | --- | --- | ---: |",
    ]
    by = {(c["scenario"], c["row"]): c for c in cells}
    for c in cells:
        lines.append(
            f"| {c['scenario']} | {c['row']} | {budget_text(BUDGETS[c['row']])} | "
            f"{c.get('candidates', '-')} | {c.get('steps_per_decision', 1):.0f} | "
            f"{c['episodes']} | {rate_text(c['collision_free_rate'], c['collision_free_ci'])} | "
            f"{mean_text(c['mean_return'], c['return_ci'])} | {c['seconds_per_episode']:.2f} |"
        )
    notes = []
    for scenario in dict.fromkeys(c["scenario"] for c in cells):
        base, plan, big = (by.get((scenario, r)) for r in BUDGETS)
        if plan and big:
            change = 100.0 * (big["mean_return"] - plan["mean_return"]) / plan["mean_return"]
            verdict = "tight" if abs(change) < 2.0 else "not tight"
            notes.append(f"{scenario}: 4x budget {change:+.1f}% ({verdict}{paired(plan, big)})")
        elif plan:
            notes.append(f"{scenario}: 4x budget not measured yet")
        if plan and base:
            gain = 100.0 * (plan["mean_return"] - base["mean_return"]) / base["mean_return"]
            notes.append(f"{scenario}: planner {gain:+.1f}% over IDM-MOBIL")
    if notes:
        lines += ["", "Ceiling: " + "; ".join(notes) + "."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--num-envs", type=int, default=50, help="episodes run at once per cell")
    ap.add_argument("--scenarios", nargs="+", default=["highway", "intersection"])
    ap.add_argument("--rows", nargs="+", default=list(BUDGETS), choices=list(BUDGETS))
    ap.add_argument("--out", default=str(ROOT / "runs" / "planner_ceiling"), help="job folder")
    ap.add_argument("--workers", type=int, default=1, help="cells run at once")
    ap.add_argument("--write-only", action="store_true", help="write from what is finished")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument(
        "--section",
        default="planner_ceiling",
        help="section of docs/benchmarks/planner.md to write (another name keeps the others)",
    )
    args = ap.parse_args(argv)
    for scenario in args.scenarios:
        if scenario not in safecav.SCENARIO_NAMES:
            ap.error(f"--scenarios: {scenario!r} is not one of {', '.join(safecav.SCENARIO_NAMES)}")
    jobs = [
        cell_job(scenario, row, args.episodes, args.num_envs)
        for scenario in args.scenarios
        for row in args.rows
    ]
    results = run_cells(jobs, Path(args.out), workers=args.workers, run=not args.write_only)
    cells = [results[j.id]["value"] for j in jobs if j.id in results]
    for c in cells:
        print(
            f"{c['scenario']:13s} {c['row']:11s} {mean_text(c['mean_return'], c['return_ci'])} "
            f"free {c['collision_free_rate']:.3f} {c['seconds_per_episode']:.2f} s/episode",
            flush=True,
        )
    if cells and not args.no_write:
        # The command that measures the cells (a --write-only call only rewrites the section).
        command = command_line(None if argv is None else [sys.argv[0], *argv])
        command = command.replace(" --write-only", "")
        write_section(args.section, section(cells, command), page("planner"))
    print(f"{len(cells)} of {len(jobs)} cells finished ({os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Sim-to-sim: the same shielded policies on the same spawns in the embedded simulator and in
SUMO (safecav/backends), per scenario, with and without communication.

Per cell: collision-free rate with its 95% Wilson interval, mean return with its 95% interval,
safe-set exits per 1000 agent-steps and wall time, embedded beside SUMO; the SUMO return as a
share of the embedded one. The embedded env runs `--num-envs` lanes at once; SUMO plays the same
lanes' episodes one at a time (`--jobs` processes), so both see the same spawns.

Run: python -m benchmarks.studies.sim_to_sim [--episodes 300] [--checkpoint RUN ...]
[--out DIR]; writes the section "sim_to_sim" of docs/benchmarks/sim-to-sim.md.

--jsonl (default benchmarks/results/sim_to_sim.jsonl) is the record of every cell measured:
a cell already there is not run again. Every other cell is a call job of the harness's job
engine (safecav/experiments/harness/jobs.py) in --out (default runs/sim_to_sim), running
`measure_cell` in the embedded simulator or SUMO, one cell at a time: its result.json is
written last and atomically and a later call reuses it, so a measurement stopped half-way
keeps the cells it finished. Finished cells are appended to --jsonl, and the section is
written from its records.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

import safecav
from benchmarks.common import (
    RESULTS,
    ROOT,
    append_jsonl,
    call_job,
    page,
    read_jsonl,
    run_cells,
    write_section,
)
from safecav.algo.runs import read_config
from safecav.backends.sumo import SumoConfig
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.evaluate_sumo import evaluate_sumo, jobs_for
from safecav.experiments.harness.jobs import Job
from safecav.experiments.stats import mean_text, rate_text
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE
from safecav.scenarios import SCENARIO_NAMES

JSONL = RESULTS / "sim_to_sim.jsonl"
"""Every cell measured, one JSON per line; the section is written from it."""
MEASURE = "benchmarks.studies.sim_to_sim:measure_cell"
"""The function of the cells' call jobs."""


def _key(cell: dict) -> str:
    return "|".join(str(cell[k]) for k in ("scenario", "policy", "comm", "simulator", "episodes"))


def trained_on(scenario: str, run_of: dict[str, str]) -> str | None:
    """The run that tests on `scenario`: its own, else the one of the scenario it varies
    (highway-hard and highway-normal test the highway run, as the paper's Table II does)."""
    if scenario in run_of:
        return run_of[scenario]
    family = scenario.rsplit("-", 1)[0]
    return run_of.get(family) if "-" in scenario else None


def run_in(simulator: str, scenario: str, policy: str, checkpoint: str | None, comm: bool, args):
    """The episodes of one cell in one simulator: the embedded env runs `args.num_envs` lanes
    at once, SUMO plays the same lanes' episodes one at a time (same spawns)."""
    if simulator == "embedded":
        env = safecav.make(
            scenario,
            num_envs=min(args.num_envs, args.episodes),
            seed=args.seed,
            comm=comm,
            shield=args.shield,
        )
        policy_fn = make_policy(
            None if checkpoint else policy, env, args.seed, checkpoint=checkpoint
        )
        return run_episodes(env, policy_fn, args.episodes, progress=False)
    jobs = jobs_for(
        args.episodes,
        args.num_envs,
        scenario=scenario,
        seed=args.seed,
        policy=policy,
        checkpoint=checkpoint,
        comm=comm,
        shield=args.shield,
        sumo=SumoConfig(ucv_model=args.ucv_model),
    )
    return evaluate_sumo(jobs, args.jobs)


def measure_cell(
    scenario: str,
    policy: str,
    checkpoint: str | None,
    comm: bool,
    simulator: str,
    episodes: int,
    seed: int,
    num_envs: int,
    shield: str,
    folder: Path,
    jobs: int = 1,
    ucv_model: str = "idm",
) -> dict:
    """One cell (a call job; `folder` is its own and stays empty): `policy`, or the trained
    run `checkpoint`, in `simulator`; its record, the fields of --jsonl. `jobs` (SUMO
    processes) and `ucv_model` are the SUMO cells' only."""
    settings = argparse.Namespace(
        episodes=episodes,
        seed=seed,
        num_envs=num_envs,
        shield=shield,
        jobs=jobs,
        ucv_model=ucv_model,
    )
    start = time.perf_counter()
    result = run_in(simulator, scenario, policy, checkpoint, comm, settings)
    wall = time.perf_counter() - start
    s = result.summary()
    return {
        "scenario": scenario,
        "policy": policy,
        "comm": comm,
        "simulator": simulator,
        "episodes": s["episodes"],
        "free": s["collision_free_rate"],
        "free_ci": s["collision_free_ci"],
        "return": s["mean_return"],
        "return_ci": s["return_ci"],
        "exits": s["safe_set_exits_per_1000_steps"],
        "wall": wall,
    }


def cell_job(want: dict, checkpoint: str | None, args) -> Job:
    """The call job of the cell `want` (scenario, policy, comm, simulator, episodes: its key in
    --jsonl) in the folder SCENARIO/POLICY/comm-on|off-SIMULATOR-eEPISODES of --out."""
    cell = dict(
        want,
        checkpoint=checkpoint,
        seed=args.seed,
        num_envs=args.num_envs,
        shield=args.shield,
    )
    if want["simulator"] == "sumo":
        cell.update(jobs=args.jobs, ucv_model=args.ucv_model)
    comm = "on" if want["comm"] else "off"
    folder = (
        f"{want['scenario']}/{want['policy']}/comm-{comm}-{want['simulator']}-e{want['episodes']}"
    )
    return call_job(f"s2s-{folder.replace('/', '-')}", folder, MEASURE, **cell)


def table(cells: list[dict]) -> str:
    head = (
        "| scenario | policy | comm | simulator | episodes | collision-free (95% CI) | "
        "mean return (95% CI) | SUMO / embedded return | exits / 1000 steps | wall s |\n"
        "| --- | --- | --- | --- | ---: | --- | --- | ---: | ---: | ---: |"
    )
    by = {(c["scenario"], c["policy"], c["comm"], c["simulator"], c["episodes"]): c for c in cells}
    rows = [head]
    for c in cells:
        ratio = "-"
        emb = by.get((c["scenario"], c["policy"], c["comm"], "embedded", c["episodes"]))
        if "ratio" in c:  # recovered cells carry their rounded figures and the exact ratio
            ratio = f"{c['ratio']:.2f}"
        elif c["simulator"] == "sumo" and emb and emb["return"]:
            ratio = f"{c['return'] / emb['return']:.2f}"
        rows.append(
            f"| {c['scenario']} | {c['policy']} | {'on' if c['comm'] else 'off'} | "
            f"{c['simulator']} | {c['episodes']} | {rate_text(c['free'], c['free_ci'])} | "
            f"{mean_text(c['return'], c['return_ci'])} | {ratio} | {c['exits']:.1f} | "
            f"{c['wall']:.0f} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300, help="episodes per cell")
    ap.add_argument("--seed", type=int, default=TEST_SEED_BASE + 13, help="test seed")
    ap.add_argument("--num-envs", type=int, default=20, help="batch lanes (spawn layout)")
    ap.add_argument("--jobs", type=int, default=1, help="SUMO processes")
    ap.add_argument(
        "--scenarios",
        nargs="+",
        default=["highway", "intersection"],
        help="NAME or NAME:EPISODES (episodes per cell of that scenario)",
    )
    ap.add_argument("--policies", nargs="+", default=["random", "idm-mobil"])
    ap.add_argument(
        "--checkpoint",
        nargs="+",
        default=[],
        help="RUNs of trained gt-ca2c (adds it on each run's scenario and its variants, e.g. "
        "highway-hard for a highway run; one run per scenario); SCENARIO=RUN names the "
        "scenario instead of reading it from RUN/config.json (for cells already measured)",
    )
    ap.add_argument("--comm", nargs="+", default=["on", "off"], choices=["on", "off"])
    ap.add_argument("--shield", default="mask", choices=["mask", "filter"])
    ap.add_argument("--ucv-model", default="idm", choices=["idm", "krauss"])
    ap.add_argument(
        "--jsonl",
        default=str(JSONL),
        help="cells measured so far (kept in the repository: SUMO cells take hours)",
    )
    ap.add_argument(
        "--out",
        default=str(ROOT / "runs" / "sim_to_sim"),
        help="the job engine's folder of the cells not yet in --jsonl",
    )
    ap.add_argument("--note", default="", help="load / machine note for the section")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument(
        "--write-only",
        action="store_true",
        help="write the section from the cells in --jsonl and those finished in --out "
        "(appended to --jsonl), run nothing",
    )
    args = ap.parse_args(argv)
    policies = list(args.policies) + (["gt-ca2c"] if args.checkpoint else [])
    run_of: dict[str, str] = {}
    for item in args.checkpoint:
        named, _, run = item.rpartition("=")
        if named and named not in SCENARIO_NAMES:
            ap.error(f"--checkpoint {item}: scenario one of {', '.join(SCENARIO_NAMES)}")
        scenario = named or read_config(Path(run)).scenario
        if scenario in run_of:
            ap.error(f"--checkpoint: {run_of[scenario]} and {run} both train {scenario}")
        run_of[scenario] = run
    path = Path(args.jsonl)
    done = {_key(cell): cell for cell in read_jsonl(path)}
    grid: dict[str, Job | None] = {}  # every cell asked for, by key: None when in --jsonl
    for item in args.scenarios:
        scenario, _, count = item.partition(":")
        episodes = int(count) if count else args.episodes
        for policy in policies:
            run = trained_on(scenario, run_of) if policy == "gt-ca2c" else None
            if policy == "gt-ca2c" and run is None:
                continue  # a trained policy runs on its scenario and that one's variants
            checkpoint = str(Path(run).resolve()) if run else None
            for comm in (c == "on" for c in args.comm):
                for simulator in ("embedded", "sumo"):
                    want = {
                        "scenario": scenario,
                        "policy": policy,
                        "comm": comm,
                        "simulator": simulator,
                        "episodes": episodes,
                    }
                    key = _key(want)
                    grid[key] = None if key in done else cell_job(want, checkpoint, args)
    jobs = [job for job in grid.values() if job is not None]
    # the embedded cells run on the torch threads this process has (torch's default: every
    # core, or OMP_NUM_THREADS)
    results = run_cells(
        jobs, Path(args.out), threads=torch.get_num_threads(), run=not args.write_only
    )
    cells: list[dict] = []
    missing: list[str] = []
    for key, job in grid.items():
        if job is None:
            cell = done[key]
        elif job.id in results:
            cell = results[job.id]["value"]
            append_jsonl(path, cell)
        else:
            missing.append(key)
            continue
        print(json.dumps(cell), flush=True)
        cells.append(cell)
    command = (
        f"python -m benchmarks.studies.sim_to_sim --episodes {args.episodes} --seed {args.seed} "
        f"--num-envs {args.num_envs} --jobs {args.jobs} --scenarios {' '.join(args.scenarios)} "
        f"--policies {' '.join(args.policies)} --shield {args.shield} "
        f"--ucv-model {args.ucv_model}"
        + (f" --checkpoint {' '.join(args.checkpoint)}" if args.checkpoint else "")
    )
    body = "\n\n".join(
        [
            f"Measured by `{command}`: shielded ({args.shield}) policies on the same spawns "
            f"(test seed {args.seed}, {args.num_envs} lanes' episodes) in the embedded "
            f"simulator and in SUMO {_sumo_version()} through libsumo, UCVs on SUMO's "
            f"{args.ucv_model.upper()} with LC2013 lane changes, the CAVs and the HAZV "
            "commanded through TraCI. Random: uniform over the safe set; idm-mobil: the "
            "classical driver through the same shield"
            + (
                f"; gt-ca2c: the runs {', '.join(run_of.values())} (greedy, each on its own "
                "scenario and that one's variants: highway-hard and highway-normal test the "
                "highway run with agents beyond its count on the mean of its agents' parameters)"
                if args.checkpoint
                else ""
            )
            + ". Wall time of each cell on its own"
            + (f"; {args.note}" if args.note else "")
            + ".",
            table(cells),
        ]
        + (
            [f"Not run yet ({len(missing)} cells): " + ", ".join(f"`{k}`" for k in missing) + "."]
            if missing
            else []
        )
    )
    if not args.no_write:
        print(f"wrote {write_section('sim_to_sim', body, page('sim-to-sim'))}")
    return 0


def _sumo_version() -> str:
    from importlib.metadata import version

    return version("eclipse-sumo")


if __name__ == "__main__":
    sys.exit(main())

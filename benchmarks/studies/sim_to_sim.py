"""Sim-to-sim: the same shielded policies on the same spawns in the embedded simulator and in
SUMO (safecav/backends), per scenario, with and without communication.

Per cell: collision-free rate with its 95% Wilson interval, mean return with its 95% interval,
safe-set exits per 1000 agent-steps and wall time, embedded beside SUMO; the SUMO return as a
share of the embedded one. The embedded env runs `--num-envs` lanes at once; SUMO plays the same
lanes' episodes one at a time (`--jobs` processes), so both see the same spawns.

Run: python -m benchmarks.studies.sim_to_sim [--episodes 300] [--checkpoint RUN ...]; finished
cells are appended to --jsonl (default benchmarks/results/sim_to_sim.jsonl) and reused, and the
section "sim_to_sim" of docs/benchmarks/sim-to-sim.md is written from the file. The cells stay
on a jsonl cache rather than the harness's job engine, whose evaluation jobs run the embedded
simulator only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import safecav
from benchmarks.common import RESULTS, append_jsonl, page, read_jsonl, write_section
from safecav.algo.runs import read_config
from safecav.backends.sumo import SumoConfig
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.evaluate_sumo import evaluate_sumo, jobs_for
from safecav.experiments.stats import mean_text, rate_text
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE
from safecav.scenarios import SCENARIO_NAMES

JSONL = RESULTS / "sim_to_sim.jsonl"
"""Every cell measured, one JSON per line; the section is written from it."""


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


def run_cell(args, scenario: str, policy: str, comm: bool, simulator: str) -> dict:
    checkpoint = trained_on(scenario, args.run_of) if policy == "gt-ca2c" else None
    start = time.perf_counter()
    result = run_in(simulator, scenario, policy, checkpoint, comm, args)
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
    ap.add_argument("--note", default="", help="load / machine note for the section")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument(
        "--write-only",
        action="store_true",
        help="write the section from the cells already in --jsonl, run nothing",
    )
    args = ap.parse_args(argv)
    default_episodes = args.episodes
    policies = list(args.policies) + (["gt-ca2c"] if args.checkpoint else [])
    args.run_of = {}
    if args.checkpoint:
        for item in args.checkpoint:
            named, _, run = item.rpartition("=")
            if named and named not in SCENARIO_NAMES:
                ap.error(f"--checkpoint {item}: scenario one of {', '.join(SCENARIO_NAMES)}")
            scenario = named or read_config(Path(run)).scenario
            if scenario in args.run_of:
                ap.error(f"--checkpoint: {args.run_of[scenario]} and {run} both train {scenario}")
            args.run_of[scenario] = run
    path = Path(args.jsonl)
    done: dict[str, dict] = {}
    for cell in read_jsonl(path):
        done[_key(cell)] = cell
    cells: list[dict] = []
    missing: list[str] = []
    for item in args.scenarios:
        scenario, _, count = item.partition(":")
        args.episodes = int(count) if count else default_episodes
        for policy in policies:
            if policy == "gt-ca2c" and trained_on(scenario, args.run_of) is None:
                continue  # a trained policy runs on its scenario and that one's variants
            for comm in (c == "on" for c in args.comm):
                for simulator in ("embedded", "sumo"):
                    want = {
                        "scenario": scenario,
                        "policy": policy,
                        "comm": comm,
                        "simulator": simulator,
                        "episodes": args.episodes,
                    }
                    cell = done.get(_key(want))
                    if cell is None and args.write_only:
                        missing.append(_key(want))
                        continue
                    if cell is None:
                        cell = run_cell(args, scenario, policy, comm, simulator)
                        append_jsonl(path, cell)
                    print(json.dumps(cell), flush=True)
                    cells.append(cell)
    command = (
        f"python -m benchmarks.studies.sim_to_sim --episodes {default_episodes} --seed {args.seed} "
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
                f"; gt-ca2c: the runs {', '.join(args.run_of.values())} (greedy, each on its own "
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

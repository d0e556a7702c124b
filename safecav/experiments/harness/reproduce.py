"""`safecav reproduce`: the paper's Tables I and II and its figures from one command.

    from safecav.experiments.harness.reproduce import preset_config, reproduce
    reproduce(preset_config("quick"), "results/quick")          # or jobs=2, ray="auto"

What is run is the protocol (safecav/experiments/harness/protocol.py); the jobs run through the
job engine (harness/jobs.py), and the report is written by harness/tables.py.

Output folder (--out):
  reproduce.json         the harness config (a second call must use the same one)
  jobs.log               one line per job event of every call
  runs/SCEN-METHOD-sS/   training runs (the trainer's run folder + result.json)
  evals/ROW/POLICY-sS/   evaluation cells (result.json with the summary and every episode)
  snapshots/SCEN/        scenario snapshots (PNG)
  table1.md/.csv, table2.md/.csv, figures/*.png, results.json (every figure, every config)
  paper_comparison.md    the paper's published Tables I and II next to this run's cells
  ceiling.md             with planner cells: every policy on the planner's episodes, its share
                         of the IDM-MOBIL-to-planner gap
  partial/               `--partial`: Table II and the ceiling of the cells finished so far
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from safecav.config import ConfigError, read_json_object
from safecav.experiments.harness.jobs import (
    JobFailed,
    LocalExecutor,
    RayExecutor,
    read_result,
    run_graph,
)
from safecav.experiments.harness.protocol import (
    HARNESS_FILE,
    PRESETS,
    ReproduceConfig,
    build_jobs,
    harness_dict,
    preset_config,
)
from safecav.experiments.harness.tables import (
    ceiling,
    ceiling_markdown,
    table2,
    table2_markdown,
    write_report,
)
from safecav.experiments.overrides import add_set_option
from safecav.files import atomic_write_bytes
from safecav.runtime import available_cores


def claim_folder(cfg: ReproduceConfig, out: Path) -> None:
    """Make `out` this harness's folder, or check that it already is, with the same config."""
    mine = harness_dict(cfg)
    path = out / HARNESS_FILE
    if path.exists():
        saved = read_json_object(path, "the harness configuration of this folder")
        # a key the folder lacks was added to the harness since: it was made with its default
        default = harness_dict(ReproduceConfig())
        saved = {**{k: default[k] for k in set(mine) - set(saved) if k in default}, **saved}
        differ = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
        if differ:
            detail = "; ".join(f"{k}: {saved.get(k)!r} there, {mine.get(k)!r} now" for k in differ)
            raise ConfigError(
                f"--out {out} holds results of a different configuration ({detail}); "
                "use another --out, or the same options to continue it"
            )
        return
    if out.exists() and any(out.iterdir()):
        raise ConfigError(
            f"--out {out} is not empty and holds no {HARNESS_FILE}: choose an empty or new folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, json.dumps(mine, indent=2).encode())


def default_jobs() -> int:
    """One job per core this process may use, each with one torch thread: the quick preset
    took 611 s so on this project's 2-core CPU against about 1,100 s one job at a time, with
    the same tables byte for byte (results do not depend on how many jobs run at once). Not
    the cores the load average leaves free (`runtime.default_threads`): right after the
    install that average still counts pip, and a harness run is long enough for a busy
    neighbour to leave."""
    return available_cores()


def reproduce(
    cfg: ReproduceConfig,
    out: Path | str,
    jobs: int | None = None,
    ray: str | None = None,
    threads: int | None = None,
    echo=print,
) -> dict[str, Any]:
    """Run (or continue) the harness into `out`; returns the contents of results.json.

    `jobs`: local worker processes (default one per core, `default_jobs`); `ray`: a Ray
    address, "auto" or "local" instead; `threads`: torch threads per job, and the CPUs each Ray
    task asks for (default 1: on a loaded machine two threads per job ran training about ten
    times slower than one, docs/benchmarks.md "CMAA2C constraint, optimizer and baselines",
    while on a quiet one they gained only 25%).
    """
    cfg.validate()
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ConfigError(f"jobs: a positive number of parallel jobs, got {jobs!r}")
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ConfigError(f"threads: a positive number of torch threads, got {threads!r}")
    if ray is not None and (not isinstance(ray, str) or not ray):
        raise ConfigError(f"ray: an address, 'auto' or 'local', got {ray!r}")
    if ray is not None and jobs is not None:
        raise ConfigError("jobs: --jobs sets local processes; with --ray, Ray schedules the tasks")
    out = Path(out)
    claim_folder(cfg, out)
    graph = build_jobs(cfg)
    started = time.perf_counter()
    if ray is not None:
        executor = RayExecutor(out, ray, threads or 1)
        where = f"Ray ({ray}, {executor.slots} tasks at a time)"
    else:
        jobs = jobs or default_jobs()
        per_job = threads or 1
        executor = LocalExecutor(out, jobs, per_job)
        where = f"{jobs} local process(es), {per_job} torch thread(s) each"
    echo(f"safecav reproduce --preset {cfg.preset}: {len(graph)} jobs on {where}; output {out}")
    results = run_graph(graph, out, executor, echo=echo)
    report = write_report(cfg, graph, results, out, wall_seconds=time.perf_counter() - started)
    return report


PARTIAL_FOLDER = "partial"
"""Sub-folder of --out for the tables of a harness that has not finished (`write_partial`)."""


def write_partial(cfg: ReproduceConfig, out: Path | str) -> dict[str, Any]:
    """Table II and the planning ceiling of the cells finished so far in `out`, written into
    out/partial/ without running anything (a run of the paper preset takes hours). A cell pools
    the training seeds finished for it: its last column lists one value per seed. Returns
    {"finished": jobs finished, "jobs": jobs of the graph, "table2": ..., "ceiling": ...}."""
    out = Path(out)
    if not (out / HARNESS_FILE).exists():
        raise ConfigError(f"--partial: {out} holds no harness run ({HARNESS_FILE} missing)")
    claim_folder(cfg, out)  # the same configuration as the folder's, or an error naming it
    graph = build_jobs(cfg)
    results = {j.id: r for j in graph if (r := read_result(out, j)) is not None}
    finished = [j for j in graph if j.id in results]
    t2, top = table2(cfg, finished, results), ceiling(cfg, finished, results)
    folder = out / PARTIAL_FOLDER
    folder.mkdir(exist_ok=True)
    atomic_write_bytes(folder / "table2.md", table2_markdown(t2).encode())
    atomic_write_bytes(folder / "ceiling.md", ceiling_markdown(top).encode())
    return {"finished": len(finished), "jobs": len(graph), "table2": t2, "ceiling": top}


# --- command line -----------------------------------------------------------------------------
def add_reproduce_parser(sub, positive_int) -> None:
    """`safecav reproduce` options (the CLI's subparsers `sub`)."""
    rp = sub.add_parser("reproduce", help="train, evaluate and tabulate the paper's protocol")
    rp.add_argument("--preset", default="quick", help=f"one of {', '.join(PRESETS)}")
    rp.add_argument("--out", default=None, help="output folder (default results/PRESET)")
    rp.add_argument("--seeds", type=positive_int, default=None, help="training seeds")
    rp.add_argument(
        "--jobs", type=int, default=None, help="parallel local jobs (default one per core)"
    )
    rp.add_argument("--ray", default=None, metavar="ADDRESS", help="Ray address, auto or local")
    rp.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="torch threads per job, the CPUs each Ray task asks for (default 1, so that jobs x "
        "threads <= cores)",
    )
    rp.add_argument(
        "--partial",
        action="store_true",
        help="run nothing: write Table II and the ceiling of the cells finished so far in --out "
        "into --out/partial/",
    )
    add_set_option(rp)  # ReproduceConfig keys, e.g. --set test_episodes=200


def main(args) -> int:
    """Run `safecav reproduce` and print Table II."""
    overrides = dict(args.overrides)
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    cfg = preset_config(args.preset, **overrides)
    out = Path(args.out or f"results/{cfg.preset}")
    if args.partial:
        for option in ("jobs", "ray", "threads"):
            if getattr(args, option) is not None:
                raise ConfigError(f"--{option}: --partial runs nothing")
        part = write_partial(cfg, out)
        print(f"{part['finished']} of {part['jobs']} jobs finished in {out}")
        print(table2_markdown(part["table2"]))
        if part["ceiling"]:
            print("The planning ceiling so far: every policy on the planner's episodes")
            print(ceiling_markdown(part["ceiling"]))
        return 0
    try:
        report = reproduce(cfg, out, jobs=args.jobs, ray=args.ray, threads=args.threads)
    except JobFailed as err:
        print(f"safecav: error: {err} (see {out / 'jobs.log'}; a second call continues)")
        return 1
    print()
    print((out / "table2.md").read_text(encoding="utf-8"))
    if report["ceiling"]:
        print("The planning ceiling: every policy on the planner's episodes")
        print((out / "ceiling.md").read_text(encoding="utf-8"))
    budget = report.get("paper_budget_estimate")
    if budget:
        print(
            f"the paper preset would take about {budget['total_hours']:.1f} h at the rates "
            "measured here, one job at a time"
        )
    print(f"tables, figures and results.json in {out}")
    return 0

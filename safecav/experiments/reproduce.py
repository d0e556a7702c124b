"""`safecav reproduce`: the paper's Tables I and II and its figures from one command.

    from safecav.experiments.reproduce import preset_config, reproduce
    reproduce(preset_config("quick"), "results/quick")          # or jobs=2, ray="auto"

Protocol (the paper's, docs/design.md "The reproduction harness"): train gt-ca2c, fc-ca2c and
gt-ca2c-noss on `intersection` and `highway` (`seeds` training seeds 0, 1, ...), then
- Table I: the last `train_tail` of each run's training cycles (collision-free rate, return);
- Table II: test cells (TEST_ROWS) on held-out episodes: training seed s is tested on test
  seed TEST_SEED_BASE + s (`test_episodes` episodes), and the baselines (IDM-MOBIL, random,
  keep-lane, all with the mask shield) run on the same test seeds, so every policy of a row
  meets the same episodes. A learned policy runs with its run's shield mode; the
  no-communication rows run with this project's shield preset and with the paper's.

Output folder (--out):
  reproduce.json         the harness config (a second call must use the same one)
  jobs.log               one line per job event of every call
  runs/SCEN-METHOD-sS/   training runs (the trainer's run folder + result.json)
  evals/ROW/POLICY-sS/   evaluation cells (result.json with the summary and every episode)
  snapshots/SCEN/        scenario snapshots (PNG)
  table1.md/.csv, table2.md/.csv, figures/*.png, results.json (every figure, every config)
  paper_comparison.md    the paper's published Tables I and II next to this run's cells
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safecav.algo.cmaa2c import METHODS, TEST_SEED_BASE, TrainConfig, method_config
from safecav.config import ConfigError, read_json_object, replace_checked, require
from safecav.experiments.jobs import (
    Job,
    LocalExecutor,
    RayExecutor,
    run_graph,
)
from safecav.experiments.train import atomic_write_bytes

BASELINES = ("idm-mobil", "random", "keep-lane")
"""Reference drivers of Table II, all with the mask shield."""
TRAIN_SCENARIOS = ("intersection", "highway")
"""Scenarios the methods are trained on."""
HARNESS_FILE = "reproduce.json"


@dataclass(frozen=True)
class TestRow:
    """One test setting of Table II."""

    name: str
    """Row id (also its folder under evals/)."""
    scenario: str
    """Scenario of the test episodes."""
    model: str
    """Training scenario of the models tested here."""
    comm: bool
    """V2X on."""
    shield_preset: str
    """Shield preset of the test env ("safecav" or "paper")."""


TEST_ROWS = (
    TestRow("intersection", "intersection", "intersection", True, "safecav"),
    TestRow("highway", "highway", "highway", True, "safecav"),
    TestRow("highway-hard", "highway-hard", "highway", True, "safecav"),
    TestRow("intersection-nocomm", "intersection", "intersection", False, "safecav"),
    TestRow("intersection-nocomm-paper", "intersection", "intersection", False, "paper"),
    TestRow("highway-hard-nocomm", "highway-hard", "highway", False, "safecav"),
    TestRow("highway-hard-nocomm-paper", "highway-hard", "highway", False, "paper"),
    TestRow("intersection-normal", "intersection-normal", "intersection", True, "safecav"),
    TestRow("highway-normal", "highway-normal", "highway", True, "safecav"),
)
"""Table II: highway-hard (5 CAVs) tests the highway models, agents 4 and 5 running the mean
of the trained agents' parameters (`PerAgent`); the -nocomm-paper rows use the paper's
shield preset. A policy without a shield (gt-ca2c-noss) has no paper-preset cell."""


@dataclass(frozen=True)
class ReproduceConfig:
    """Everything the harness's results depend on; written to --out as reproduce.json."""

    preset: str = "quick"
    """Name of the preset the sizes came from (quick or paper)."""
    seeds: int = 1
    """Training seeds per (method, scenario): 0 .. seeds-1."""
    methods: tuple[str, ...] = tuple(METHODS)
    """Methods to train (subset of gt-ca2c, fc-ca2c, gt-ca2c-noss)."""
    baselines: tuple[str, ...] = BASELINES
    """Reference drivers (subset of idm-mobil, random, keep-lane)."""
    train_steps: int = 102_400
    """Environment transitions per training run [-]."""
    train_num_envs: int = 64
    """Parallel episodes B of training."""
    train_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """TrainConfig settings of the runs of one training scenario, over the method's preset,
    e.g. {"highway": {"num_envs": 256}}."""
    train_tail: float = 0.25
    """Share of the last training cycles that Table I reports."""
    test_episodes: int = 100
    """Test episodes per cell and training seed."""
    test_num_envs: int = 100
    """Parallel episodes of every test cell (the same for all, so the episodes match)."""
    snapshot_episodes: int = 32
    """Test episodes searched for a success and a failure to draw."""
    env: dict[str, Any] = field(default_factory=dict)
    """safecav.make overrides for every env, training and test (e.g. {"horizon": 3.0})."""

    def validate(self) -> None:
        require(self.preset in PRESETS, "preset", f"one of {', '.join(PRESETS)}")
        require(
            isinstance(self.seeds, int) and 1 <= self.seeds <= 1000,
            "seeds",
            f"an integer in [1, 1000], got {self.seeds!r}",
        )
        bad = [m for m in self.methods if m not in METHODS]
        require(self.methods and not bad, "methods", f"a subset of {', '.join(METHODS)}")
        bad = [b for b in self.baselines if b not in BASELINES]
        require(not bad, "baselines", f"a subset of {', '.join(BASELINES)}, got {bad}")
        for name in ("train_steps", "train_num_envs", "test_episodes", "test_num_envs"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1, name, f"positive, got {value!r}")
        require(self.snapshot_episodes >= 0, "snapshot_episodes", "at least 0")
        require(0.0 < self.train_tail <= 1.0, "train_tail", "in (0, 1]")
        require(isinstance(self.env, dict), "env", "a dict of safecav.make overrides")
        _check_train_overrides(self.train_overrides)


HARNESS_SET_KEYS = ("scenario", "method", "seed", "total_steps", "env")
"""TrainConfig fields the harness sets itself (train_overrides may not)."""


def _check_train_overrides(overrides: Any) -> None:
    require(
        isinstance(overrides, dict) and set(overrides) <= set(TRAIN_SCENARIOS),
        "train_overrides",
        f"a dict keyed by training scenario ({', '.join(TRAIN_SCENARIOS)}), got {overrides!r}",
    )
    allowed = sorted({f.name for f in dataclasses.fields(TrainConfig)} - set(HARNESS_SET_KEYS))
    for scenario, settings in overrides.items():
        field_name = f"train_overrides.{scenario}"
        require(
            isinstance(settings, dict),
            field_name,
            f"a dict of TrainConfig fields, got {settings!r}",
        )
        bad = sorted(set(settings) - set(allowed))
        require(
            not bad, field_name, f"unknown or harness-set keys {bad}; allowed: {', '.join(allowed)}"
        )


PRESETS: dict[str, dict[str, Any]] = {
    # Within 20 minutes on a 2-core CPU: 1 seed, 100 cycles of 1,024 transitions per run,
    # 100 test episodes per cell (docs/results.md has the measured time).
    "quick": {"seeds": 1, "train_steps": 102_400, "test_episodes": 100, "test_num_envs": 100},
    # The full protocol: 3 seeds, 500 test episodes per training seed; the training budget is
    # sized from measured throughput to fit 8 hours on a 2-core CPU (docs/results.md).
    "paper": {"seeds": 3, "train_steps": 1_500_000, "test_episodes": 500, "test_num_envs": 250},
}


def preset_config(preset: str, **overrides: Any) -> ReproduceConfig:
    """The sizes of `preset` with `overrides` (unknown keys are an error naming them)."""
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    for key in ("methods", "baselines"):
        if key in overrides and isinstance(overrides[key], list):
            overrides[key] = tuple(overrides[key])
    return replace_checked(ReproduceConfig(preset=preset, **PRESETS[preset]), **overrides)


# --- the job graph ----------------------------------------------------------------------------
def train_job(cfg: ReproduceConfig, method: str, scenario: str, seed: int) -> Job:
    train_cfg = method_config(
        method,
        scenario=scenario,
        seed=seed,
        **{
            "total_steps": cfg.train_steps,
            "num_envs": cfg.train_num_envs,
            "env": dict(cfg.env),
            **cfg.train_overrides.get(scenario, {}),
        },
    )
    name = f"{scenario}-{method}-s{seed}"
    return Job(f"train-{name}", "train", f"runs/{name}", {"config": dataclasses.asdict(train_cfg)})


def _eval_spec(cfg: ReproduceConfig, row: TestRow, policy: str, seed: int, run: str | None):
    return {
        "row": row.name,
        "policy": policy,
        "training_seed": seed,
        "run": run,
        "scenario": row.scenario,
        "comm": row.comm,
        "shield": "mask",
        "shield_preset": row.shield_preset,
        "seed": TEST_SEED_BASE + seed,
        "episodes": cfg.test_episodes,
        "num_envs": min(cfg.test_num_envs, cfg.test_episodes),
        "env": dict(cfg.env),
    }


def build_jobs(cfg: ReproduceConfig) -> list[Job]:
    """Every job of the harness, training runs first; ids and folders depend only on `cfg`."""
    jobs: list[Job] = []
    runs: dict[tuple[str, str, int], Job] = {}
    for scenario in TRAIN_SCENARIOS:
        for method in cfg.methods:
            for seed in range(cfg.seeds):
                runs[method, scenario, seed] = job = train_job(cfg, method, scenario, seed)
                jobs.append(job)
    for row in TEST_ROWS:
        for seed in range(cfg.seeds):
            for method in cfg.methods:
                if row.shield_preset != "safecav" and METHODS[method]["shield"] == "off":
                    continue  # no shield, so no shield preset to compare
                run = runs[method, row.model, seed]
                spec = _eval_spec(cfg, row, method, seed, run.folder)
                folder = f"evals/{row.name}/{method}-s{seed}"
                jobs.append(
                    Job(
                        f"eval-{row.name}-{method}-s{seed}",
                        "eval",
                        folder,
                        spec,
                        (run.id,),
                        (run.folder,),
                    )
                )
            for policy in cfg.baselines:
                spec = _eval_spec(cfg, row, policy, seed, None)
                folder = f"evals/{row.name}/{policy}-t{seed}"
                jobs.append(Job(f"eval-{row.name}-{policy}-t{seed}", "eval", folder, spec))
    if cfg.snapshot_episodes and "gt-ca2c" in cfg.methods:
        for scenario in TRAIN_SCENARIOS:
            learned = runs["gt-ca2c", scenario, 0]
            deps = [learned]
            if "gt-ca2c-noss" in cfg.methods:
                deps.append(runs["gt-ca2c-noss", scenario, 0])
            spec = {
                "scenario": scenario,
                "learned": learned.folder,
                "unshielded": deps[-1].folder if len(deps) > 1 else None,
                "seed": TEST_SEED_BASE,
                "num_envs": cfg.snapshot_episodes,
                "env": dict(cfg.env),
            }
            jobs.append(
                Job(
                    f"snapshot-{scenario}",
                    "snapshot",
                    f"snapshots/{scenario}",
                    spec,
                    tuple(d.id for d in deps),
                    tuple(d.folder for d in deps),
                )
            )
    return jobs


# --- the output folder ------------------------------------------------------------------------
def _harness_dict(cfg: ReproduceConfig) -> dict[str, Any]:
    data = dataclasses.asdict(cfg)
    data["methods"], data["baselines"] = list(cfg.methods), list(cfg.baselines)
    return data


def claim_folder(cfg: ReproduceConfig, out: Path) -> None:
    """Make `out` this harness's folder, or check that it already is, with the same config."""
    mine = _harness_dict(cfg)
    path = out / HARNESS_FILE
    if path.exists():
        saved = read_json_object(path, "the harness configuration of this folder")
        # a key the folder lacks was added to the harness since: it was made with its default
        default = _harness_dict(ReproduceConfig())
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
    """One job per two cores."""
    from safecav.runtime import available_cores

    return max(1, available_cores() // 2)


def reproduce(
    cfg: ReproduceConfig,
    out: Path | str,
    jobs: int | None = None,
    ray: str | None = None,
    threads: int | None = None,
    echo=print,
) -> dict[str, Any]:
    """Run (or continue) the harness into `out`; returns the contents of results.json.

    `jobs`: local worker processes (default one per two cores); `ray`: a Ray address, "auto"
    or "local" instead; `threads`: torch threads per job, and the CPUs each Ray task asks for
    (default 1: on a loaded machine two threads per job ran training about ten times slower
    than one, docs/benchmarks.md "CMAA2C constraint, optimizer and baselines", while on a
    quiet one they gained only 25%).
    """
    from safecav.experiments.tables import write_report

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


# --- command line -----------------------------------------------------------------------------
def add_reproduce_parser(sub, positive_int) -> None:
    """`safecav reproduce` options (the CLI's subparsers `sub`)."""
    from safecav.experiments.overrides import add_set_option

    rp = sub.add_parser("reproduce", help="train, evaluate and tabulate the paper's protocol")
    rp.add_argument("--preset", default="quick", help=f"one of {', '.join(PRESETS)}")
    rp.add_argument("--out", default=None, help="output folder (default results/PRESET)")
    rp.add_argument("--seeds", type=positive_int, default=None, help="training seeds")
    rp.add_argument(
        "--jobs", type=int, default=None, help="parallel local jobs (default one per 2 cores)"
    )
    rp.add_argument("--ray", default=None, metavar="ADDRESS", help="Ray address, auto or local")
    rp.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="torch threads per job, the CPUs each Ray task asks for (default 1, so that jobs x "
        "threads <= cores)",
    )
    add_set_option(rp)  # ReproduceConfig keys, e.g. --set test_episodes=200


def main(args) -> int:
    """Run `safecav reproduce` and print Table II."""
    overrides = dict(args.overrides)
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    cfg = preset_config(args.preset, **overrides)
    out = Path(args.out or f"results/{cfg.preset}")
    from safecav.experiments.jobs import JobFailed

    try:
        report = reproduce(cfg, out, jobs=args.jobs, ray=args.ray, threads=args.threads)
    except JobFailed as err:
        print(f"safecav: error: {err} (see {out / 'jobs.log'}; a second call continues)")
        return 1
    print()
    print((out / "table2.md").read_text(encoding="utf-8"))
    budget = report.get("paper_budget_estimate")
    if budget:
        print(
            f"the paper preset would take about {budget['total_hours']:.1f} h at the rates "
            "measured here, one job at a time"
        )
    print(f"tables, figures and results.json in {out}")
    return 0

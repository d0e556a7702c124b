"""The reproduction protocol: which runs and test cells Tables I and II are made of.

Protocol (the paper's, docs/design.md "The reproduction harness"): train gt-ca2c, fc-ca2c and
gt-ca2c-noss on `intersection` and `highway` (`seeds` training seeds 0, 1, ...), then
- Table I: the last `train_tail` of each run's training cycles (collision-free rate, return);
- Table II: test cells (TEST_ROWS) on held-out episodes: training seed s is tested on test
  seed TEST_SEED_BASE + s (`test_episodes` episodes), and the baselines (IDM-MOBIL, random,
  keep-lane, all with the mask shield) run on the same test seeds, so every policy of a row
  meets the same episodes; the planning ceiling drives the first `planner_episodes` of them
  in `planner_rows` (the report's ceiling table pairs every policy with it there). A learned
  policy runs with its run's shield mode; the no-communication rows run with this project's
  shield preset and with the paper's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from safecav.algo.config import METHODS, PAPER_METHODS, TrainConfig, method_config
from safecav.algo.runs import BEST_FILE
from safecav.config import ConfigError, replace_checked, require
from safecav.experiments.harness.jobs import Job
from safecav.experiments.third_party import THIRD_PARTY, row_name
from safecav.protocol import TEST_SEED_BASE
from safecav.scenarios import SCENARIOS

BASELINES = ("idm-mobil", "random", "keep-lane")
"""Reference drivers of Table II by default, all with the mask shield."""
BASELINE_CHOICES = (*BASELINES, "planner")
"""The reference drivers a harness may add: the planning ceiling too (safecav/policies/
planner.py, 30-150x IDM-MOBIL's time per episode, so it runs only in `planner_rows`, on the
first `planner_episodes` episodes of their cells. Both presets have it on the two main rows;
`--set 'baselines=["idm-mobil","random","keep-lane"]'` leaves it out, and `planner_rows`
chooses its rows)."""
TRAIN_SCENARIOS = ("intersection", "highway")
"""Scenarios the methods are trained on."""
HARNESS_FILE = "reproduce.json"
CHECKPOINT_CHOICES = ("last", "validation")
"""Which checkpoint of a run the test cells drive (`ReproduceConfig.checkpoint`)."""
VALIDATIONS_PER_RUN = 10
"""With checkpoint="validation": validations per training run, evenly spaced [-]."""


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
    methods: tuple[str, ...] = PAPER_METHODS
    """Methods to train (a subset of safecav.algo.config.METHODS; the presets train the
    paper's three and gt-cppo)."""
    baselines: tuple[str, ...] = BASELINES
    """Reference drivers (a subset of BASELINE_CHOICES: idm-mobil, random, keep-lane,
    planner)."""
    planner_rows: tuple[str, ...] = tuple(r.name for r in TEST_ROWS)
    """Test rows (TEST_ROWS names) where the planner, when it is one of the baselines, runs."""
    planner_episodes: int | None = None
    """Episodes of each planner cell (None: test_episodes): episode 0 of the first lanes of
    the row's cells, so every policy's returns on them pair with the planner's (the report's
    "ceiling" table). At most test_num_envs, so that each is the first episode of its lane."""
    third_party: tuple[str, ...] = ()
    """Third-party learners trained by BenchMARL with the same budget and tested on the same
    cells (a subset of THIRD_PARTY: mappo, ippo; the optional extra `marl`). Rows
    "ALGORITHM (BenchMARL)"; not in the test rows whose scenario has other vehicle or agent
    counts than the training scenario (their flat policies take a fixed observation width)."""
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
    checkpoint: str = "last"
    """Which checkpoint of a run Table II tests: "last" (the end of training) or "validation"
    (best.pt: the run validates every tenth of its cycles on `validation_episodes` episodes
    of its validation seed, safecav/protocol.py, and keeps the best)."""
    validation_episodes: int = 100
    """Episodes of each validation with checkpoint="validation"."""
    sampled: bool = False
    """Whether Table II also tests every trained method sampling from its distribution over
    the safe set (rows "METHOD (sampled)"), beside the greedy policy of every row."""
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
        bad = [b for b in self.baselines if b not in BASELINE_CHOICES]
        require(not bad, "baselines", f"a subset of {', '.join(BASELINE_CHOICES)}, got {bad}")
        rows = [r.name for r in TEST_ROWS]
        bad = [r for r in self.planner_rows if r not in rows]
        require(not bad, "planner_rows", f"a subset of {', '.join(rows)}, got {bad}")
        if self.planner_episodes is not None:
            most = min(self.test_episodes, self.test_num_envs)
            require(
                isinstance(self.planner_episodes, int)
                and not isinstance(self.planner_episodes, bool)
                and 1 <= self.planner_episodes <= most,
                "planner_episodes",
                f"null or an integer in [1, {most}] (test_episodes and test_num_envs), "
                f"got {self.planner_episodes!r}",
            )
        bad = [t for t in self.third_party if t not in THIRD_PARTY]
        require(not bad, "third_party", f"a subset of {', '.join(THIRD_PARTY)}, got {bad}")
        for name in ("train_steps", "train_num_envs", "test_episodes", "test_num_envs"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1, name, f"positive, got {value!r}")
        require(self.snapshot_episodes >= 0, "snapshot_episodes", "at least 0")
        require(
            self.checkpoint in CHECKPOINT_CHOICES,
            "checkpoint",
            f"one of {', '.join(CHECKPOINT_CHOICES)}, got {self.checkpoint!r}",
        )
        require(
            isinstance(self.validation_episodes, int) and self.validation_episodes >= 1,
            "validation_episodes",
            f"positive, got {self.validation_episodes!r}",
        )
        require(0.0 < self.train_tail <= 1.0, "train_tail", "in (0, 1]")
        require(isinstance(self.sampled, bool), "sampled", f"true or false, got {self.sampled!r}")
        require(isinstance(self.env, dict), "env", "a dict of safecav.make overrides")
        _check_train_overrides(self.train_overrides)


HARNESS_SET_KEYS = (
    "scenario",
    "method",
    "seed",
    "total_steps",
    "env",
    "validate_every",
    "validate_episodes",
)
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
    # 1 seed, 102,400 transitions per run, 100 test episodes per cell, the paper's methods and
    # gt-cppo, the improved learner (docs/results.md has the measured time).
    "quick": {
        "seeds": 1,
        "train_steps": 102_400,
        "test_episodes": 100,
        "test_num_envs": 100,
        "methods": (*PAPER_METHODS, "gt-cppo"),
        # The planning ceiling on the first 10 episodes of the two main rows (10-17 s per
        # episode on this 2-core CPU, against IDM-MOBIL's 0.1).
        "baselines": (*BASELINES, "planner"),
        "planner_rows": ("intersection", "highway"),
        "planner_episodes": 10,
    },
    # The full protocol: 3 seeds, 500 test episodes per training seed, each method tested
    # greedy and sampled at the checkpoint chosen on validation seeds (docs/design.md, "The
    # reproduction harness"); the budget was sized to fit 8 hours on a 2-core CPU with the
    # paper's three methods (docs/results.md).
    "paper": {
        "seeds": 3,
        "train_steps": 1_500_000,
        "test_episodes": 500,
        "test_num_envs": 250,
        "methods": (*PAPER_METHODS, "gt-cppo"),
        "sampled": True,
        "checkpoint": "validation",
        "third_party": THIRD_PARTY,
        # The planning ceiling on the first 50 episodes of each main row and seed (about an
        # hour of job time on this 2-core CPU).
        "baselines": (*BASELINES, "planner"),
        "planner_rows": ("intersection", "highway"),
        "planner_episodes": 50,
    },
}


def preset_config(preset: str, **overrides: Any) -> ReproduceConfig:
    """The sizes of `preset` with `overrides` (unknown keys are an error naming them)."""
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    for key in ("methods", "baselines", "planner_rows", "third_party"):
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
    if cfg.checkpoint == "validation":
        cycles = -(-train_cfg.total_steps // (train_cfg.rollout_steps * train_cfg.num_envs))
        train_cfg = dataclasses.replace(
            train_cfg,
            validate_every=max(1, cycles // VALIDATIONS_PER_RUN),
            validate_episodes=cfg.validation_episodes,
        )
    name = f"{scenario}-{method}-s{seed}"
    spec = {"config": dataclasses.asdict(train_cfg)}
    return Job(f"train-{name}", "train", f"runs/{name}", spec, work=train_work(train_cfg))


SHIELD_WORK = 2.0
"""A shielded transition's cost against an unshielded one's (the quick preset's measured
rates: gt-ca2c 0.96 and 0.80 ms per transition, gt-ca2c-noss 0.44 and 0.38, intersection and
highway)."""
PPO_EPOCH_WORK = 0.1
"""What each of PPO's epochs over a rollout adds, per transition, to acting (gt-cppo 1.35
and 1.10 ms against gt-ca2c's 0.96 and 0.80, with 4 epochs)."""


def train_work(cfg: TrainConfig) -> float:
    """A training run's relative cost (`Job.work`): its transitions, weighted by the shield and
    by PPO's epochs."""
    per_transition = SHIELD_WORK if cfg.shield != "off" else 1.0
    if cfg.update == "ppo":
        per_transition *= 1.0 + PPO_EPOCH_WORK * cfg.ppo_epochs
    return cfg.total_steps * per_transition


def sampled_name(method: str) -> str:
    """The Table II row of `method` sampling from its policy instead of acting greedily."""
    return f"{method} (sampled)"


def _greedy_modes(cfg: ReproduceConfig) -> tuple[bool, ...]:
    """How each method is tested: greedy, and sampled too with `sampled`."""
    return (True, False) if cfg.sampled else (True,)


def table_policies(cfg: ReproduceConfig) -> list[str]:
    """The policies of Table II in order: each method (and its sampled row), the baselines."""
    modes = _greedy_modes(cfg)
    learners = [*cfg.methods, *(row_name(t) for t in cfg.third_party)]
    methods = [m if greedy else sampled_name(m) for m in learners for greedy in modes]
    return [*methods, *cfg.baselines]


def third_party_job(cfg: ReproduceConfig, algorithm: str, scenario: str, seed: int) -> Job:
    """The training of a third-party learner: a "call" job of
    `safecav.experiments.third_party.train_run`, the harness's budget and training lanes."""
    name = f"{scenario}-{algorithm}-s{seed}"
    args = {
        "scenario": scenario,
        "algorithm": algorithm,
        "seed": seed,
        "frames": cfg.train_steps,
        "num_envs": cfg.train_num_envs,
        "env": dict(cfg.env),
    }
    spec = {"function": "safecav.experiments.third_party:train_run", "args": args}
    return Job(f"train-{name}", "call", f"runs/{name}", spec)


def _same_shapes(row: TestRow) -> bool:
    """Whether the test scenario has the training scenario's vehicle and agent counts."""
    test, model = SCENARIOS[row.scenario].config, SCENARIOS[row.model].config
    keys = ("num_cavs", "num_ucvs")
    return all(getattr(test, k, None) == getattr(model, k, None) for k in keys)


def _eval_spec(cfg: ReproduceConfig, row: TestRow, policy: str, seed: int, run: str | None):
    chosen = {"checkpoint": BEST_FILE} if run is not None and cfg.checkpoint == "validation" else {}
    return {
        **chosen,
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


def _learner_evals(
    cfg: ReproduceConfig, row: TestRow, seed: int, name: str, slug: str, train: Job
) -> list[Job]:
    """The test cells of one trained run in `row`: greedy, and sampled with `sampled`. A
    third-party run (a `call` job) is driven by its saved policy, with no validation pick."""
    jobs = []
    for greedy in _greedy_modes(cfg):
        spec = _eval_spec(cfg, row, name if greedy else sampled_name(name), seed, train.folder)
        if train.kind == "call":
            spec.pop("checkpoint", None)  # one policy file per run, no validation
            spec["third_party"] = train.spec["args"]["algorithm"]
        if not greedy:
            spec["greedy"] = False
        cell = slug if greedy else f"{slug}-sampled"
        jobs.append(
            Job(
                f"eval-{row.name}-{cell}-s{seed}",
                "eval",
                f"evals/{row.name}/{cell}-s{seed}",
                spec,
                (train.id,),
                (train.folder,),
            )
        )
    return jobs


def build_jobs(cfg: ReproduceConfig) -> list[Job]:
    """Every job of the harness, training runs first; ids and folders depend only on `cfg`."""
    jobs: list[Job] = []
    runs: dict[tuple[str, str, int], Job] = {}
    for scenario in TRAIN_SCENARIOS:
        for method in cfg.methods:
            for seed in range(cfg.seeds):
                runs[method, scenario, seed] = job = train_job(cfg, method, scenario, seed)
                jobs.append(job)
        for algorithm in cfg.third_party:
            for seed in range(cfg.seeds):
                job = third_party_job(cfg, algorithm, scenario, seed)
                runs[algorithm, scenario, seed] = job
                jobs.append(job)
    for row in TEST_ROWS:
        for seed in range(cfg.seeds):
            for method in cfg.methods:
                if row.shield_preset != "safecav" and METHODS[method]["shield"] == "off":
                    continue  # no shield, so no shield preset to compare
                run = runs[method, row.model, seed]
                jobs += _learner_evals(cfg, row, seed, method, method, run)
            for algorithm in cfg.third_party if _same_shapes(row) else ():
                run = runs[algorithm, row.model, seed]
                jobs += _learner_evals(cfg, row, seed, row_name(algorithm), algorithm, run)
            for policy in cfg.baselines:
                spec = _eval_spec(cfg, row, policy, seed, None)
                if policy == "planner":
                    if row.name not in cfg.planner_rows:
                        continue
                    if cfg.planner_episodes is not None:
                        spec["episodes"] = spec["num_envs"] = cfg.planner_episodes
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
def harness_dict(cfg: ReproduceConfig) -> dict[str, Any]:
    data = dataclasses.asdict(cfg)
    data["methods"], data["baselines"] = list(cfg.methods), list(cfg.baselines)
    data["third_party"], data["planner_rows"] = list(cfg.third_party), list(cfg.planner_rows)
    return data

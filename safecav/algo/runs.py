"""A training run's folder on disk and its checkpoints, read and written safely.

Run folder:
  config.json        the resolved TrainConfig
  metrics.csv        one row per training cycle (step, cycle, `METRIC_KEYS`)
  tb/                TensorBoard event files, x-axis in environment steps
  checkpoint.pt      the latest checkpoint (written to a temp file, then renamed)
  validation.csv     with `validate_every`: one row per validation (cycle, step, episodes,
                     collision-free rate, mean return) on the run's validation seed
  best.pt            the networks of the best validated checkpoint (`best_checkpoint`)
  evaluations/       `safecav evaluate --checkpoint RUN --save` results (one JSON each)

Checkpoints are loaded with `torch.load(..., weights_only=True)` (tensors and plain containers
only) and checked for their keys and layout version, so that a bad file is one clear error.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from safecav.algo.config import TrainConfig, model_config
from safecav.algo.trainer import Trainer
from safecav.config import ConfigError, read_json_object
from safecav.files import atomic_write_bytes
from safecav.models import PerAgent, build_model
from safecav.protocol import TEST_SEED_BASE

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE = "config.json", "metrics.csv", "checkpoint.pt"
VALIDATION_FILE, BEST_FILE = "validation.csv", "best.pt"
VALIDATION_COLUMNS = ("cycle", "step", "episodes", "collision_free_rate", "mean_return")
EVALUATIONS_DIR = "evaluations"

CHECKPOINT_FORMAT = 1
"""Layout version of checkpoint.pt; a checkpoint of another version is refused with a clear
error. Checkpoints written before the version was recorded have this layout."""
CHECKPOINT_KEYS = (
    "agents",
    "optimizer",
    "tracker",
    "dual",
    "gen",
    "torch_rng",
    "env",
    "graphs",
    "steps",
    "cycles",
    "num_agents",
    "num_actions",
)
"""What a checkpoint holds to continue its run bit for bit."""
POLICY_KEYS = ("agents", "num_agents", "num_actions")
"""What a checkpoint needs to drive its policy: the networks only (benchmarks/results keeps
such checkpoints of published runs)."""

METRIC_KEYS = (
    "charts/return",
    "charts/collision_free_rate",
    "charts/episodes",
    "charts/cost_return",
    "charts/lambda",
    "charts/constraint_violation",
    "charts/step_reward",
    "charts/step_cost",
    "charts/shield_interventions",
    "charts/epsilon",
    "losses/actor",
    "losses/critic",
    "losses/cost_critic",
    "losses/entropy",
    "consensus/param_spread",
    "perf/agent_steps_per_s",
)
"""Columns of metrics.csv after `step` and `cycle`, in order."""
HEADER = ("step", "cycle", *METRIC_KEYS)
"""The header row of metrics.csv."""


def save_checkpoint(trainer: Trainer, path: Path) -> None:
    """Everything needed to continue the run bit for bit, as tensors and plain containers."""
    env = trainer.env
    state = {
        "agents": trainer.agents.state_dict(),
        "optimizer": trainer.optimizer.state_dict(),
        "tracker": trainer.tracker.state_dict(),
        "dual": trainer.dual.state_dict(),
        "hold": trainer.hold.state_dict(),
        "value_norms": {
            "reward": trainer.reward_norm.state_dict(),
            "cost": trainer.cost_norm.state_dict(),
        },
        "gen": trainer.gen.get_state(),
        "torch_rng": torch.get_rng_state(),
        "env": env.state_dict(),
        "graphs": trainer.graphs.state_dict(),
        "steps": torch.tensor(trainer.steps),
        "cycles": torch.tensor(trainer.cycles),
        "num_agents": torch.tensor(env.num_agents),
        "num_actions": torch.tensor(env.num_actions),
        "format": torch.tensor(CHECKPOINT_FORMAT),
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def _load_agents(agents, state: dict, where: Path) -> None:
    """The checkpoint's networks into `agents`; ConfigError when their shapes do not fit
    (a run trained by a version of safecav with other observation features)."""
    try:
        agents.load_state_dict(state["agents"])
    except RuntimeError as err:
        detail = str(err).strip().splitlines()
        raise ConfigError(
            f"{where}: its networks do not fit this version of safecav (the observation or "
            f"model layout changed since it was trained; retrain it): {detail[-1].strip()}"
        ) from None


def read_checkpoint(
    path: Path, device: str = "cpu", keys: tuple[str, ...] = CHECKPOINT_KEYS
) -> dict[str, Any]:
    """The contents of checkpoint file `path`, loaded safely (tensors and plain containers
    only); a ConfigError naming the file for one that is missing, truncated, corrupt, not a
    safecav checkpoint (without every one of `keys`) or of another layout version."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such checkpoint file")
    try:
        state = torch.load(path, weights_only=True, map_location=device)
    # Any exception: arbitrary bytes reach torch's legacy unpickler, which then fails with
    # whatever the bytes trip (IndexError, KeyError, struct.error, ... as well as the zip
    # reader's RuntimeError); none of them means more than "not a readable checkpoint".
    except Exception as err:
        reason = str(err).strip().splitlines()
        reason = reason[0] if reason else type(err).__name__
        raise ConfigError(
            f"{path}: not a readable checkpoint (truncated or corrupt?): {reason[:160]}"
        ) from None
    if not isinstance(state, dict):
        raise ConfigError(f"{path}: not a safecav checkpoint (it holds a {type(state).__name__})")
    missing = [key for key in keys if key not in state]
    if missing:
        raise ConfigError(f"{path}: not a safecav checkpoint (no {', '.join(missing)})")
    version = state.get("format", torch.tensor(CHECKPOINT_FORMAT))
    if not isinstance(version, torch.Tensor) or version.numel() != 1:
        raise ConfigError(f"{path}: its format entry is not a version number")
    if int(version) != CHECKPOINT_FORMAT:
        raise ConfigError(
            f"{path}: checkpoint format {int(version)}, this version of safecav reads format "
            f"{CHECKPOINT_FORMAT}; use the safecav version that wrote it or retrain"
        )
    return state


def checkpoint_path(where: Path | str) -> Path:
    """The run folder of `where`, a run folder or the checkpoint.pt or best.pt inside one."""
    path = Path(where)
    if path.suffix == ".pt":
        if path.name not in (CHECKPOINT_FILE, BEST_FILE):
            raise ConfigError(
                f"{path}: a checkpoint must be a run folder's {CHECKPOINT_FILE} or {BEST_FILE}"
            )
        return path.parent
    return path


def policy_file(where: Path | str) -> Path:
    """The checkpoint file whose networks drive the policy of `where`: the file named, or a run
    folder's checkpoint.pt."""
    path = Path(where)
    return path if path.suffix == ".pt" else path / CHECKPOINT_FILE


def load_checkpoint(trainer: Trainer, path: Path) -> None:
    """Restore a Trainer built from the same config to the checkpoint's exact state."""
    state = read_checkpoint(path, trainer.cfg.device)
    _load_agents(trainer.agents, state, path)
    trainer.optimizer.load_state_dict(state["optimizer"])
    trainer.tracker.load_state_dict(state["tracker"])
    trainer.dual.load_state_dict(state["dual"])
    if "hold" in state:  # checkpoints from before held decisions have none (all decide)
        trainer.hold.load_state_dict(state["hold"])
    if trainer.cfg.value_norm:  # checkpoints from before value normalisation have no entry
        trainer.reward_norm.load_state_dict(state["value_norms"]["reward"])
        trainer.cost_norm.load_state_dict(state["value_norms"]["cost"])
    trainer.gen.set_state(state["gen"])
    torch.set_rng_state(state["torch_rng"])
    trainer.env.load_state_dict(state["env"])
    trainer.graphs.load_state_dict(state["graphs"], model_cfg=trainer.model_cfg)
    trainer.steps, trainer.cycles = int(state["steps"]), int(state["cycles"])
    trainer.obs, trainer.info = trainer.env.current()
    trainer.refresh_tokens()


def load_policy(run_dir: Path | str, device: str = "cpu"):
    """(TrainConfig, PerAgent, ModelConfig) of the trained agents in `run_dir` (a run folder:
    its checkpoint.pt; or its checkpoint.pt or best.pt)."""
    run, file = checkpoint_path(run_dir), policy_file(run_dir)
    if not (run / CONFIG_FILE).exists() or not file.exists():
        raise ConfigError(f"{run} is not a run folder with {CONFIG_FILE} and {file.name}")
    cfg = read_config(run)
    state = read_checkpoint(file, device, keys=POLICY_KEYS)
    mcfg = model_config(cfg, int(state["num_actions"]), int(state["num_agents"]))
    agents = PerAgent(build_model(mcfg), int(state["num_agents"])).to(device)
    _load_agents(agents, state, run)
    agents.eval()
    return cfg, agents, mcfg


def read_config(run: Path) -> TrainConfig:
    """The TrainConfig saved in the run folder `run` (a ConfigError if there is none)."""
    run = checkpoint_path(run)
    path = run / CONFIG_FILE
    if not path.is_file():
        raise ConfigError(f"{run} is not a run folder: it has no {CONFIG_FILE}")
    data = read_json_object(path, "the run's TrainConfig fields")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ConfigError(f"{path} has unknown keys {unknown}")
    try:
        cfg = TrainConfig(**data)
        cfg.validate()
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    except (TypeError, ValueError) as err:  # a value of the wrong type, e.g. "seed": "x"
        raise ConfigError(f"{path}: a field has a value of the wrong type ({err})") from None
    return cfg


def rewrite_metrics(path: Path, up_to_cycle: int) -> None:
    """Keep only rows of cycles <= `up_to_cycle` (after a resume), atomically."""
    if not path.exists():
        return
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    header, body = rows[0], rows[1:]
    keep = [r for r in body if r and int(r[1]) <= up_to_cycle]
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(header)
    writer.writerows(keep)
    atomic_write_bytes(path, out.getvalue().encode("utf-8"))


# --- validation ---------------------------------------------------------------------------------
def read_validation(run: Path | str) -> list[dict[str, float]]:
    """The rows of the run's validation.csv, oldest first ([] without one)."""
    path = Path(run) / VALIDATION_FILE
    if not path.exists():
        return []
    with path.open(newline="", encoding="utf-8") as f:
        return [
            {k: (int(v) if k in ("cycle", "step", "episodes") else float(v)) for k, v in r.items()}
            for r in csv.DictReader(f)
        ]


def best_row(rows: list[dict[str, float]]) -> dict[str, float] | None:
    """The validation that chooses the checkpoint: the highest collision-free rate, then the
    highest mean return, then the earliest."""
    if not rows:
        return None
    return max(rows, key=lambda r: (r["collision_free_rate"], r["mean_return"], -r["cycle"]))


def write_validation(run: Path, rows: list[dict[str, float]]) -> None:
    """Write validation.csv with `rows`, atomically."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=VALIDATION_COLUMNS)
    writer.writeheader()
    writer.writerows({k: r[k] for k in VALIDATION_COLUMNS} for r in rows)
    atomic_write_bytes(run / VALIDATION_FILE, out.getvalue().encode("utf-8"))


def save_best(run: Path) -> None:
    """Copy the networks of the run's checkpoint.pt (`POLICY_KEYS`, its cycle and format) to
    best.pt, atomically."""
    state = read_checkpoint(run / CHECKPOINT_FILE, keys=POLICY_KEYS)
    kept = {k: state[k] for k in (*POLICY_KEYS, "cycles", "steps", "format") if k in state}
    buf = io.BytesIO()
    torch.save(kept, buf)
    atomic_write_bytes(run / BEST_FILE, buf.getvalue())


def write_config(run: Path, cfg: TrainConfig) -> None:
    """Write `cfg` as the run's config.json (atomically)."""
    atomic_write_bytes(run / CONFIG_FILE, json.dumps(dataclasses.asdict(cfg), indent=2).encode())


def check_test_seed(run_dir: Path | str, cfg: TrainConfig, seed: int) -> None:
    """Refuse to evaluate the run in `run_dir` (trained with `cfg`) on episodes of `seed` unless
    `seed` is a test seed: test seeds start at TEST_SEED_BASE, training seeds lie below it,
    so a test episode (keyed by seed, lane, episode) can never be one the run trained on."""
    if seed < TEST_SEED_BASE:
        raise ConfigError(
            f"--seed {seed} is not a test seed for run {run_dir} (trained on seed {cfg.seed}): "
            f"seeds below {TEST_SEED_BASE} are training seeds, whose episodes a run may have "
            f"seen; use a test seed >= {TEST_SEED_BASE} (evaluate's default)"
        )


# --- metrics.csv ------------------------------------------------------------------------------
@dataclass
class Run:
    """One run folder: its config and the columns of its metrics.csv."""

    folder: Path
    config: dict[str, Any]
    steps: np.ndarray  # [cycles] int64, the `step` column
    values: dict[str, np.ndarray]  # metric -> [cycles] float64, NaN where the cell is empty
    present: dict[str, np.ndarray]  # metric -> [cycles] bool, False where the cell is empty
    unfinished_row: bool  # the last line had no line end and was left out


def read_metrics(
    run: Path,
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray], bool]:
    """(steps, values, present, unfinished last row) of run/metrics.csv; a ConfigError naming
    the file when it is missing, empty, has another header, ragged rows or non-numeric cells."""
    path = run / METRICS_FILE
    if not path.is_file():
        raise ConfigError(f"{run} has no {METRICS_FILE} (not a training run, or not started yet)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path} is not a text file: {err}") from None
    if not text.strip():
        raise ConfigError(f"{path} is empty: it has no header and no training cycles")
    # The trainer appends rows through a buffered file: while a run is still training, the
    # last line may be cut mid-row. csv.writer ends every row with a line end, so a last line
    # without one is such a cut, not data.
    unfinished = not text.endswith(("\n", "\r"))
    lines = text.splitlines(keepends=True)
    if unfinished and len(lines) > 1:
        lines = lines[:-1]
    try:
        rows = list(csv.reader(lines))
    except csv.Error as err:
        raise ConfigError(f"{path} is not a CSV file: {err}") from None
    header = rows[0]
    # A header of step, cycle and a subset of METRIC_KEYS in their order is read too (a run
    # whose metrics.csv was trimmed to the columns the figures use, benchmarks/results);
    # the metrics it lacks are empty.
    metrics = [c for c in METRIC_KEYS if c in header]
    if header != ["step", "cycle", *metrics]:
        extra = [c for c in header if c not in HEADER]
        # With an unknown column, the missing ones name what it may be a misspelling of.
        missing = [c for c in HEADER if c not in header] if extra else []
        detail = f"missing {missing}; " if missing else ""
        detail += f"unexpected {extra}" if extra else "the columns are in another order"
        raise ConfigError(
            f"{path} does not have the header safecav writes (step, cycle, then "
            f"METRIC_KEYS or some of them, in order): {detail}"
        )
    body = [(i, r) for i, r in enumerate(rows[1:], start=2) if r]  # blank lines hold no cycle
    if not body:
        raise ConfigError(f"{path} has a header but no training cycles yet")
    steps = np.empty(len(body), dtype=np.int64)
    cells = np.full((len(body), len(METRIC_KEYS)), np.nan)
    filled = np.zeros((len(body), len(METRIC_KEYS)), dtype=bool)
    column = [METRIC_KEYS.index(c) for c in metrics]  # the METRIC_KEYS index of each column
    for n, (line, row) in enumerate(body):
        if len(row) != len(header):
            raise ConfigError(f"{path} line {line}: {len(row)} cells, the header has {len(header)}")
        for col in (0, 1):
            try:
                value = int(row[col])
            except ValueError:
                raise ConfigError(
                    f"{path} line {line}: {HEADER[col]} must be an integer, got {row[col]!r}"
                ) from None
            if col == 0:
                steps[n] = value
        for j, cell in zip(column, row[2:], strict=True):
            if cell == "":
                continue
            try:
                cells[n, j] = float(cell)
            except ValueError:
                raise ConfigError(
                    f"{path} line {line}: {METRIC_KEYS[j]} is not a number: {cell!r}"
                ) from None
            filled[n, j] = True
    bad = np.nonzero(np.diff(steps) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise ConfigError(
            f"{path} line {body[i][0]}: step {int(steps[i])} does not follow step "
            f"{int(steps[i - 1])} (steps must increase from cycle to cycle)"
        )
    values = {k: cells[:, j] for j, k in enumerate(METRIC_KEYS)}
    present = {k: filled[:, j] for j, k in enumerate(METRIC_KEYS)}
    return steps, values, present, unfinished


def read_run(folder: Path | str) -> Run:
    """The run in `folder` (a ConfigError naming the folder or file if it is not one)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a run folder: no such directory")
    try:
        config = asdict(read_config(folder))
    except TypeError as err:  # a field of the wrong type, e.g. "total_steps": "many"
        raise ConfigError(f"{folder / CONFIG_FILE}: {err}") from None
    except ConfigError as err:
        # TrainConfig.validate names the field, not the file it was read from.
        if str(folder) in str(err):
            raise
        raise ConfigError(f"{folder / CONFIG_FILE}: {err}") from None
    steps, values, present, unfinished = read_metrics(folder)
    return Run(folder, config, steps, values, present, unfinished)

"""Training runs on disk: a run folder with config.json, metrics.csv, TensorBoard logs and
checkpoints written atomically, and `--resume` that continues an interrupted run exactly.

Run folder:
  config.json        the resolved TrainConfig
  metrics.csv        one row per training cycle (step, cycle, grouped metric keys)
  tb/                TensorBoard event files, x-axis in environment steps
  checkpoint.pt      the latest checkpoint (written to a temp file, then renamed)
  evaluations/       `safecav evaluate --checkpoint RUN --save` results (one JSON each)

A checkpoint is written every `checkpoint_every` cycles, every `checkpoint_minutes` of wall
time, at the end, and when the process gets SIGINT (Ctrl-C) or SIGTERM: the cycle under way is
finished first, then `train` raises `TrainingInterrupted`. `resume` continues from the last
checkpoint bit for bit. Rows of metrics.csv up to that checkpoint are kept; rows written after
it (only after a hard kill, e.g. SIGKILL or a power cut) are dropped, and the resumed run writes
the same cycles again with the same values (bar the measured `perf/agent_steps_per_s`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import torch

from safecav.algo.cmaa2c import TEST_SEED_BASE, TrainConfig, Trainer
from safecav.config import ConfigError, read_json_object
from safecav.runtime import set_threads

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE = "config.json", "metrics.csv", "checkpoint.pt"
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
PROGRESS_SECONDS = 30.0
"""Wall time [s] between plain-text progress lines when stdout is not a terminal."""


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM stopped `train` after a finished cycle and a checkpoint."""

    def __init__(self, run: Path, cycles: int, steps: int, signum: int):
        self.run, self.cycles, self.steps, self.signum = run, cycles, steps, signum
        name = signal.Signals(signum).name
        super().__init__(
            f"{name}: stopped after cycle {cycles} ({steps} transitions) with a checkpoint; "
            f"continue with: safecav train --resume {run}"
        )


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


def atomic_write_bytes(path: Path, data: bytes, overwrite: bool = True) -> None:
    """Write `data` to `path` through a temp file in the same folder and a rename; with
    `overwrite=False` a hard link instead, which fails (FileExistsError) if `path` exists, so
    a finished file is never replaced."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
    finally:
        if os.path.exists(tmp):  # after a link, or a failure
            os.unlink(tmp)


def save_checkpoint(trainer: Trainer, path: Path) -> None:
    """Everything needed to continue the run bit for bit, as tensors and plain containers."""
    env = trainer.env
    state = {
        "agents": trainer.agents.state_dict(),
        "optimizer": trainer.optimizer.state_dict(),
        "tracker": trainer.tracker.state_dict(),
        "dual": trainer.dual.state_dict(),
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


def read_checkpoint(path: Path, device: str = "cpu") -> dict[str, Any]:
    """The contents of checkpoint file `path`, loaded safely (tensors and plain containers
    only); a ConfigError naming the file for one that is missing, truncated, corrupt, not a
    safecav checkpoint or of another layout version."""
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
    missing = [key for key in CHECKPOINT_KEYS if key not in state]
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
    """The run folder of `where`, a run folder or the checkpoint.pt inside one."""
    path = Path(where)
    if path.suffix == ".pt":
        if path.name != CHECKPOINT_FILE:
            raise ConfigError(f"{path}: a checkpoint must be a run folder's {CHECKPOINT_FILE}")
        return path.parent
    return path


def load_checkpoint(trainer: Trainer, path: Path) -> None:
    """Restore a Trainer built from the same config to the checkpoint's exact state."""
    state = read_checkpoint(path, trainer.cfg.device)
    _load_agents(trainer.agents, state, path)
    trainer.optimizer.load_state_dict(state["optimizer"])
    trainer.tracker.load_state_dict(state["tracker"])
    trainer.dual.load_state_dict(state["dual"])
    trainer.gen.set_state(state["gen"])
    torch.set_rng_state(state["torch_rng"])
    trainer.env.load_state_dict(state["env"])
    trainer.graphs.load_state_dict(state["graphs"], model_cfg=trainer.model_cfg)
    trainer.steps, trainer.cycles = int(state["steps"]), int(state["cycles"])
    trainer.obs, trainer.info = trainer.env.current()
    trainer.refresh_tokens()


def load_policy(run_dir: Path | str, device: str = "cpu"):
    """(TrainConfig, PerAgent, ModelConfig) of the trained agents in `run_dir`."""
    from safecav.algo.cmaa2c import model_config
    from safecav.models import PerAgent, build_model

    run = checkpoint_path(run_dir)
    if not (run / CONFIG_FILE).exists() or not (run / CHECKPOINT_FILE).exists():
        raise ConfigError(f"{run} is not a run folder with {CONFIG_FILE} and {CHECKPOINT_FILE}")
    cfg = read_config(run)
    state = read_checkpoint(run / CHECKPOINT_FILE, device)
    mcfg = model_config(cfg, int(state["num_actions"]))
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


def _rewrite_metrics(path: Path, up_to_cycle: int) -> None:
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


class _StopRequests:
    """SIGINT / SIGTERM handlers for the training loop: the first signal asks the loop to stop
    after the cycle under way (and its checkpoint); a second SIGINT stops at once
    (KeyboardInterrupt), leaving the last checkpoint on disk as it was."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self) -> _StopRequests:
        # Signal handlers can only be set from the main thread; elsewhere (a harness worker
        # thread) the caller's own handling stays.
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _resume_config(saved: TrainConfig, cfg: TrainConfig) -> None:
    """Refuse to resume `saved` with `cfg` unless they differ only in what a resume may change
    (total_steps: train longer; threads: the result does not depend on them), naming every
    other key that differs."""
    free = {"total_steps", "threads", "checkpoint_minutes"}
    want, have = dataclasses.asdict(cfg), dataclasses.asdict(saved)
    differ = [key for key in want if key not in free and want[key] != have[key]]
    if differ:
        detail = "; ".join(f"{k}: the run has {have[k]!r}, given {want[k]!r}" for k in differ)
        raise ConfigError(f"--resume: the options differ from the run's {CONFIG_FILE}: {detail}")


def _progress_line(cfg, trainer: Trainer, total_cycles: int, metrics, shown: dict) -> str:
    """One plain-text progress line; `shown` holds the latest finished episodes' figures."""
    episodes = "no episode finished yet"
    if shown:
        episodes = f"return {shown['ret']}, collision-free {shown['cf']}"
    return (
        f"{cfg.method} cycle {trainer.cycles}/{total_cycles} ({trainer.steps} transitions): "
        f"{episodes}, lambda {metrics['charts/lambda']:.3f}, "
        f"{metrics['perf/agent_steps_per_s']:.0f} agent-steps/s"
    )


def train(
    cfg: TrainConfig,
    out: Path | str,
    resume: bool = False,
    progress: bool | None = None,
    stop_after_cycles: int | None = None,
    max_seconds: float | None = None,
) -> Trainer:
    """Train `cfg` into run folder `out` (or continue it with `resume`); returns the trainer.

    A folder that already holds a run is never overwritten: without `resume` it is an error;
    with `resume` a folder without a checkpoint is an error too (nothing to continue).
    `progress`: a tqdm bar on stderr (default: when stderr is a terminal); plain progress lines
    go to stdout every PROGRESS_SECONDS when stdout is not a terminal (a log file).
    `stop_after_cycles` ends this call early (as if killed right after a checkpoint);
    `max_seconds` ends it once that much wall time has passed (after a final checkpoint).
    SIGINT / SIGTERM: the cycle under way finishes, a checkpoint is written, then
    TrainingInterrupted is raised.
    """
    started = time.perf_counter()
    run = Path(out)
    if (run / CONFIG_FILE).exists() and not resume:
        raise FileExistsError(
            f"{run} already holds a run; pass --resume to continue it or choose another --out"
        )
    if resume:
        if not (run / CONFIG_FILE).exists():
            raise ConfigError(f"--resume: {run} holds no run ({CONFIG_FILE} missing)")
        _resume_config(read_config(run), cfg)
        if not (run / CHECKPOINT_FILE).exists():
            raise ConfigError(
                f"--resume: {run} has no {CHECKPOINT_FILE} (it stopped before its first "
                f"checkpoint), so there is nothing to continue; remove the folder or choose "
                f"another --out to start afresh"
            )
    cfg = dataclasses.replace(cfg, threads=set_threads(cfg.threads))  # recorded as run
    trainer = Trainer(cfg)  # first: a bad env or model key fails before the run folder is written
    run.mkdir(parents=True, exist_ok=True)
    if resume:
        load_checkpoint(trainer, run / CHECKPOINT_FILE)
        _rewrite_metrics(run / METRICS_FILE, trainer.cycles)
    atomic_write_bytes(run / CONFIG_FILE, json.dumps(dataclasses.asdict(cfg), indent=2).encode())
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(run / "tb"), purge_step=trainer.steps)
    new_csv = not (run / METRICS_FILE).exists()
    csv_file = (run / METRICS_FILE).open("a", newline="", encoding="utf-8")
    rows = csv.writer(csv_file)
    if new_csv:
        rows.writerow(["step", "cycle", *METRIC_KEYS])
    per_cycle = cfg.rollout_steps * cfg.num_envs
    total_cycles = -(-cfg.total_steps // per_cycle)
    show = sys.stderr.isatty() if progress is None else progress
    lines = progress is None and not sys.stdout.isatty()
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=total_cycles, initial=trainer.cycles, unit="cycle", desc=cfg.method)
    done_here, shown = 0, {}
    last_line = last_checkpoint = time.perf_counter()
    try:
        with _StopRequests() as stop:
            while trainer.cycles < total_cycles:
                t0 = time.perf_counter()
                metrics = trainer.cycle()
                now = time.perf_counter()
                metrics["perf/agent_steps_per_s"] = per_cycle * trainer.env.num_agents / (now - t0)
                rows.writerow(
                    [trainer.steps, trainer.cycles, *(metrics.get(k, "") for k in METRIC_KEYS)]
                )
                csv_file.flush()  # a row per cycle, visible to `tail -f` and `safecav compare`
                for key, value in metrics.items():
                    writer.add_scalar(key, value, trainer.steps)
                if "charts/return" in metrics:  # the latest finished episodes' (none: no nan)
                    shown = {
                        "ret": f"{metrics['charts/return']:.0f}",
                        "cf": f"{metrics['charts/collision_free_rate']:.2f}",
                    }
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        **shown,
                        lam=f"{metrics['charts/lambda']:.2f}",
                        sps=f"{metrics['perf/agent_steps_per_s']:.0f}",
                    )
                done_here += 1
                finished = trainer.cycles >= total_cycles
                if lines and (now - last_line >= PROGRESS_SECONDS or finished):
                    print(_progress_line(cfg, trainer, total_cycles, metrics, shown), flush=True)
                    last_line = now
                out_of_time = max_seconds is not None and now - started > max_seconds
                stopping = out_of_time or stop.signum is not None
                stopping |= stop_after_cycles is not None and done_here >= stop_after_cycles
                due = trainer.cycles % cfg.checkpoint_every == 0
                due |= now - last_checkpoint >= 60.0 * cfg.checkpoint_minutes
                if finished or stopping or due:
                    save_checkpoint(trainer, run / CHECKPOINT_FILE)
                    last_checkpoint = time.perf_counter()
                if stop.signum is not None:
                    raise TrainingInterrupted(run, trainer.cycles, trainer.steps, stop.signum)
                if stopping:
                    break
    finally:
        csv_file.close()
        writer.close()
        if bar is not None:
            bar.close()
    return trainer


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


def trained_policy(run_dir: Path | str, env, greedy: bool = True, seed: int = 0):
    """A policy (obs, info) -> actions of the agents trained in `run_dir`, for any env.

    Agents beyond the trained count use the mean of the trained agents' parameters. The
    policy keeps its own frame history and restarts it on lanes whose episode just ended.
    """
    from safecav.models import (
        FrameStack,
        build_graph,
        encoder_input,
        graph_config,
        masked_distribution,
    )

    _, agents, mcfg = load_policy(run_dir, device=str(env.device))
    if env.num_actions != mcfg.num_actions:
        raise ConfigError(
            f"the run was trained with {mcfg.num_actions} actions, env has {env.num_actions}"
        )
    # Each frame is encoded once, when it arrives, and its token reused over the T windows it
    # is in (as the trainer does), instead of encoding the whole window at every step.
    tokens = FrameStack(mcfg.num_frames, frame_dim=2)
    gen = torch.Generator(device=env.device).manual_seed(seed)
    first = [True]
    graph_cfg: list[Any] = [None]  # the env's slot counts are fixed: set on the first call

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:
        reset = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
        if first[0]:
            reset[:] = True
            first[0] = False
        if "final_index" in info:
            reset[info["final_index"]] = True
        with torch.no_grad():
            if graph_cfg[0] is None:
                graph_cfg[0] = graph_config(mcfg, obs)
            frame = encoder_input(mcfg, build_graph(obs, graph_cfg[0]))
            tokens.push({"tok": agents.call("encoder.encode_frames", frame)}, reset)
            logits, _, _ = agents.call("from_tokens", tokens.window()["tok"])
        safe = info.get("safe_actions", info["available_actions"])
        emergency = ~safe.any(-1)
        if greedy:
            masked = torch.where(safe, logits, torch.full_like(logits, -torch.inf))
            action = masked.argmax(-1)
        else:
            probs = masked_distribution(logits, safe, 0.0).probs
            action = torch.multinomial(probs.view(-1, probs.shape[-1]), 1, generator=gen)
            action = action.view(probs.shape[:-1])
        return torch.where(emergency, env.emergency_stop, action)

    return act

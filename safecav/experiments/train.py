"""Training runs on disk: a run folder with config.json, metrics.csv, TensorBoard logs and
checkpoints written atomically (the folder's layout: safecav/algo/runs.py), and `--resume`
that continues an interrupted run exactly.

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
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from safecav.algo.config import RESULT_NEUTRAL_FIELDS, TrainConfig
from safecav.algo.runs import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    METRIC_KEYS,
    METRICS_FILE,
    best_row,
    load_checkpoint,
    read_config,
    read_validation,
    rewrite_metrics,
    save_best,
    save_checkpoint,
    write_config,
    write_validation,
)
from safecav.algo.trainer import Trainer, run_env
from safecav.compiling import default_compile
from safecav.config import ConfigError
from safecav.experiments.evaluate import run_episodes
from safecav.policies import make_policy
from safecav.protocol import validation_seed
from safecav.runtime import freeze_again, set_threads

PROGRESS_SECONDS = 30.0
"""Wall time [s] between plain-text progress lines when stdout is not a terminal."""
VALIDATION_LANES = 100
"""Parallel episodes of a validation (at most; fixed, so that its episodes do not depend on
the run's B)."""


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM stopped `train` after a finished cycle and a checkpoint."""

    def __init__(self, run: Path, cycles: int, steps: int, signum: int):
        self.run, self.cycles, self.steps, self.signum = run, cycles, steps, signum
        name = signal.Signals(signum).name
        super().__init__(
            f"{name}: stopped after cycle {cycles} ({steps} transitions) with a checkpoint; "
            f"continue with: safecav train --resume {run}"
        )

    def __reduce__(self):
        # Picklable with its fields: a harness worker hands it to the harness's process.
        return type(self), (self.run, self.cycles, self.steps, self.signum)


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


def with_step_mode(cfg: TrainConfig, saved: TrainConfig | None = None) -> TrainConfig:
    """`cfg` with its step mode (the env key `compile`) set: as given, else the resumed run's
    (`saved`, where a run made before the default existed was eager), else the default of a
    new run of its length (`compiling.default_compile`). Recorded in config.json, so a resume
    or a second machine steps the run as it began."""
    if "compile" in cfg.env:
        return cfg
    if saved is not None:
        mode = bool(saved.env.get("compile", False))
    else:
        mode = default_compile(cfg.total_steps)
    return dataclasses.replace(cfg, env={**cfg.env, "compile": mode})


def _resume_config(saved: TrainConfig, cfg: TrainConfig) -> None:
    """Refuse to resume `saved` with `cfg` unless they differ only in what a resume may change
    (total_steps: train longer; RESULT_NEUTRAL_FIELDS: the result does not depend on them),
    naming every other key that differs."""
    free = {"total_steps", *RESULT_NEUTRAL_FIELDS}
    want, have = dataclasses.asdict(cfg), dataclasses.asdict(saved)
    differ = [key for key in want if key not in free and want[key] != have[key]]
    if differ:
        detail = "; ".join(f"{k}: the run has {have[k]!r}, given {want[k]!r}" for k in differ)
        raise ConfigError(f"--resume: the options differ from the run's {CONFIG_FILE}: {detail}")


def validate(run: Path, cfg: TrainConfig, cycle: int, step: int) -> dict[str, float]:
    """The greedy policy of the run's checkpoint.pt on `cfg.validate_episodes` episodes of its
    validation seed (its own env: the training is untouched), recorded as the row of `cycle`
    in validation.csv; best.pt becomes this checkpoint's networks when it is the best so far
    (`best_row`), written before the row, so that a crash in between redoes this validation
    on resume."""
    # Eager, as evaluations are (a validation is too short to win back the compilation of
    # its own batch size: 3-5 minutes the first time, docs/design.md "Step mode by default").
    eager = dataclasses.replace(cfg, env={**cfg.env, "compile": False})
    env = run_env(eager, min(cfg.validate_episodes, VALIDATION_LANES), validation_seed(cfg.seed))
    policy = make_policy(None, env, 0, checkpoint=run / CHECKPOINT_FILE)
    summary = run_episodes(env, policy, cfg.validate_episodes, progress=False).summary()
    row = {
        "cycle": cycle,
        "step": step,
        "episodes": summary["episodes"],
        "collision_free_rate": summary["collision_free_rate"],
        "mean_return": summary["mean_return"],
    }
    rows = [r for r in read_validation(run) if r["cycle"] < cycle] + [row]
    best = best_row(rows)
    if best is not None and best["cycle"] == cycle:
        save_best(run)
    write_validation(run, rows)
    return row


def _validation_due(cfg: TrainConfig, cycles: int) -> bool:
    return bool(cfg.validate_every) and cycles > 0 and cycles % cfg.validate_every == 0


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
        saved = read_config(run)
        saved = with_step_mode(saved, saved)  # recorded, or eager for a run from before
        cfg = with_step_mode(cfg, saved)
        _resume_config(saved, cfg)
        if not (run / CHECKPOINT_FILE).exists():
            raise ConfigError(
                f"--resume: {run} has no {CHECKPOINT_FILE} (it stopped before its first "
                f"checkpoint), so there is nothing to continue; remove the folder or choose "
                f"another --out to start afresh"
            )
    else:
        chosen = "compile" not in cfg.env
        cfg = with_step_mode(cfg)
        if chosen and cfg.env["compile"] and progress is not False:
            print(
                f"compiling the step: a run of {cfg.total_steps:,} transitions wins the "
                "compilation back (1-4 minutes the first time on a machine, seconds later); "
                "--set compile=false steps eagerly",
                flush=True,
            )
    cfg = dataclasses.replace(cfg, threads=set_threads(cfg.threads))  # recorded as run
    trainer = Trainer(cfg)  # first: a bad env or model key fails before the run folder is written
    run.mkdir(parents=True, exist_ok=True)
    if resume:
        load_checkpoint(trainer, run / CHECKPOINT_FILE)
        rewrite_metrics(run / METRICS_FILE, trainer.cycles)
        rows = read_validation(run)
        if any(r["cycle"] > trainer.cycles for r in rows):
            write_validation(run, [r for r in rows if r["cycle"] <= trainer.cycles])
        if _validation_due(cfg, trainer.cycles) and not any(
            r["cycle"] == trainer.cycles for r in rows
        ):  # stopped between its checkpoint and its validation
            validate(run, cfg, trainer.cycles, trainer.steps)
    write_config(run, cfg)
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
                if done_here == 0:
                    freeze_again()  # what the first cycle compiled and imported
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
                validating = _validation_due(cfg, trainer.cycles)
                due = trainer.cycles % cfg.checkpoint_every == 0 or validating
                due |= now - last_checkpoint >= 60.0 * cfg.checkpoint_minutes
                if finished or stopping or due:
                    save_checkpoint(trainer, run / CHECKPOINT_FILE)
                    last_checkpoint = time.perf_counter()
                if validating:
                    row = validate(run, cfg, trainer.cycles, trainer.steps)
                    writer.add_scalar("validation/return", row["mean_return"], trainer.steps)
                    writer.add_scalar(
                        "validation/collision_free_rate", row["collision_free_rate"], trainer.steps
                    )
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

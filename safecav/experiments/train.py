"""Training runs on disk: a run folder with config.json, metrics.csv, TensorBoard logs and
checkpoints written atomically, and `--resume` that continues a killed run exactly.

Run folder:
  config.json        the resolved TrainConfig
  metrics.csv        one row per training cycle (step, cycle, grouped metric keys)
  tb/                TensorBoard event files
  checkpoint.pt      the latest checkpoint (written to a temp file, then renamed)
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from safecav.algo.cmaa2c import TEST_SEED_BASE, TrainConfig, Trainer
from safecav.config import ConfigError

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE = "config.json", "metrics.csv", "checkpoint.pt"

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


def load_checkpoint(trainer: Trainer, path: Path) -> None:
    """Restore a Trainer built from the same config to the checkpoint's exact state."""
    state = torch.load(path, weights_only=True, map_location=trainer.cfg.device)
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

    run = Path(run_dir)
    if not (run / CONFIG_FILE).exists() or not (run / CHECKPOINT_FILE).exists():
        raise ConfigError(f"{run} is not a run folder with {CONFIG_FILE} and {CHECKPOINT_FILE}")
    cfg = read_config(run)
    state = torch.load(run / CHECKPOINT_FILE, weights_only=True, map_location=device)
    mcfg = model_config(cfg, int(state["num_actions"]))
    agents = PerAgent(build_model(mcfg), int(state["num_agents"])).to(device)
    _load_agents(agents, state, run)
    agents.eval()
    return cfg, agents, mcfg


def read_config(run: Path) -> TrainConfig:
    """The TrainConfig saved in the run folder `run` (a ConfigError if there is none)."""
    path = run / CONFIG_FILE
    if not path.is_file():
        raise ConfigError(f"{run} is not a run folder: it has no {CONFIG_FILE}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a JSON object of TrainConfig fields")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ConfigError(f"{run / CONFIG_FILE} has unknown keys {unknown}")
    cfg = TrainConfig(**data)
    cfg.validate()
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


def train(
    cfg: TrainConfig,
    out: Path | str,
    resume: bool = False,
    progress: bool | None = None,
    stop_after_cycles: int | None = None,
    max_seconds: float | None = None,
) -> Trainer:
    """Train `cfg` into run folder `out` (or continue it with `resume`); returns the trainer.

    A folder that already holds a run is never overwritten: without `resume` it is an error.
    `stop_after_cycles` ends this call early (as if killed right after a checkpoint);
    `max_seconds` ends it once that much wall time has passed (after a final checkpoint).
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
        if dataclasses.replace(saved, total_steps=cfg.total_steps) != cfg:
            raise ConfigError(f"--resume: the options differ from {run / CONFIG_FILE}")
    trainer = Trainer(cfg)  # first: a bad env or model key fails before the run folder is written
    run.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(run / CONFIG_FILE, json.dumps(dataclasses.asdict(cfg), indent=2).encode())
    if resume and (run / CHECKPOINT_FILE).exists():
        load_checkpoint(trainer, run / CHECKPOINT_FILE)
    _rewrite_metrics(run / METRICS_FILE, trainer.cycles)
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(run / "tb"), purge_step=trainer.cycles)
    new_csv = not (run / METRICS_FILE).exists()
    csv_file = (run / METRICS_FILE).open("a", newline="", encoding="utf-8")
    rows = csv.writer(csv_file)
    if new_csv:
        rows.writerow(["step", "cycle", *METRIC_KEYS])
    per_cycle = cfg.rollout_steps * cfg.num_envs
    total_cycles = -(-cfg.total_steps // per_cycle)
    show = sys.stderr.isatty() if progress is None else progress
    bar = None
    if show:
        from tqdm import tqdm

        bar = tqdm(total=total_cycles, initial=trainer.cycles, unit="cycle", desc=cfg.method)
    done_here = 0
    try:
        while trainer.cycles < total_cycles:
            t0 = time.perf_counter()
            metrics = trainer.cycle()
            metrics["perf/agent_steps_per_s"] = (
                per_cycle * trainer.env.num_agents / (time.perf_counter() - t0)
            )
            rows.writerow(
                [trainer.steps, trainer.cycles, *(metrics.get(k, "") for k in METRIC_KEYS)]
            )
            for key, value in metrics.items():
                writer.add_scalar(key, value, trainer.cycles)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    ret=f"{metrics.get('charts/return', float('nan')):.0f}",
                    cf=f"{metrics.get('charts/collision_free_rate', float('nan')):.2f}",
                    lam=f"{metrics['charts/lambda']:.2f}",
                    sps=f"{metrics['perf/agent_steps_per_s']:.0f}",
                )
            done_here += 1
            out_of_time = max_seconds is not None and time.perf_counter() - started > max_seconds
            last = trainer.cycles >= total_cycles or out_of_time
            if last or trainer.cycles % cfg.checkpoint_every == 0:
                csv_file.flush()
                save_checkpoint(trainer, run / CHECKPOINT_FILE)
            if out_of_time or (stop_after_cycles is not None and done_here >= stop_after_cycles):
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

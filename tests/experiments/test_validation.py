"""Choosing the tested checkpoint on validation seeds: a run validates its checkpoints on
episodes that are neither trained on nor tested, keeps the best as best.pt, trains exactly as
it would without, and resumes its validations exactly."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from safecav.algo.config import method_config
from safecav.algo.runs import (
    BEST_FILE,
    CHECKPOINT_FILE,
    METRICS_FILE,
    best_row,
    read_checkpoint,
    read_validation,
)
from safecav.config import ConfigError
from safecav.experiments.cli import main
from safecav.experiments.train import train
from safecav.protocol import TEST_SEED_BASE, VALIDATION_SEED_BASE, validation_seed

CYCLE = 8 * 16  # transitions per cycle (num_envs 8, rollout_steps 16)


def _cfg(**kw):
    base = dict(
        scenario="highway",
        num_envs=8,
        total_steps=CYCLE * 4,
        checkpoint_every=3,
        validate_every=2,
        validate_episodes=4,
    )
    return method_config("gt-ca2c", **{**base, **kw})


def _metrics(run: Path) -> list[dict]:
    with (run / METRICS_FILE).open(newline="") as f:
        return [
            {k: v for k, v in r.items() if k != "perf/agent_steps_per_s"} for r in csv.DictReader(f)
        ]


def _agents(path: Path) -> dict[str, torch.Tensor]:
    return read_checkpoint(path, keys=("agents",))["agents"]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def validated(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "validated"
    train(_cfg(), run, progress=False)
    return run


def test_validations_are_recorded_and_the_best_is_kept(validated):
    rows = read_validation(validated)
    assert [r["cycle"] for r in rows] == [2, 4]  # every validate_every cycles
    assert all(r["episodes"] == 4 for r in rows)
    best = read_checkpoint(validated / BEST_FILE, keys=("agents", "cycles"))
    assert int(best["cycles"]) == best_row(rows)["cycle"]
    # A validation checkpoints first (cycle 2 is not a multiple of checkpoint_every = 3), so
    # best.pt holds the networks the row measured: at cycle 4 the run's last checkpoint.
    if best_row(rows)["cycle"] == 4:
        assert _same(best["agents"], _agents(validated / CHECKPOINT_FILE))


def test_the_run_trains_exactly_as_without_validation(validated, tmp_path):
    plain = tmp_path / "plain"
    train(_cfg(validate_every=0), plain, progress=False)
    assert _metrics(plain) == _metrics(validated)
    assert _same(_agents(plain / CHECKPOINT_FILE), _agents(validated / CHECKPOINT_FILE))
    assert not (plain / BEST_FILE).exists() and read_validation(plain) == []


def test_a_resumed_run_validates_as_an_uninterrupted_one(validated, tmp_path):
    cut = tmp_path / "cut"
    train(_cfg(), cut, progress=False, stop_after_cycles=2)  # stops at a validation cycle
    assert [r["cycle"] for r in read_validation(cut)] == [2]
    # A crash between the checkpoint of cycle 2 and its validation: the resume redoes it.
    (cut / "validation.csv").unlink()
    train(_cfg(), cut, resume=True, progress=False)
    assert read_validation(cut) == read_validation(validated)
    assert _same(_agents(cut / BEST_FILE), _agents(validated / BEST_FILE))


def test_best_pt_drives_evaluate_and_validation_seeds_are_protected(validated, capsys):
    argv = ["evaluate", "--checkpoint", str(validated / BEST_FILE), "--episodes", "2"]
    assert main([*argv, "--num-envs", "2"]) == 0, capsys.readouterr().err
    assert main([*argv, "--seed", str(validation_seed(0))]) == 2
    assert "not a test seed" in capsys.readouterr().err
    assert VALIDATION_SEED_BASE < TEST_SEED_BASE
    with pytest.raises(ConfigError, match=r"seed: a training seed in \[0, 500000\)"):
        _cfg(seed=VALIDATION_SEED_BASE).validate()
    with pytest.raises(ConfigError, match="validate_every"):
        _cfg(validate_every=-1).validate()
    with pytest.raises(ConfigError, match="validate_episodes"):
        _cfg(validate_episodes=0).validate()
    with pytest.raises(ValueError, match="training seed"):
        validation_seed(VALIDATION_SEED_BASE)


def test_a_harness_cell_drives_the_file_its_spec_names(validated, tmp_path):
    """An eval job with "checkpoint": "best.pt" loads best.pt (a corrupt one is named)."""
    import shutil

    from safecav.experiments.harness.jobs import Job, run_job

    root = tmp_path / "root"
    shutil.copytree(validated, root / "runs" / "r")
    spec = {
        "policy": None,
        "run": "runs/r",
        "checkpoint": BEST_FILE,
        "scenario": "highway",
        "comm": True,
        "shield": "mask",
        "shield_preset": "safecav",
        "seed": TEST_SEED_BASE,
        "num_envs": 2,
        "episodes": 2,
        "env": {},
    }
    assert run_job(Job("e", "eval", "evals/e", spec), root, threads=1)["summary"]["episodes"] == 2
    (root / "runs" / "r" / BEST_FILE).write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="best.pt: not a readable checkpoint"):
        run_job(Job("f", "eval", "evals/f", spec), root, threads=1)

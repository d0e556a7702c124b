"""The step mode a training run takes without being asked: compiled when the run is long
enough to win back the compilation, eager otherwise, recorded in config.json and kept by a
resume; evaluation steps eagerly unless asked."""

from __future__ import annotations

import json

import pytest

from safecav import compiling
from safecav.algo.config import method_config
from safecav.algo.runs import read_config
from safecav.config import ConfigError
from safecav.experiments import commands
from safecav.experiments.cli import main
from safecav.experiments.harness.protocol import PRESETS
from safecav.experiments.train import train, with_step_mode

CYCLE = 8 * 16  # transitions per cycle (num_envs 8, rollout_steps 16)


def _cfg(**kw):
    base = dict(scenario="highway", num_envs=8, total_steps=CYCLE * 2, checkpoint_every=1)
    return method_config("gt-ca2c", **{**base, **kw})


def test_a_run_compiles_by_default_only_when_long_enough_and_a_compiler_is_there(monkeypatch):
    monkeypatch.setattr(compiling, "compiler_works", lambda: True)
    long = compiling.TRAIN_COMPILE_MIN_STEPS
    assert with_step_mode(_cfg(total_steps=long)).env == {"compile": True}
    assert with_step_mode(_cfg(total_steps=long - 1)).env == {"compile": False}
    given = _cfg(total_steps=long, env={"compile": False, "horizon": 12.0})
    assert with_step_mode(given).env == {"compile": False, "horizon": 12.0}  # as given
    monkeypatch.setattr(compiling, "compiler_works", lambda: False)
    assert with_step_mode(_cfg(total_steps=long)).env == {"compile": False}


def test_the_quick_preset_trains_eagerly_and_the_paper_preset_compiles(monkeypatch):
    """The quick preset's tables stay those of the eager step (docs/results.md); the paper
    preset's runs are long enough for the compilation to pay for itself."""
    monkeypatch.setattr(compiling, "compiler_works", lambda: True)
    assert not compiling.default_compile(PRESETS["quick"]["train_steps"])
    assert compiling.default_compile(PRESETS["paper"]["train_steps"])


def test_the_step_mode_is_recorded_and_a_resume_keeps_it(tmp_path, monkeypatch):
    run = tmp_path / "run"
    train(_cfg(), run, progress=False, stop_after_cycles=1)
    assert read_config(run).env == {"compile": False}  # a short run: eager, written down
    # Were the run new now, it would compile; resumed, it steps as it began.
    monkeypatch.setattr(compiling, "TRAIN_COMPILE_MIN_STEPS", 1)
    monkeypatch.setattr(compiling, "compiler_works", lambda: True)
    trainer = train(_cfg(), run, resume=True, progress=False)
    assert trainer.cycles == 2 and not trainer.env.compiled
    assert read_config(run).env == {"compile": False}


def test_a_run_from_before_the_default_resumes_eagerly_and_a_change_is_refused(
    tmp_path, monkeypatch
):
    run = tmp_path / "run"
    train(_cfg(), run, progress=False, stop_after_cycles=1)
    saved = json.loads((run / "config.json").read_text())
    saved["env"] = {}  # as runs were written before the step mode was recorded
    (run / "config.json").write_text(json.dumps(saved))
    monkeypatch.setattr(compiling, "TRAIN_COMPILE_MIN_STEPS", 1)
    monkeypatch.setattr(compiling, "compiler_works", lambda: True)
    with pytest.raises(ConfigError, match=r"env: the run has \{'compile': False\}"):
        train(_cfg(env={"compile": True}), run, resume=True, progress=False)
    trainer = train(_cfg(), run, resume=True, progress=False)
    assert trainer.cycles == 2 and not trainer.env.compiled


def test_evaluate_does_not_take_the_training_step_mode(tmp_path, monkeypatch):
    run = tmp_path / "run"
    train(_cfg(env={"horizon": 12.0}), run, progress=False, stop_after_cycles=1)
    saved = json.loads((run / "config.json").read_text())
    saved["env"]["compile"] = True  # a run trained compiled
    (run / "config.json").write_text(json.dumps(saved))
    built = []
    real_make = commands.make

    def make(*args, **kwargs):
        built.append(kwargs)
        return real_make(*args, **kwargs)

    monkeypatch.setattr(commands, "make", make)
    assert main(["evaluate", "--checkpoint", str(run), "--episodes", "2", "--num-envs", "2"]) == 0
    assert built and built[0]["horizon"] == 12.0  # the run's scenario settings are kept
    assert "compile" not in built[0]
    assert main(["evaluate", "--checkpoint", str(run), "--episodes", "1", "--num-envs", "1",
                 "--set", "compile=false"]) == 0  # fmt: skip
    assert built[-1]["compile"] is False  # asked for: given


def test_a_compiled_run_validates_on_the_eager_step(tmp_path, monkeypatch):
    import dataclasses

    from safecav.experiments import train as train_module

    run = tmp_path / "run"
    cfg = _cfg(validate_episodes=2)
    train(cfg, run, progress=False, stop_after_cycles=1)
    built = []
    real_run_env = train_module.run_env

    def run_env(c, num_envs, seed):
        built.append(dict(c.env))
        return real_run_env(c, num_envs, seed)

    monkeypatch.setattr(train_module, "run_env", run_env)
    compiled = dataclasses.replace(cfg, env={"compile": True})
    row = train_module.validate(run, compiled, 1, CYCLE)
    assert built == [{"compile": False}] and row["episodes"] == 2


def test_a_toolchain_that_fails_to_compile_means_eager(monkeypatch):
    import torch

    def broken(*args, **kwargs):
        raise RuntimeError("inductor: Python.h: No such file or directory")

    compiling.compiler_works.cache_clear()
    monkeypatch.setattr(compiling, "compiler_available", lambda: True)
    monkeypatch.setattr(torch, "compile", broken)
    try:
        assert not compiling.compiler_works()
        assert not compiling.default_compile(compiling.TRAIN_COMPILE_MIN_STEPS)
    finally:
        compiling.compiler_works.cache_clear()

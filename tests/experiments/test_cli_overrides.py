"""`--set KEY=VALUE` and `--shield-preset` of the CLI commands that build an env."""

import json

import pytest

import safecav
from safecav.algo import trainer
from safecav.experiments import commands
from safecav.experiments.cli import main

FAST = ["--scenario", "highway", "--episodes", "2", "--num-envs", "2", "--set", "horizon=1.0"]


@pytest.fixture
def made(monkeypatch):
    """Every env safecav.make builds, with the keyword arguments it was called with."""
    calls = []
    real = safecav.make

    def make(*args, **kwargs):
        env = real(*args, **kwargs)
        calls.append((kwargs, env))
        return env

    # every command builds its env through safecav.envs.factory.make (imported by name)
    monkeypatch.setattr(commands, "make", make)
    monkeypatch.setattr(trainer, "make", make)
    return calls


def _train(out, *extra):
    base = ["train", "--scenario", "highway", "--method", "gt-ca2c", "--steps", "1"]
    return main([*base, "--num-envs", "2", "--out", str(out), "--set", "horizon=1.0", *extra])


def test_shield_key_reaches_the_env(made, capsys):
    args = ["evaluate", *FAST, "--shield", "mask", "--set", "c1=0.7", "--set", "phantoms=false"]
    assert main([*args, "--json"]) == 0
    ((kwargs, env),) = made
    assert kwargs["c1"] == 0.7 and kwargs["phantoms"] is False
    assert env.shield.config.c1 == 0.7 and env.shield.config.phantoms is False
    out = json.loads(capsys.readouterr().out)
    assert out["overrides"] == {"horizon": 1.0, "c1": 0.7, "phantoms": False}
    assert out["shield_preset"] == "safecav"


def test_world_and_scenario_keys_reach_the_env(made, tmp_path, capsys):
    assert main(["evaluate", *FAST, "--set", "k=4", "--set", "num_ucvs=1"]) == 0
    ((_, env),) = made
    assert env.config.horizon == 1.0 and env.config.k == 4 and env.num_actions == 8
    assert env.scenario.config.num_ucvs == 1
    png = tmp_path / "scene.png"
    args = ["render", "--scenario", "highway", "--out", str(png), "--set", "sensor_range=30"]
    assert main(args) == 0 and png.exists()
    assert made[-1][1].config.sensor_range == 30


def test_training_keys_reach_config_json_and_env_keys_the_env(made, tmp_path, capsys):
    run = tmp_path / "run"
    opts = ["--set", "zeta=5", "--set", "c1=0.7", "--shield-preset", "paper"]
    assert _train(run, *opts) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["zeta"] == 5 and cfg["shield_preset"] == "paper"
    assert cfg["env"] == {"horizon": 1.0, "c1": 0.7, "compile": False}  # short: eager
    ((kwargs, env),) = made
    assert kwargs["shield_preset"] == "paper" and "zeta" not in kwargs
    assert env.config.horizon == 1.0
    assert env.shield.config.c1 == 0.7 and env.shield.config.phantoms is False  # paper preset
    assert _train(run, *opts, "--resume") == 0  # the same options continue the run
    capsys.readouterr()
    assert _train(run, "--set", "zeta=5", "--set", "c1=0.8", "--resume") == 2
    assert "differ" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["evaluate", "train", "render"])
def test_misspelt_key_exits_2_listing_the_valid_keys(command, tmp_path, capsys):
    args = {
        "evaluate": ["evaluate", *FAST],
        "train": ["train", "--scenario", "highway", "--method", "gt-ca2c"],
        "render": ["render", "--scenario", "highway"],
    }[command]
    out = tmp_path / ("scene.png" if command == "render" else "run")
    extra = [] if command == "evaluate" else ["--out", str(out)]
    assert main([*args, *extra, "--set", "horizn=15"]) == 2
    err = capsys.readouterr().err
    assert "horizn" in err and "valid keys" in err and "Traceback" not in err
    for key in ("horizon", "num_cavs", "c1", "drift_time"):  # world, scenario, shield keys
        assert key in err
    assert ("zeta" in err) == (command == "train")
    assert not out.exists()


def test_value_that_is_not_json_is_a_string(monkeypatch):
    seen = {}

    class Made(Exception):
        pass

    def make(*args, **kwargs):
        seen.update(kwargs)
        raise Made

    monkeypatch.setattr(commands, "make", make)
    items = ["horizon=fast", "hazard=false", "num_cavs=2", "brake_band=[0, 0.4]", "c2=a=b"]
    with pytest.raises(Made):
        main(["evaluate", "--scenario", "highway", *(x for i in items for x in ("--set", i))])
    assert seen["horizon"] == "fast" and seen["c2"] == "a=b"
    assert seen["hazard"] is False and seen["num_cavs"] == 2 and seen["brake_band"] == [0, 0.4]


def test_shield_preset_paper_reaches_make(made, capsys):
    assert main(["evaluate", *FAST, "--shield", "mask", "--shield-preset", "paper"]) == 0
    ((kwargs, env),) = made
    assert kwargs["shield_preset"] == "paper" and env.shield.config.phantoms is False
    assert "shield mask (paper preset)" in capsys.readouterr().out
    assert main(["evaluate", *FAST, "--shield", "mask", "--json"]) == 0
    assert made[-1][0]["shield_preset"] == "safecav"
    assert json.loads(capsys.readouterr().out)["shield_preset"] == "safecav"


def test_duplicate_key_is_an_error(made, capsys):
    assert main(["evaluate", *FAST, "--set", "horizon=2.0"]) == 2
    assert "'horizon' given twice" in capsys.readouterr().err
    assert not made


def test_item_without_equals_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--scenario", "highway", "--set", "horizon"])
    assert exit_.value.code == 2
    assert "argument --set: expected KEY=VALUE" in capsys.readouterr().err


def test_shield_key_or_preset_with_shield_off_is_a_clear_error(capsys):
    assert main(["evaluate", *FAST, "--set", "c1=0.7"]) == 2
    assert "['c1'] given with shield='off'" in capsys.readouterr().err
    assert main(["evaluate", *FAST, "--shield-preset", "paper"]) == 2
    assert "shield_preset='paper' given with shield='off'" in capsys.readouterr().err


def test_train_keys_with_an_option_of_their_own_are_refused(tmp_path, capsys):
    assert _train(tmp_path / "run", "--set", "seed=3") == 2
    assert "use --seed" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_compile_is_a_set_key_of_the_env_and_is_checked(tmp_path, capsys):
    from safecav.experiments.overrides import split_overrides

    train, env = split_overrides([("compile", True), ("lr", 0.001)], "highway", train=True)
    assert env == {"compile": True} and train == {"lr": 0.001}
    with pytest.raises(ValueError, match="compile must be True or False"):
        safecav.make("highway", **split_overrides([("compile", "maybe")], "highway")[1])
    assert _train(tmp_path / "run", "--set", "compile=maybe") == 2
    assert "compile must be True or False, got 'maybe'" in capsys.readouterr().err

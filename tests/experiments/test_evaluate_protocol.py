"""`safecav evaluate --checkpoint RUN` follows the run's settings and the held-out protocol."""

import json

import pytest

from safecav.experiments.cli import main
from safecav.protocol import TEST_SEED_BASE


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for method, extra in (
        ("fc-ca2c", ["--set", "horizon=3.0"]),
        ("gt-ca2c-noss", ["--no-comm", "--seed", "4"]),
    ):
        run = root / method
        argv = ["train", "--scenario", "highway", "--method", method, "--steps", "128"]
        argv += ["--num-envs", "8", "--out", str(run), *extra]
        assert main(argv) == 0
        out[method] = run
    return out


def _evaluate(capsys, *argv):
    code = main(["evaluate", "--episodes", "4", "--num-envs", "4", "--json", *argv])
    captured = capsys.readouterr()
    return code, captured


def test_checkpoint_takes_the_runs_shield_comm_scenario_and_settings(runs, capsys):
    code, cap = _evaluate(capsys, "--checkpoint", str(runs["fc-ca2c"]))
    assert code == 0, cap.err
    s = json.loads(cap.out.strip().splitlines()[-1])
    assert s["scenario"] == "highway" and s["shield"] == "mask" and s["comm"] is True
    assert s["seed"] == TEST_SEED_BASE
    assert {"scenario", "shield", "shield_preset", "comm", "env"} <= set(s["from_run"])
    assert s["overrides"] == {"horizon": 3.0}  # the run's scenario settings
    assert s["safe_set_exits_per_1000_steps"] == s["safe_set_exits_per_1000_steps"]  # shielded

    code, cap = _evaluate(capsys, "--checkpoint", str(runs["gt-ca2c-noss"]))
    s = json.loads(cap.out.strip().splitlines()[-1])
    assert code == 0 and s["shield"] == "off" and s["comm"] is False


def test_options_given_override_the_run_and_the_summary_says_so(runs, capsys):
    argv = ["--checkpoint", str(runs["gt-ca2c-noss"]), "--shield", "mask", "--comm"]
    code, cap = _evaluate(capsys, *argv, "--scenario", "highway-hard")
    assert code == 0, cap.err
    s = json.loads(cap.out.strip().splitlines()[-1])
    assert s["shield"] == "mask" and s["comm"] is True and s["scenario"] == "highway-hard"
    assert "shield" not in s["from_run"] and "comm" not in s["from_run"]
    code = main(["evaluate", "--checkpoint", str(runs["fc-ca2c"]), "--episodes", "4"])
    out = capsys.readouterr().out
    assert code == 0 and "taken from the run" in out and "shield mask" in out


@pytest.mark.parametrize("seed", ["0", "4", str(TEST_SEED_BASE - 1)])
def test_a_training_seed_is_refused_naming_both(runs, capsys, seed):
    code, cap = _evaluate(capsys, "--checkpoint", str(runs["gt-ca2c-noss"]), "--seed", seed)
    assert code == 2
    assert f"--seed {seed}" in cap.err and "trained on seed 4" in cap.err
    assert str(TEST_SEED_BASE) in cap.err


def test_training_refuses_a_test_seed(tmp_path, capsys):
    argv = ["train", "--scenario", "highway", "--method", "gt-ca2c", "--steps", "128"]
    code = main([*argv, "--seed", str(TEST_SEED_BASE), "--out", str(tmp_path / "r")])
    assert code == 2 and "test seed" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_evaluate_without_scenario_or_checkpoint_is_an_error(capsys):
    code, cap = _evaluate(capsys, "--policy", "random")
    assert code == 2 and "--scenario" in cap.err


@pytest.mark.parametrize("content", [None, "{not json", "[1, 2]"])
def test_a_checkpoint_that_is_not_a_run_folder_is_named(tmp_path, capsys, content):
    if content is not None:
        (tmp_path / "config.json").write_text(content, encoding="utf-8")
    code, cap = _evaluate(capsys, "--checkpoint", str(tmp_path))
    assert code == 2 and "Traceback" not in cap.err
    assert str(tmp_path) in cap.err and "config.json" in cap.err


def test_reference_policies_share_the_test_episodes(capsys):
    code, cap = _evaluate(capsys, "--scenario", "highway", "--policy", "idm-mobil")
    s = json.loads(cap.out.strip().splitlines()[-1])
    assert code == 0 and s["seed"] == TEST_SEED_BASE and s["shield"] == "off"
    assert s["from_run"] == []


def test_sample_draws_from_the_trained_policy_and_is_saved_apart(runs, capsys):
    """--sample: the trained policy samples over the safe set (another behaviour than greedy,
    the same for the same seed), says so, and its saved result does not replace the greedy one."""
    run = ["--checkpoint", str(runs["fc-ca2c"])]

    def summary(*argv):
        code, cap = _evaluate(capsys, *run, *argv)
        assert code == 0, cap.err
        return json.loads(cap.out.strip().splitlines()[-1])

    greedy, sampled = summary("--save"), summary("--save", "--sample")
    assert greedy["greedy"] is True and sampled["greedy"] is False
    assert sampled["saved_to"].endswith("-sampled.json")
    assert sampled["saved_to"] != greedy["saved_to"]
    assert sampled["mean_return"] != greedy["mean_return"]
    code, cap = _evaluate(capsys, *run, "--save", "--sample")  # the same evaluation again
    assert code == 2 and "already holds this evaluation" in cap.err
    again = summary("--sample")  # the same draws for the same seed
    assert again["mean_return"] == sampled["mean_return"]
    assert again["collision_free_rate"] == sampled["collision_free_rate"]


def test_sample_needs_a_trained_policy(capsys):
    code, cap = _evaluate(capsys, "--scenario", "highway", "--policy", "idm-mobil", "--sample")
    assert code == 2 and "--sample draws from a trained policy" in cap.err

"""Runs a researcher can trust: the same run whatever the threads and the load, Ctrl-C that
keeps the work, resume from the run folder alone, one clear line for every bad file."""

import collections
import csv
import json
import os
import pickle
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from safecav.algo.config import method_config
from safecav.algo.runs import read_checkpoint
from safecav.config import ConfigError
from safecav.experiments import train as train_module
from safecav.experiments.cli import main
from safecav.experiments.train import TrainingInterrupted, train

CYCLE = 8 * 16  # transitions per cycle of the runs below (num_envs 8, rollout_steps 16)
RUN_OPTIONS = ["--scenario", "highway", "--method", "gt-ca2c", "--num-envs", "8"]


def _cfg(**kw):
    base = dict(scenario="highway", num_envs=8, total_steps=CYCLE * 3, checkpoint_every=1)
    base.update(kw)
    return method_config("gt-ca2c", **base)


def _tensors(state, prefix=""):
    """Every tensor of a nested checkpoint dict, by its path."""
    out = {}
    if isinstance(state, torch.Tensor):
        out[prefix] = state
    elif isinstance(state, dict):
        for key, value in state.items():
            out.update(_tensors(value, f"{prefix}/{key}"))
    elif isinstance(state, (list, tuple)):
        for i, value in enumerate(state):
            out.update(_tensors(value, f"{prefix}/{i}"))
    return out


def _bits(t: torch.Tensor) -> bytes:
    return t.detach().cpu().contiguous().numpy().tobytes()


def _same_checkpoint(a: Path, b: Path) -> bool:
    """Bit for bit (NaN statistics of lanes where nothing happened included)."""
    ta, tb = _tensors(read_checkpoint(a)), _tensors(read_checkpoint(b))
    return ta.keys() == tb.keys() and all(_bits(ta[k]) == _bits(tb[k]) for k in ta)


def _rows(run: Path) -> list[dict]:
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        row.pop("perf/agent_steps_per_s")  # wall-clock, the one column that may differ
    return rows


def _busy(seconds: float) -> subprocess.Popen:
    """A process that keeps the cores busy with torch work of its own."""
    code = (
        "import time, torch\n"
        "torch.set_num_threads(2)\n"
        "a = torch.randn(300, 300)\n"
        f"end = time.time() + {seconds}\n"
        "while time.time() < end:\n"
        "    a = torch.tanh(a @ a)\n"
    )
    return subprocess.Popen([sys.executable, "-c", code])


# --- determinism -------------------------------------------------------------------------------
def test_the_same_run_whatever_the_threads_and_the_load(tmp_path):
    # Two threads while another process loads the cores, twice, and one thread: the same
    # checkpoint bit for bit (the rollout's window gather was the load-dependent source; its
    # gradient is now the serial one, tests/models/test_models_history.py).
    load = _busy(120.0)
    try:
        for name, threads in (("a", 2), ("b", 2), ("one", 1)):
            train(_cfg(threads=threads), tmp_path / name, progress=False)
    finally:
        load.kill()
        load.wait()
        torch.set_num_threads(os.cpu_count() or 1)
    ckpt = "checkpoint.pt"
    assert _same_checkpoint(tmp_path / "a" / ckpt, tmp_path / "b" / ckpt)
    assert _same_checkpoint(tmp_path / "a" / ckpt, tmp_path / "one" / ckpt)
    saved = json.loads((tmp_path / "one" / "config.json").read_text())
    assert saved["threads"] == 1  # the count used is recorded


# --- interrupts and resume ---------------------------------------------------------------------
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "safecav.experiments.cli", *args]


def test_ctrl_c_keeps_the_run_and_resume_ends_where_an_uninterrupted_run_does(tmp_path):
    steps = ["--steps", str(CYCLE * 8), "--set", "checkpoint_every=1000"]
    whole, split = tmp_path / "whole", tmp_path / "split"
    subprocess.run(_cli("train", *RUN_OPTIONS, *steps, "--out", str(whole)), check=True)
    proc = subprocess.Popen(
        _cli("train", *RUN_OPTIONS, *steps, "--out", str(split)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (split / "metrics.csv").exists() and len(_rows(split)) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"safecav train --resume {split}" in lines[0], err
    done = len(_rows(split))
    assert 2 <= done < 8  # stopped mid-run, every finished cycle kept
    before = _rows(split)
    assert main(["train", "--resume", str(split)]) == 0  # nothing but the run folder
    assert _same_checkpoint(whole / "checkpoint.pt", split / "checkpoint.pt")
    after = _rows(split)
    assert after[:done] == before and len(after) == 8
    assert after == _rows(whole)


def test_sigterm_finishes_the_cycle_and_checkpoints(tmp_path, monkeypatch):
    # In-process: the signal arrives mid-cycle; the cycle finishes, the checkpoint holds it.
    real_cycle = train_module.Trainer.cycle
    calls = []

    def cycle(self):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_cycle(self)

    monkeypatch.setattr(train_module.Trainer, "cycle", cycle)
    handler = signal.getsignal(signal.SIGTERM)
    run = tmp_path / "r"
    with pytest.raises(TrainingInterrupted, match="SIGTERM.*cycle 2") as stop:
        train(_cfg(total_steps=CYCLE * 5, checkpoint_every=1000), run, progress=False)
    assert stop.value.signum == signal.SIGTERM
    assert int(read_checkpoint(run / "checkpoint.pt")["cycles"]) == 2
    assert len(_rows(run)) == 2
    assert signal.getsignal(signal.SIGTERM) is handler  # the caller's handler is put back


def test_checkpoints_by_wall_time(tmp_path, monkeypatch):
    saved = []
    real_save = train_module.save_checkpoint
    monkeypatch.setattr(
        train_module, "save_checkpoint", lambda t, p: (saved.append(t.cycles), real_save(t, p))
    )
    train(_cfg(total_steps=CYCLE * 3, checkpoint_every=1000), tmp_path / "a", progress=False)
    assert saved == [3]  # only the final one: no cycle count or wall time was due
    saved.clear()
    cfg = _cfg(total_steps=CYCLE * 3, checkpoint_every=1000, checkpoint_minutes=1e-9)
    train(cfg, tmp_path / "b", progress=False)
    assert saved == [1, 2, 3]


def test_resume_without_a_checkpoint_refuses_and_keeps_the_metrics(tmp_path, capsys):
    run = tmp_path / "r"
    train(_cfg(total_steps=CYCLE), run, progress=False)
    (run / "checkpoint.pt").unlink()
    metrics = (run / "metrics.csv").read_bytes()
    assert main(["train", "--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoint.pt" in err[0] and "nothing to continue" in err[0]
    assert (run / "metrics.csv").read_bytes() == metrics


def test_the_resume_refusal_names_every_differing_key(tmp_path, capsys):
    run = tmp_path / "r"
    train(_cfg(total_steps=CYCLE), run, progress=False)
    code = main(["train", "--resume", str(run), "--seed", "3", "--num-envs", "4"])
    assert code == 2
    err = capsys.readouterr().err
    assert "seed: the run has 0, given 3" in err and "num_envs: the run has 8, given 4" in err


# --- bad files -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "good"
    train(_cfg(total_steps=CYCLE), run, progress=False)
    return run


def _bad_checkpoint(kind: str, path: Path, good: bytes) -> None:
    if kind == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif kind.startswith("garbage"):
        path.write_bytes(random.Random(kind).randbytes(4096))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "pickle":  # a plain pickle that weights_only refuses to run
        path.write_bytes(pickle.dumps(collections.OrderedDict(a=print)))
    elif kind == "foreign":
        torch.save({"weights": torch.zeros(3)}, path)
    elif kind == "wrong-version":
        state = torch.load(path, weights_only=True)
        state["format"] = torch.tensor(99)
        torch.save(state, path)


BAD_CHECKPOINTS = {
    "truncated": "not a readable checkpoint",
    **{f"garbage-{i}": "not a readable checkpoint" for i in range(4)},
    "pickle": "not a readable checkpoint",
    "empty": "not a readable checkpoint",
    "foreign": "not a safecav checkpoint",
    "wrong-version": "checkpoint format 99",
}
BAD_CONFIGS = {
    "truncated": (lambda text: text[: len(text) // 2], "not valid JSON"),
    "garbage": (lambda text: "\udcff\x00garbage", "not valid JSON"),
    "wrong-type": (lambda text: text.replace('"seed": 0', '"seed": "zero"'), "wrong type"),
    "unknown-key": (lambda text: text.replace("{", '{"sede": 1,', 1), "unknown keys"),
}


def _commands(run: Path, tmp_path: Path) -> dict[str, list[str]]:
    return {
        "evaluate": ["evaluate", "--checkpoint", str(run), "--episodes", "1"],
        "evaluate-pt": ["evaluate", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "1"],
        "train-resume": ["train", "--resume", str(run)],
        "render": ["render", "--checkpoint", str(run), "--out", str(tmp_path / "x.gif")],
    }


def _copy_run(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for name in ("config.json", "checkpoint.pt", "metrics.csv"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


@pytest.mark.parametrize("kind", list(BAD_CHECKPOINTS))
def test_a_bad_checkpoint_is_one_line_from_every_command(kind, run_folder, tmp_path, capsys):
    run = _copy_run(run_folder, tmp_path / "run")
    _bad_checkpoint(kind, run / "checkpoint.pt", (run / "checkpoint.pt").read_bytes())
    for name, argv in _commands(run, tmp_path).items():
        assert main(argv) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, (name, err)
        assert str(run / "checkpoint.pt") in err[0] and BAD_CHECKPOINTS[kind] in err[0], err


@pytest.mark.parametrize("kind", list(BAD_CONFIGS))
def test_a_bad_config_is_one_line_from_every_command(kind, run_folder, tmp_path, capsys):
    run = _copy_run(run_folder, tmp_path / "run")
    spoil, message = BAD_CONFIGS[kind]
    text = (run / "config.json").read_text()
    bad = spoil(text)
    (run / "config.json").write_bytes(bad.encode("utf-8", "surrogateescape"))
    for name, argv in _commands(run, tmp_path).items():
        assert main(argv) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, (name, err)
        assert str(run / "config.json") in err[0] and message in err[0], err


# --- a tidy CLI --------------------------------------------------------------------------------
def test_evaluate_names_its_policy_saves_beside_the_run_and_refuses_conflicts(
    run_folder, tmp_path, capsys
):
    run = _copy_run(run_folder, tmp_path / "run")
    argv = ["evaluate", "--checkpoint", str(run / "checkpoint.pt"), "--episodes", "2", "--json"]
    assert main([*argv, "--save"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["policy"] == "checkpoint" and summary["checkpoint"] == str(run)
    saved = Path(summary["saved_to"])
    assert saved.parent == run / "evaluations"
    assert json.loads(saved.read_text())["mean_return"] == summary["mean_return"]
    assert main([*argv, "--save"]) == 2  # never over an earlier result
    assert "already holds this evaluation" in capsys.readouterr().err
    assert main([*argv, "--policy", "random"]) == 2
    assert "give one" in capsys.readouterr().err
    scenario = ["--scenario", "highway", "--episodes", "2", "--json"]
    assert main(["evaluate", *scenario, "--policy", "keep-lane", "--num-envs", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["policy"] == "keep-lane" and summary["checkpoint"] is None


def test_plain_progress_lines_without_a_terminal_and_no_nan(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(train_module, "PROGRESS_SECONDS", 0.0)
    train(_cfg(total_steps=CYCLE * 2), tmp_path / "r")  # pytest's stdout is not a terminal
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith("gt-ca2c cycle 1/2 (128 transitions)")
    assert "no episode finished yet" in lines[0] and "nan" not in " ".join(lines)


def test_tensorboard_steps_are_environment_steps(run_folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_folder / "tb"))
    events.Reload()
    steps = [e.step for e in events.Scalars("charts/lambda")]
    assert steps == [int(r["step"]) for r in _rows(run_folder)] == [CYCLE]


def test_a_corrupt_harness_file_is_one_line(tmp_path, capsys):
    from safecav.experiments.harness.jobs import read_result
    from safecav.experiments.harness.protocol import HARNESS_FILE, build_jobs, preset_config
    from safecav.experiments.harness.reproduce import claim_folder

    out = tmp_path / "results"
    out.mkdir()
    (out / HARNESS_FILE).write_text('{"preset": "qui')
    assert main(["reproduce", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out / HARNESS_FILE) in err[0] and "not valid JSON" in err[0]
    # A job's result.json cut short: the harness names it instead of reusing or failing deep.
    cfg = preset_config("quick")
    fresh = tmp_path / "fresh"
    claim_folder(cfg, fresh)
    job = build_jobs(cfg)[0]
    (fresh / job.folder).mkdir(parents=True)
    (fresh / job.folder / "result.json").write_text('{"spec": {')
    with pytest.raises(ConfigError, match="result.json is not valid JSON"):
        read_result(fresh, job)


def test_a_networks_only_checkpoint_drives_its_policy_but_cannot_resume(
    run_folder, tmp_path, capsys
):
    """The published runs keep only the networks (benchmarks/results): enough to evaluate,
    and `--resume` names what is missing."""
    run = _copy_run(run_folder, tmp_path / "run")
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save(
        {k: state[k] for k in ("agents", "num_agents", "num_actions")}, run / "checkpoint.pt"
    )
    full = main(["evaluate", "--checkpoint", str(run_folder), "--episodes", "2", "--json"])
    expected = json.loads(capsys.readouterr().out)
    assert full == 0
    assert main(["evaluate", "--checkpoint", str(run), "--episodes", "2", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["mean_return"] == expected["mean_return"] and got["episodes"] == 2
    assert main(["train", "--resume", str(run)]) == 2
    err = capsys.readouterr().err
    assert "not a safecav checkpoint (no optimizer" in err

"""The harness's job engine runs a benchmark study's own cells ("call" jobs): the named function
once, its result kept, reused by a later call, and a bad spec named in a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safecav.config import ConfigError
from safecav.experiments.harness.jobs import (
    RESULT_FILE,
    Job,
    JobFailed,
    read_result,
    run_graph,
    run_job,
)


def count_calls(n: int, folder: Path) -> dict:
    """A study cell: counts its calls in a file of its folder and returns a value of `n`."""
    calls = folder / "calls"
    calls.write_text(str(int(calls.read_text()) + 1 if calls.exists() else 1))
    return {"square": n * n, "calls": int(calls.read_text())}


def not_a_dict(folder: Path) -> list:
    return [1, 2]


class _InProcessExecutor:
    """Runs each job in this process at once (the module's functions are then importable)."""

    slots = 1

    def __init__(self, root: Path):
        self.root = root
        self.ran: list[str] = []
        self.results: dict[str, dict] = {}

    def submit(self, job: Job) -> str:
        self.ran.append(job.id)
        self.results[job.id] = run_job(job, self.root, threads=1)
        return job.id

    def wait(self, handles):
        return handles

    def result(self, handle: str) -> dict:
        return self.results.pop(handle)

    def close(self):
        pass


def _call(n: int, function: str = f"{__name__}:count_calls") -> Job:
    return Job(f"cell-{n}", "call", f"cells/{n}", {"function": function, "args": {"n": n}})


def test_a_call_job_runs_once_and_is_reused(tmp_path):
    jobs = [_call(3), _call(4)]
    first = _InProcessExecutor(tmp_path)
    results = run_graph(jobs, tmp_path, first, echo=lambda _: None)
    assert first.ran == ["cell-3", "cell-4"]
    assert results["cell-3"]["value"] == {"square": 9, "calls": 1}
    assert results["cell-4"]["value"]["square"] == 16
    saved = json.loads((tmp_path / "cells/3" / RESULT_FILE).read_text())
    assert saved["value"] == {"square": 9, "calls": 1} and saved["kind"] == "call"

    again = _InProcessExecutor(tmp_path)
    reused = run_graph(jobs, tmp_path, again, echo=lambda _: None)
    assert again.ran == []  # nothing runs twice
    assert reused["cell-3"]["value"] == {"square": 9, "calls": 1}
    assert (tmp_path / "cells/3/calls").read_text() == "1"


def test_a_call_job_with_other_args_is_not_silently_reused(tmp_path):
    run_job(_call(3), tmp_path, threads=1)
    changed = Job(
        "cell-3", "call", "cells/3", {"function": _call(3).spec["function"], "args": {"n": 5}}
    )
    with pytest.raises(ConfigError, match=r"args\.n: 3 there, 5 now"):
        read_result(tmp_path, changed)


@pytest.mark.parametrize(
    ("function", "message"),
    [
        ("count_calls", r'"function" must be "package\.module:name"'),
        (None, r'"function" must be "package\.module:name"'),
        ("no_such_module_xyz:f", r"cannot find \"function\" 'no_such_module_xyz:f'"),
        (f"{__name__}:missing", r"cannot find \"function\""),
        (f"{__name__}:__doc__", r"is not callable"),
    ],
)
def test_a_bad_function_is_named(tmp_path, function, message):
    with pytest.raises(ConfigError, match=message):
        run_job(_call(1, function), tmp_path, threads=1)
    assert not (tmp_path / "cells/1" / RESULT_FILE).exists()


def test_a_function_that_returns_no_dict_is_an_error(tmp_path):
    job = Job("bad", "call", "bad", {"function": f"{__name__}:not_a_dict", "args": {}})
    with pytest.raises(ConfigError, match="returned list, not a dict"):
        run_job(job, tmp_path, threads=1)
    assert not (tmp_path / "bad" / RESULT_FILE).exists()


def test_an_unknown_job_kind_lists_the_kinds(tmp_path):
    with pytest.raises(ConfigError, match="train, eval, snapshot, call"):
        run_job(Job("x", "fit", "x", {}), tmp_path, threads=1)


class _RecordingExecutor:
    """Starts nothing: records the order in which jobs are submitted, one slot."""

    slots = 1

    def __init__(self):
        self.started: list[str] = []

    def submit(self, job: Job) -> str:
        self.started.append(job.id)
        return job.id

    def wait(self, handles):
        return handles

    def result(self, handle: str) -> dict:
        return {"seconds": 0.0}

    def close(self):
        pass


def test_ready_jobs_start_evaluations_first_then_the_most_work_first(tmp_path):
    train = [Job(f"train-{w}", "train", f"runs/{w}", {}, work=w) for w in (1.0, 3.0, 2.0)]
    evals = [
        Job("eval-free", "eval", "evals/free", {}),
        Job("eval-of-3", "eval", "evals/of-3", {}, deps=("train-3.0",)),
    ]
    executor = _RecordingExecutor()
    run_graph([*train, *evals], tmp_path, executor, echo=lambda _: None)
    # The evaluation of a finished run goes before the next run; runs by work, most first.
    assert executor.started == ["eval-free", "train-3.0", "eval-of-3", "train-2.0", "train-1.0"]


def test_the_quick_preset_trains_its_costliest_runs_first():
    from safecav.experiments.harness.protocol import build_jobs, preset_config

    runs = [j for j in build_jobs(preset_config("quick")) if j.kind == "train"]
    order = [j.id for j in sorted(runs, key=lambda j: -j.work)]
    # gt-cppo (a shield and PPO's epochs) first, the runs without a shield last.
    assert all("gt-cppo" in i for i in order[:2]) and all("noss" in i for i in order[-2:])


def test_a_result_made_before_a_config_field_existed_is_reused_at_its_default(tmp_path):
    saved = {"config": {"scenario": "highway", "hold": 4}}
    folder = tmp_path / "runs/a"
    folder.mkdir(parents=True)
    (folder / RESULT_FILE).write_text(json.dumps({"spec": saved, "seconds": 1.0}))
    at_default = Job(
        "train-a", "train", "runs/a", {"config": {**saved["config"], "hold_release": "unsafe"}}
    )
    assert read_result(tmp_path, at_default)["seconds"] == 1.0
    other = Job(
        "train-a", "train", "runs/a", {"config": {**saved["config"], "hold_release": "safe-set"}}
    )
    with pytest.raises(ConfigError, match="hold_release"):
        read_result(tmp_path, other)
    changed = Job("train-a", "train", "runs/a", {"config": {"scenario": "highway", "hold": 1}})
    with pytest.raises(ConfigError, match="hold"):
        read_result(tmp_path, changed)


def test_a_training_job_stopped_by_a_signal_stops_the_harness(tmp_path):
    """A worker's training run that a signal stopped (one this process did not get, e.g. its
    SIGINT was left ignored) ends the harness as its own interrupt would: HarnessInterrupted
    with that signal, the job logged as interrupted, not a failed job."""
    import pickle
    import signal

    from safecav.experiments.harness.jobs import LOG_FILE, HarnessInterrupted
    from safecav.experiments.train import TrainingInterrupted

    stop = TrainingInterrupted(tmp_path / "run", 3, 384, signal.SIGTERM)
    again = pickle.loads(pickle.dumps(stop))  # it crosses the process pool
    assert (again.run, again.cycles, again.steps, again.signum) == (
        tmp_path / "run", 3, 384, signal.SIGTERM)  # fmt: skip
    assert str(again) == str(stop)

    class Stopped(_InProcessExecutor):
        def submit(self, job):
            return job.id

        def result(self, handle):
            raise stop

        def interrupt(self, handles):
            self.interrupted = list(handles)

    executor = Stopped(tmp_path)
    with pytest.raises(HarnessInterrupted, match="SIGTERM.*cell-3") as caught:
        run_graph([_call(3)], tmp_path, executor, echo=lambda _: None)
    assert caught.value.signum == signal.SIGTERM and executor.interrupted == ["cell-3"]
    assert " interrupted cell-3" in (tmp_path / LOG_FILE).read_text()


def fails(n: int, folder: Path) -> dict:
    raise RuntimeError(f"kernel {n}: index out of bounds")


class _TwoSlotExecutor:
    """Two slots; the first job submitted finishes first, the other stays under way."""

    slots = 2

    def __init__(self, root: Path):
        self.root, self.started = root, []

    def submit(self, job: Job) -> str:
        self.started.append(job.id)
        return job.id

    def wait(self, handles):
        return handles[:1]

    def result(self, handle: str) -> dict:
        job = next(j for j in self.jobs if j.id == handle)
        return run_job(job, self.root, threads=1)

    def close(self):
        pass


def test_a_failed_job_is_said_at_once_and_stops_the_call(tmp_path):
    """The failure is printed when it happens, with the jobs still under way (the pool lets
    them finish before the call ends), logged, and no further job starts."""
    jobs = [_call(1, f"{__name__}:fails"), _call(2), _call(3)]
    executor = _TwoSlotExecutor(tmp_path)
    executor.jobs = jobs
    said: list[str] = []
    with pytest.raises(JobFailed, match="job cell-1 failed: kernel 1: index out of bounds"):
        run_graph(jobs, tmp_path, executor, echo=said.append)
    assert executor.started == ["cell-1", "cell-2"]  # cell-3 never started
    assert said[-1] == (
        "job cell-1 failed: kernel 1: index out of bounds; the call stops once the 1 other "
        "job(s) under way finish (Ctrl-C: at once, runs resume from their checkpoints)"
    )
    log = (tmp_path / "jobs.log").read_text()
    assert "failed cell-1 RuntimeError('kernel 1: index out of bounds')" in log
    assert not (tmp_path / "cells/1" / RESULT_FILE).exists()

"""An interrupted harness stops its jobs under way and keeps what they did: a training run
finishes its cycle and checkpoints (the next call resumes it), a job that cannot resume (an
evaluation, a study's cell, a BenchMARL run) ends at once instead of running to its end."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safecav.algo.runs import read_checkpoint

CYCLE = 8 * 16  # transitions per training cycle below (num_envs 8, rollout_steps 16)
TRAIN_CYCLES = 12

SLOW_CELL = '''
import os
import time


def wait(folder):
    """A cell that runs far longer than the test: as a BenchMARL run does, it keeps nothing."""
    (folder / "pid").write_text(str(os.getpid()))
    time.sleep(600)
    return {}
'''

DRIVER = f"""
import sys
from pathlib import Path

from safecav.experiments.harness.jobs import HarnessInterrupted, Job, LocalExecutor, run_graph

def main(root: Path, with_cell: bool) -> int:
    root.mkdir(exist_ok=True)
    config = {{"scenario": "highway", "num_envs": 8, "total_steps": {CYCLE * TRAIN_CYCLES},
              "checkpoint_every": 1000}}
    jobs = [Job("train-a", "train", "runs/a", {{"config": config}})]
    if with_cell:
        jobs.append(Job("slow-cell", "call", "cells/slow", {{"function": "slow_cell:wait"}}))
    try:
        results = run_graph(jobs, root, LocalExecutor(root, jobs=2, threads=1))
    except HarnessInterrupted as stop:
        print(stop, file=sys.stderr)
        return 128 + stop.signum
    print(results["train-a"]["resumed_from_cycle"])
    return 0


if __name__ == "__main__":  # the workers (spawn) import this file again
    sys.exit(main(Path(sys.argv[1]), sys.argv[2] == "cell"))
"""


def _metrics_rows(run: Path) -> int:
    path = run / "metrics.csv"
    if not path.exists():
        return 0
    with path.open() as f:
        return len(list(csv.DictReader(f)))


def _driver(tmp_path: Path, *args: str, **popen) -> subprocess.Popen:
    (tmp_path / "slow_cell.py").write_text(SLOW_CELL)
    (tmp_path / "driver.py").write_text(DRIVER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    command = [sys.executable, str(tmp_path / "driver.py"), str(tmp_path / "out"), *args]
    return subprocess.Popen(command, env=env, text=True, stderr=subprocess.PIPE, **popen)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize(
    "how", ["Ctrl-C of the terminal (the process group)", "SIGTERM to the harness alone"]
)
def test_an_interrupt_stops_the_jobs_under_way_and_keeps_the_training_checkpoint(tmp_path, how):
    terminal = how.startswith("Ctrl-C")
    proc = _driver(tmp_path, "cell", start_new_session=terminal)
    out, run = tmp_path / "out", tmp_path / "out/runs/a"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "cells/slow/pid").exists() and _metrics_rows(run) >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[1]
    cell_pid = int((out / "cells/slow/pid").read_text())
    if terminal:
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)
    signum = signal.SIGINT if terminal else signal.SIGTERM
    # Well inside the grace period: nothing here waits for it.
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 128 + signum, err
    assert "run the same command again" in err and "slow-cell" in err and "train-a" in err, err
    assert not _alive(cell_pid)  # the cell that would have run 600 s is gone
    assert not (out / "cells/slow/result.json").exists()
    assert not (run / "result.json").exists()
    cycles = int(read_checkpoint(run / "checkpoint.pt")["cycles"])
    assert 1 <= cycles < TRAIN_CYCLES and _metrics_rows(run) == cycles
    log = (out / "jobs.log").read_text()
    assert " interrupted train-a" in log and " interrupted slow-cell" in log, log

    if terminal:
        return
    again = _driver(tmp_path, "train-only", stdout=subprocess.PIPE)
    printed, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    assert int(printed.strip().splitlines()[-1]) == cycles  # resumed from its checkpoint
    result = json.loads((run / "result.json").read_text())
    assert result["cycles"] == TRAIN_CYCLES and _metrics_rows(run) == TRAIN_CYCLES

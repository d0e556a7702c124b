"""Jobs of the reproduction harness and the executors that run them.

A job is one training run, one evaluation cell, one set of scenario snapshots or one call of
a named function (a benchmark study's own cell, e.g. one that counts what an evaluation does
not, or one that drives another simulator). It has a
deterministic id and folder (relative to the harness's --out) and writes `result.json` into
that folder as its last act, atomically and never over an existing one: a job whose
result.json exists is finished and is reused, a training job whose folder holds a run but no
result resumes through the trainer's own `--resume`.

Executors run the same job function `run_job`:
- `LocalExecutor`: N worker processes (`spawn` context, so every worker starts clean and sets
  its own torch thread count), working in the output folder directly;
- `RayExecutor`: Ray tasks that each ask for their CPUs (and a GPU where the cluster has one).
  A task works in a temporary folder of its node: it gets the files of its own folder (to
  resume) and of the runs it evaluates as bytes, and returns the files it wrote, which the
  driver writes into the output folder, so a cluster without a shared file system works.
"""

from __future__ import annotations

import concurrent.futures as cf
import importlib
import json
import multiprocessing
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from safecav.algo.config import RESULT_NEUTRAL_FIELDS, TrainConfig
from safecav.algo.runs import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    check_test_seed,
    read_checkpoint,
    read_config,
)
from safecav.config import ConfigError, read_json_object
from safecav.envs.factory import make
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.harness.snapshots import scenario_snapshots
from safecav.experiments.third_party import load_policy
from safecav.experiments.train import TrainingInterrupted, train
from safecav.files import atomic_write_bytes, write_new
from safecav.policies import make_policy
from safecav.protocol import is_test_seed
from safecav.runtime import freeze_long_lived_objects, keep_freed_memory

RESULT_FILE = "result.json"
"""Written last into a job's folder: its presence means the job is finished."""
LOG_FILE = "jobs.log"
"""One line per harness call ("call") and job event (start, done, reused, failed), in --out."""
SHIPPED_RUN_FILES = ("config.json", "checkpoint.pt", "best.pt")
"""Files of a training run that an evaluation or snapshot job on another node needs."""
JOB_KINDS = ("train", "eval", "snapshot", "call")
STOP_GRACE_SECONDS = 120.0
"""Wall time [s] the jobs under way get to stop after an interrupt (a training run finishes
its cycle and writes its checkpoint) before their workers are killed."""


@dataclass(frozen=True)
class Job:
    """One unit of work of the harness."""

    id: str
    """Deterministic name, unique within the harness (e.g. train-highway-gt-ca2c-s0)."""
    kind: str
    """"train", "eval", "snapshot" or "call" (`JOB_KINDS`)."""
    folder: str
    """Folder of the job's files, relative to the harness's output folder."""
    spec: dict[str, Any]
    """JSON-ready description of the work (the exact config of the run or cell)."""
    deps: tuple[str, ...] = ()
    """Ids of the jobs whose results this one reads (the training runs it evaluates)."""
    dep_folders: tuple[str, ...] = field(default=())
    """Folders of those jobs (shipped to a remote worker)."""
    work: float = 0.0
    """How much work the job is, relative to the others of its kind (0: unknown); it only
    orders the ready jobs (`run_graph`), so it is not part of the spec a result is checked
    against."""


def read_result(root: Path, job: Job) -> dict[str, Any] | None:
    """The finished result of `job`, None if it has not run; a result made with other settings
    (e.g. a method preset changed since) is an error naming them, never silently reused."""
    path = root / job.folder / RESULT_FILE
    if not path.exists():
        return None
    result = read_json_object(path, f"the result of job {job.id}")
    now = json.loads(json.dumps(job.spec))  # the form it takes in result.json
    saved = _with_added_defaults(result.get("spec", {}), now)
    differ = _differences(saved, now)
    if differ:
        raise ConfigError(
            f"{path} was made with other settings than job {job.id} has now "
            f"({'; '.join(differ)}); use another --out to run it again"
        )
    return result


_TRAIN_DEFAULTS = json.loads(
    json.dumps({f.name: f.default for f in fields(TrainConfig) if f.default is not MISSING})
)
"""TrainConfig's fields with a plain default, in their result.json form: a field added later
keeps at its default the behaviour runs had before it existed."""


def _with_added_defaults(saved: dict[str, Any], now: dict[str, Any]) -> dict[str, Any]:
    """`saved` with the training-config fields it was made without (added since, e.g.
    `hold_release`) at their defaults, so that a folder made before such a field existed is
    still reused while the field is at its default."""
    config, wanted = saved.get("config"), now.get("config")
    if not (isinstance(config, dict) and isinstance(wanted, dict)):
        return saved
    added = {k: v for k, v in _TRAIN_DEFAULTS.items() if k in wanted and k not in config}
    return {**saved, "config": {**added, **config}}


def _differences(saved: dict[str, Any], now: dict[str, Any], prefix: str = "") -> list[str]:
    """The keys in which a saved job spec and the current one differ, as "key: a there, b now";
    a training config's RESULT_NEUTRAL_FIELDS (threads, checkpoint cadence) never count, since
    they do not change what the run computes."""
    out = []
    for key in sorted(set(saved) | set(now)):
        if prefix == "config." and key in RESULT_NEUTRAL_FIELDS:
            continue
        a, b = saved.get(key), now.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} there, {b!r} now")
    return out


# --- the job function ------------------------------------------------------------------------
def run_job(job: Job, root: Path | str, threads: int) -> dict[str, Any]:
    """Do `job` inside `root` with `threads` torch threads; returns its result (also written)."""
    torch.set_num_threads(max(1, threads))
    keep_freed_memory()  # the job may run in a fresh worker process (safecav/runtime.py)
    root = Path(root)
    started = time.perf_counter()
    if job.kind == "train":
        result = _train(job, root)
    elif job.kind == "eval":
        result = _evaluate(job, root)
    elif job.kind == "snapshot":
        result = _snapshot(job, root)
    elif job.kind == "call":
        result = _call(job, root)
    else:
        raise ConfigError(f"job kind must be one of {', '.join(JOB_KINDS)}, got {job.kind!r}")
    result.update(
        id=job.id,
        kind=job.kind,
        spec=job.spec,
        seconds=time.perf_counter() - started,
        threads=threads,
        finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    )
    write_new(root / job.folder / RESULT_FILE, json.dumps(result, indent=1).encode())
    return result


def _train(job: Job, root: Path) -> dict[str, Any]:
    """spec: {"config": TrainConfig fields} and optionally "max_seconds" (a wall-time budget
    per call) or "stop_after_cycles" (a budget in cycles: the same whatever the load)."""
    cfg = TrainConfig(**job.spec["config"])
    run = root / job.folder
    # A half-finished run continues from its checkpoint; one stopped before its first
    # checkpoint holds nothing to continue (this harness-owned folder starts afresh).
    resume = (run / CHECKPOINT_FILE).exists()
    if not resume and (run / CONFIG_FILE).exists():
        shutil.rmtree(run)
    cycles_before = _cycles_done(run)
    trainer = train(
        cfg,
        run,
        resume=resume,
        progress=False,
        stop_after_cycles=job.spec.get("stop_after_cycles"),
        max_seconds=job.spec.get("max_seconds"),
    )
    return {
        "steps": trainer.steps,
        "cycles": trainer.cycles,
        "cycles_this_call": trainer.cycles - cycles_before,
        "resumed_from_cycle": cycles_before if resume else None,
        "num_agents": trainer.env.num_agents,
        "num_params": trainer.num_params,
    }


def _cycles_done(run: Path) -> int:
    """Cycles of a (partial) run folder's checkpoint, 0 without one."""
    if not (run / CHECKPOINT_FILE).exists():
        return 0
    return int(read_checkpoint(run / CHECKPOINT_FILE)["cycles"])


def make_env(spec: dict[str, Any], shield: str):
    """The env of an evaluation cell's `spec` under shield mode `shield`."""
    return make(
        spec["scenario"],
        num_envs=spec["num_envs"],
        seed=spec["seed"],
        comm=spec["comm"],
        shield=shield,
        shield_preset=spec["shield_preset"],
        **spec["env"],
    )


def _evaluate(job: Job, root: Path) -> dict[str, Any]:
    spec = job.spec
    if spec.get("third_party"):  # a BenchMARL run (safecav/experiments/third_party.py)
        if not is_test_seed(spec["seed"]):
            raise ConfigError(f"eval job {job.id}: seed {spec['seed']} is not a test seed")
        env = make_env(spec, shield="mask")
        policy = load_policy(root / spec["run"], env, greedy=spec.get("greedy", True))
        shield = "mask"
    elif spec["run"] is not None:
        run = root / spec["run"]
        cfg = read_config(run)
        check_test_seed(run, cfg, spec["seed"])
        env = make_env(spec, shield=cfg.shield)
        # "checkpoint": the run's file to drive (best.pt: chosen on validation seeds); a spec
        # without it (all made before it existed) drives checkpoint.pt.
        chosen = run / spec.get("checkpoint", CHECKPOINT_FILE)
        greedy = spec.get("greedy", True)  # False: the "(sampled)" row of the method
        policy = make_policy(None, env, spec["seed"], checkpoint=chosen, greedy=greedy)
        shield = cfg.shield
    else:
        env = make_env(spec, shield=spec["shield"])
        policy = make_policy(spec["policy"], env, spec["seed"])
        shield = spec["shield"]
    result = run_episodes(env, policy, spec["episodes"], progress=False)
    return {
        "summary": result.summary(),
        "shield": "off" if env.shield is None else shield,
        "returns": [round(float(r), 3) for r in result.returns],
        "collided": [bool(c) for c in result.collided],
    }


def _snapshot(job: Job, root: Path) -> dict[str, Any]:
    files = scenario_snapshots(job.spec, root, root / job.folder)
    return {"files": files}


def call_target(spec: dict[str, Any]):
    """The function a "call" job names: spec["function"] is "package.module:name"."""
    target = spec.get("function")
    module_name, _, name = target.partition(":") if isinstance(target, str) else ("", "", "")
    if not module_name or not name:
        raise ConfigError(f'a call job\'s "function" must be "package.module:name", got {target!r}')
    try:
        fn = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f'call job: cannot find "function" {target!r} ({err})') from None
    if not callable(fn):
        raise ConfigError(f'call job: "function" {target!r} is not callable')
    return fn


def _call(job: Job, root: Path) -> dict[str, Any]:
    """spec: {"function": "package.module:name", "args": {keyword: JSON value}}; the function
    is called as fn(**args, folder=the job's folder) and returns a JSON-ready dict, kept as the
    result's "value" (the function may also write files into its folder)."""
    fn = call_target(job.spec)
    args = job.spec.get("args", {})
    if not isinstance(args, dict):
        raise ConfigError(f'call job {job.id}: "args" must be a dict, got {type(args).__name__}')
    folder = root / job.folder
    folder.mkdir(parents=True, exist_ok=True)
    value = fn(**args, folder=folder)
    if not isinstance(value, dict):
        raise ConfigError(
            f"call job {job.id}: {job.spec['function']} returned {type(value).__name__}, not a dict"
        )
    return {"value": json.loads(json.dumps(value))}


# --- executors --------------------------------------------------------------------------------
_job_running = False
_stop_requested = False
"""State of a local worker process: whether it is inside a job, and whether the harness has
asked it to stop (`_stop_on_sigterm`)."""


def _stop_on_sigterm(signum, frame) -> None:
    """A local worker's SIGTERM: the job under way unwinds (its temporary folders are removed),
    and a job not yet started does not start. A safecav training run replaces this handler
    while it trains, and then finishes its cycle and checkpoints first (train.py)."""
    global _stop_requested
    _stop_requested = True
    if _job_running:
        raise KeyboardInterrupt


def _init_worker(threads: int) -> None:
    torch.set_num_threads(max(1, threads))
    freeze_long_lived_objects()  # a process that only runs jobs (safecav/runtime.py)
    # A Ctrl-C in the terminal reaches every process of the group; the workers leave it to the
    # harness's process, which stops them all the same way (`LocalExecutor.interrupt`), as it
    # does when the harness alone gets SIGINT or SIGTERM.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_on_sigterm)


def _worker_job(job: Job, root: str, threads: int) -> dict[str, Any]:
    global _job_running
    if _stop_requested:
        raise KeyboardInterrupt(f"job {job.id} not started: the harness was interrupted")
    _job_running = True
    try:
        return run_job(job, root, threads)
    finally:
        _job_running = False


class LocalExecutor:
    """`jobs` worker processes on this machine, each with `threads` torch threads."""

    def __init__(self, root: Path, jobs: int, threads: int):
        self.root, self.threads, self.slots = root, threads, jobs
        ctx = multiprocessing.get_context("spawn")
        self.pool = cf.ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(threads,)
        )

    def submit(self, job: Job) -> cf.Future:
        return self.pool.submit(_worker_job, job, str(self.root), self.threads)

    def wait(self, futures: list[cf.Future]) -> list[cf.Future]:
        done, _ = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
        return list(done)

    @staticmethod
    def result(future: cf.Future) -> dict[str, Any]:
        return future.result()

    def interrupt(self, futures: list[cf.Future], grace: float = STOP_GRACE_SECONDS) -> None:
        """Stop the jobs under way: SIGTERM to every worker (`_stop_on_sigterm`), then, after
        `grace` seconds or a second Ctrl-C, SIGKILL to those still running. Without it the
        pool's shutdown would wait for every job to end, a 30-minute BenchMARL run included."""
        # The harness's process starts no other multiprocessing children than this pool's
        # workers; the pool itself offers no public way to signal them.
        workers = multiprocessing.active_children()
        for proc in workers:
            proc.terminate()
        try:
            _, late = cf.wait(futures, timeout=grace)
        except KeyboardInterrupt:
            late = set(futures)
        if late:
            for proc in workers:
                proc.kill()

    def close(self) -> None:
        try:
            self.pool.shutdown(wait=True, cancel_futures=True)
        except KeyboardInterrupt:  # Ctrl-C while the pool winds down: stop at once
            for proc in multiprocessing.active_children():
                proc.kill()
            raise


def _folder_files(folder: Path, names: tuple[str, ...] | None = None) -> dict[str, bytes]:
    """{path relative to `folder`: bytes} of every file under `folder` (only `names` if given)."""
    if not folder.exists():
        return {}
    if names is not None:
        paths = [folder / n for n in names if (folder / n).exists()]
    else:
        paths = [p for p in folder.rglob("*") if p.is_file() and not p.name.endswith(".tmp")]
    return {str(p.relative_to(folder)): p.read_bytes() for p in paths}


def _remote_job(job: Job, inputs: dict[str, dict[str, bytes]], threads: int):
    """Body of a Ray task: run `job` in a temp folder seeded with `inputs` (folder -> files);
    returns (result, files of the job's folder)."""
    with tempfile.TemporaryDirectory(prefix="safecav-job-") as tmp:
        root = Path(tmp)
        for folder, files in inputs.items():
            for rel, data in files.items():
                path = root / folder / rel
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(data)
        result = run_job(job, root, threads)
        out = _folder_files(root / job.folder)
        out.pop(RESULT_FILE, None)
        return result, out


class RayExecutor:
    """Jobs as Ray tasks on the cluster at `address` ("auto": the running one; "local": start
    one on this machine); each task asks for `threads` CPUs, and one GPU where the cluster has
    GPUs."""

    def __init__(self, root: Path, address: str, threads: int):
        try:
            import ray
        except ImportError:
            raise ConfigError(
                '--ray: Ray is not installed; pip install -e ".[ray]" (or without --ray)'
            ) from None
        self.ray, self.root, self.threads = ray, root, threads
        self.started_here = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address != "local":
                kwargs["address"] = address
            try:
                ray.init(**kwargs)
            except ConnectionError as err:
                raise ConfigError(f"--ray {address}: cannot connect ({err})") from None
            self.started_here = True
        resources = ray.cluster_resources()
        self.slots = max(1, int(resources.get("CPU", 1) // threads))
        gpus = 1 if resources.get("GPU", 0) >= 1 else 0
        self.task = ray.remote(num_cpus=threads, num_gpus=gpus)(_remote_job)
        self.jobs: dict[Any, Job] = {}

    def submit(self, job: Job):
        inputs = {job.folder: _folder_files(self.root / job.folder)}
        for folder in job.dep_folders:
            inputs[folder] = _folder_files(self.root / folder, SHIPPED_RUN_FILES)
        ref = self.task.remote(job, inputs, self.threads)
        self.jobs[ref] = job
        return ref

    def wait(self, refs: list) -> list:
        done, _ = self.ray.wait(refs, num_returns=1)
        return done

    def result(self, ref) -> dict[str, Any]:
        job = self.jobs.pop(ref)
        result, files = self.ray.get(ref)
        folder = self.root / job.folder
        for rel, data in files.items():
            path = folder / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(path, data)
        write_new(folder / RESULT_FILE, json.dumps(result, indent=1).encode())
        return result

    def interrupt(self, refs: list) -> None:
        """Cancel the tasks under way. A task's files come back only with its result, so an
        interrupted task has nothing to keep on this side, a training run's checkpoint included."""
        for ref in refs:
            self.ray.cancel(ref, force=True)

    def close(self) -> None:
        if self.started_here:
            self.ray.shutdown()


# --- the scheduler ----------------------------------------------------------------------------
class JobFailed(RuntimeError):
    """A job raised; the message names it."""


class HarnessInterrupted(Exception):
    """SIGINT or SIGTERM stopped the harness; the jobs under way were stopped (`interrupted`)."""

    def __init__(self, signum: int, interrupted: list[str]):
        self.signum, self.interrupted = signum, interrupted
        name = signal.Signals(signum).name
        under_way = ", ".join(interrupted) or "none"
        super().__init__(
            f"{name}: stopped; jobs under way were stopped ({under_way}). Finished jobs and the "
            "training runs' checkpoints are kept: run the same command again to continue"
        )


class _Interrupted(KeyboardInterrupt):
    """A signal other than this process's own Ctrl-C: SIGTERM of the harness's process
    (`_sigterm_interrupts`), or the signal that stopped a training job."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


@contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM stops the harness as Ctrl-C does (signal handlers: main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise _Interrupted(signum)

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _log(root: Path, event: str, job_id: str, extra: str = "") -> None:
    line = f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {event} {job_id} {extra}"
    with (root / LOG_FILE).open("a", encoding="utf-8") as f:
        f.write(line.rstrip() + "\n")


def run_graph(jobs: list[Job], root: Path, executor, echo=print) -> dict[str, dict[str, Any]]:
    """Run every job whose result is missing, each once its dependencies are finished, and
    return every job's result (reused or new) by id.

    A free slot takes a ready evaluation or snapshot before a new training run, so a finished
    run is evaluated at once: a harness stopped half-way holds complete cells of the runs it
    finished rather than many runs and no cells. Among ready jobs of the same rank the one with
    the most `work` starts first, so that the graph does not end on one long run while the
    other slots stand idle (the quick preset ended on 55 s of one job alone when its runs
    started in graph order)."""
    results: dict[str, dict[str, Any]] = {}
    pending: dict[str, Job] = {}
    _log(root, "call", "-", f"{len(jobs)} jobs, pid {os.getpid()}")
    for job in jobs:
        found = read_result(root, job)
        if found is None:
            pending[job.id] = job
        else:
            results[job.id] = found
            _log(root, "reused", job.id)
    total, running = len(jobs), {}
    echo(f"{total - len(pending)} of {total} jobs already finished, {len(pending)} to run")
    try:
        with _sigterm_interrupts():
            while pending or running:
                ready = sorted(
                    (j for j in pending.values() if all(d in results for d in j.deps)),
                    # stable: graph order among equal keys
                    key=lambda j: (j.kind == "train", -j.work),
                )
                for job in ready[: max(0, executor.slots - len(running))]:
                    del pending[job.id]
                    _log(root, "start", job.id)
                    running[executor.submit(job)] = job
                if not running:
                    missing = sorted({d for j in pending.values() for d in j.deps} - set(results))
                    raise JobFailed(f"jobs wait on unknown jobs {missing}")
                for handle in executor.wait(list(running)):
                    job = running[handle]  # under way until its result is in
                    try:
                        results[job.id] = executor.result(handle)
                    except TrainingInterrupted as stop:
                        # The signal reached the training run, not this process (whose SIGINT
                        # an ignoring parent may have left ignored): stop as if it had.
                        raise _Interrupted(stop.signum) from None
                    except Exception as err:
                        _log(root, "failed", job.id, repr(err)[:300])
                        # Said at once: the pool lets the jobs under way finish (their work is
                        # kept) before the call stops, which can take as long as a training run.
                        others = len(running) - 1
                        waiting = (
                            f"; the call stops once the {others} other job(s) under way finish "
                            "(Ctrl-C: at once, runs resume from their checkpoints)"
                        )
                        echo(f"job {job.id} failed: {err}{waiting if others else ''}")
                        raise JobFailed(f"job {job.id} failed: {err}") from err
                    del running[handle]
                    seconds = results[job.id]["seconds"]
                    _log(root, "done", job.id, f"{seconds:.1f}s")
                    echo(f"[{len(results)}/{total}] {job.id} done in {seconds:.0f} s")
    except KeyboardInterrupt as stop:
        # Logged before the workers stop, so that a second interrupt still leaves the record.
        for job in running.values():
            _log(root, "interrupted", job.id)
        if running:
            echo(
                f"stopping {len(running)} job(s) under way; training runs finish their cycle "
                f"and checkpoint (at most {STOP_GRACE_SECONDS:.0f} s; Ctrl-C again: at once)"
            )
            executor.interrupt(list(running))
        signum = stop.signum if isinstance(stop, _Interrupted) else signal.SIGINT
        raise HarnessInterrupted(signum, sorted(j.id for j in running.values())) from None
    finally:
        executor.close()
    return results

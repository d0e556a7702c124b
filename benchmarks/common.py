"""What every benchmark shares: where its page and results live, the machine line of its
section, atomic writes, its generated section, the jsonl records of measured cells, the
allocator option, and the harness's job engine that runs a study's cells (`run_cells`,
`call_job`, `eval_spec`).

A page is a Markdown file under docs/benchmarks/; each script owns the text between
`<!-- NAME:start -->` and `<!-- NAME:end -->` of its sections (safecav.docsections), the rest
of the page is written by hand.
"""

from __future__ import annotations

import calendar
import dataclasses
import io
import json
import os
import platform
import shlex
import sys
import time
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

import safecav
from safecav.compiling import CompileFallbackWarning
from safecav.docsections import replace_section
from safecav.experiments.harness.jobs import (
    HarnessInterrupted,
    Job,
    LocalExecutor,
    read_result,
    run_graph,
)
from safecav.files import atomic_write_bytes
from safecav.runtime import keep_freed_memory

# A benchmark names the path it measures: a compiled graph that fell back to eager
# (`safecav.compiling.eager_on_failure`) would time eager under the name "compiled".
warnings.simplefilter("error", CompileFallbackWarning)
FALLBACK_IS_AN_ERROR = """
import warnings
try:
    from safecav.compiling import CompileFallbackWarning
    warnings.simplefilter("error", CompileFallbackWarning)
except ImportError:  # a tree from before the fallback
    pass
"""
"""The same for a measuring child process (`python -c`), whatever tree it imports."""

ROOT = Path(__file__).resolve().parent.parent
"""The repository."""
RESULTS = ROOT / "benchmarks" / "results"
"""Raw results kept in the repository (benchmarks/results/README.md)."""
FIGURES = ROOT / "docs" / "figures"
PAGES = ROOT / "docs" / "benchmarks"


def page(name: str) -> Path:
    """The Markdown page docs/benchmarks/NAME.md."""
    return PAGES / f"{name}.md"


# --- the section's header lines ------------------------------------------------------------
def utc_now() -> str:
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())


def load_average() -> float:
    """The 1-minute load average: above zero, other processes share the cores."""
    return os.getloadavg()[0]


def machine_info(packages: Iterable[str] = ()) -> dict[str, str]:
    """CPU, cores, Python, torch, safecav and the installed version of each of `packages`."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next(
                (ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu
            )
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": f"{os.cpu_count()} logical ({len(os.sched_getaffinity(0))} usable)",
        "python": platform.python_version(),
        "torch": torch.__version__,
        "safecav": safecav.__version__,
    }
    info.update({name: dist_version(name) for name in packages})
    return info


def dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def machine_line(load_before: float, load_after: float, packages: Iterable[str] = ()) -> str:
    """The sentence every section records its machine and load with."""
    info = machine_info(packages)
    versions = ", ".join(f"{k} {v}" for k, v in info.items() if k not in ("cpu", "cores"))
    return (
        f"Machine: {info['cpu']}, {info['cores']} cores; {versions}. 1-minute load average "
        f"{load_before:.2f} before and {load_after:.2f} after the run on {os.cpu_count()} cores "
        "(other processes share the cores when it is above zero, so the times are then lower "
        "bounds and noisy)."
    )


def jobs_span(results: dict[str, dict[str, Any]]) -> str:
    """When the jobs of `results` ran: from the first one's start to the last one's end (UTC),
    whichever call of the study ran them (a call that reuses finished jobs runs none)."""
    timed = [r for r in results.values() if "finished" in r]
    ends = [calendar.timegm(time.strptime(r["finished"], "%Y-%m-%dT%H:%M:%SZ")) for r in timed]
    starts = [end - r["seconds"] for end, r in zip(ends, timed, strict=True)]
    if not ends:
        return "when: not recorded"

    def fmt(t: float) -> str:
        return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t))

    return f"the jobs ran from {fmt(min(starts))} to {fmt(max(ends))}"


def command_line(argv: list[str] | None = None, elide: tuple[str, ...] = ("--note",)) -> str:
    """How this benchmark was run, for its section: `OMP_NUM_THREADS` when set, `python -m
    MODULE` and the arguments (the values of `elide` shortened to "...", the section has them).
    """
    argv = list(sys.argv if argv is None else argv)
    script = Path(argv[0]).resolve()
    try:
        module = ".".join(script.relative_to(ROOT).with_suffix("").parts)
        words = ["-m", module]
    except ValueError:  # not a file of this repository (e.g. an interactive session)
        words = [argv[0]]
    rest = iter(argv[1:])
    for word in rest:
        name = word.split("=", 1)[0]
        if name in elide:
            words.append(f'{name} "..."')
            if "=" not in word:
                next(rest, None)
        else:
            words.append(shlex.quote(word))
    threads = os.environ.get("OMP_NUM_THREADS")
    prefix = f"OMP_NUM_THREADS={threads} " if threads else ""
    return prefix + "python " + " ".join(words)


# --- atomic writes -------------------------------------------------------------------------
def write_atomic(path: Path | str, data: bytes | str) -> Path:
    """Replace `path` by `data` at once (temp file + rename): a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data.encode() if isinstance(data, str) else data)
    path.chmod(0o644)  # the temp file was private; a page or figure is for everyone
    return path


def save_figure(fig, path: Path | str, dpi: int = 110) -> Path:
    """Write a matplotlib figure as PNG atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return write_atomic(path, buf.getvalue())


def write_section(name: str, body: str, path: Path | str) -> Path:
    """Replace section `name` of the Markdown page `path` by `body` (appended when the page
    does not have it yet), leaving the rest of the page alone; returns the path."""
    path = Path(path)
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    return write_atomic(path, replace_section(text, name, body))


# --- jsonl result records ------------------------------------------------------------------
def read_jsonl(path: Path | str) -> list[dict[str, Any]]:
    """Every record of a jsonl file, oldest first ([] without the file). A last line without
    its newline is a record whose append was cut off, and is left out."""
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8").split("\n")
    return [json.loads(line) for line in lines[:-1] if line.strip()]


def append_jsonl(path: Path | str, record: dict[str, Any]) -> None:
    """Append `record` as one line in one write to a file opened for appending, then fsync:
    concurrent writers never interleave within a line, and a crash loses at most the line
    being written (which `read_jsonl` then skips)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = (json.dumps(record) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


# --- the allocator -------------------------------------------------------------------------
MALLOC = ("kept", "default")
"""Allocator settings a benchmark measures under: freed memory kept for reuse
(`safecav.runtime.keep_freed_memory`, as the safecav commands run) or glibc's defaults."""
FREED_MEMORY = {"kept": "kept", "default": "returned"}
"""What each setting does with freed memory, as the sections' tables say it."""


def add_malloc_option(ap) -> None:
    """`--malloc kept|default`: the allocator setting to measure under (`MALLOC`)."""
    ap.add_argument(
        "--malloc",
        choices=MALLOC,
        default="kept",
        help="kept: freed memory kept for reuse, as the safecav commands run "
        "(safecav.runtime.keep_freed_memory); default: glibc's malloc at its defaults",
    )


def set_malloc(setting: str) -> str:
    """Set the allocator to `setting` (one of `MALLOC`); returns the sentence for the section."""
    if setting not in MALLOC:
        raise ValueError(f"malloc setting must be one of {MALLOC}, got {setting!r}")
    if setting == "default":
        return "Memory: glibc's malloc at its defaults (`--malloc default`)."
    if keep_freed_memory():
        return (
            "Memory: freed memory kept for reuse (`safecav.runtime.keep_freed_memory`, as the "
            "safecav commands run)."
        )
    return "Memory: the system's malloc (keep_freed_memory needs glibc)."


# --- the job engine -------------------------------------------------------------------------
def run_cells(
    jobs: list[Job], root: Path | str, threads: int = 1, workers: int = 1, run: bool = True
) -> dict[str, dict[str, Any]]:
    """Run the harness jobs `jobs` in the folder `root` (each job's result.json written last,
    atomically, and reused by a later call) and return every job's result by id; with
    `run=False` only the results already finished there (a study's --write-only)."""
    root = Path(root)
    if not run:
        return {j.id: r for j in jobs if (r := read_result(root, j)) is not None}
    root.mkdir(parents=True, exist_ok=True)
    try:
        return run_graph(jobs, root, LocalExecutor(root, jobs=workers, threads=threads))
    except HarnessInterrupted as stop:  # one line, as the safecav commands print it
        print(f"{Path(sys.argv[0]).name}: {stop}", file=sys.stderr)
        raise SystemExit(128 + stop.signum) from None


def record_results(
    jobs: list[Job], results: dict[str, dict[str, Any]], path: Path | str
) -> list[dict[str, Any]]:
    """The values of the call jobs among `jobs` that `results` holds, in the order of `jobs`,
    each appended to the jsonl record `path` (a study's cells not yet in its record)."""
    new = [results[job.id]["value"] for job in jobs if job.id in results]
    for record in new:
        append_jsonl(path, record)
    return new


def after(job: Job, train: Job) -> Job:
    """`job` run once the training job `train` is finished, with its folder."""
    return dataclasses.replace(job, deps=(train.id,), dep_folders=(train.folder,))


def call_job(job_id: str, folder: str, function: str, **args: Any) -> Job:
    """A harness "call" job: `function` ("package.module:name") called with `args` (JSON
    values) and `folder=` its folder; its result's "value" is what the function returns."""
    return Job(job_id, "call", folder, {"function": function, "args": args})


def eval_spec(
    scenario: str,
    policy: str,
    seed: int,
    episodes: int,
    num_envs: int,
    comm: bool = True,
    shield: str = "mask",
    shield_preset: str = "safecav",
    env: dict[str, Any] | None = None,
    run: str | None = None,
) -> dict[str, Any]:
    """The spec of a harness "eval" job: `episodes` held-out episodes of `policy` (or of the
    run folder `run`, evaluated with its own shield) on `scenario` built with `env`."""
    return {
        "policy": policy,
        "run": run,
        "scenario": scenario,
        "comm": comm,
        "shield": shield,
        "shield_preset": shield_preset,
        "seed": seed,
        "num_envs": min(num_envs, episodes),
        "episodes": episodes,
        "env": dict(env or {}),
    }

"""Write one benchmark's section into docs/benchmarks.md, leaving the other sections alone.

Each benchmark owns the text between `<!-- NAME:start -->` and `<!-- NAME:end -->`; a section
that is not there yet is appended. The file is replaced atomically (temp file + os.replace),
so a reader never sees half a file.
"""

from __future__ import annotations

import os
import shlex
import sys
import tempfile
from pathlib import Path

from safecav.docsections import replace_section

DOC_PATH = Path(__file__).resolve().parent.parent / "docs" / "benchmarks.md"
"""Default Markdown file the benchmarks report into."""

HEADER = (
    "# Benchmarks\n\n"
    "Throughput and latency measurements of safecav, run by hand with the scripts in\n"
    "`benchmarks/`. Each section is written by its script (between its markers); the figures\n"
    "depend on the machine and its load, which every section records.\n"
)


def command_line(argv: list[str] | None = None, elide: tuple[str, ...] = ("--note",)) -> str:
    """How this benchmark was run, for its section: `OMP_NUM_THREADS` when set, the script
    and its arguments (the values of `elide` shortened to "...", the section has them)."""
    argv = list(sys.argv if argv is None else argv)
    script = Path(argv[0])
    words = [f"benchmarks/{script.name}" if script.suffix == ".py" else argv[0]]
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


def write_section(name: str, body: str, path: Path | str = DOC_PATH) -> Path:
    """Replace section `name` of the Markdown file `path` by `body`; returns the path.

    Creates the file (with the "# Benchmarks" heading and intro) when it does not exist.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8") if path.exists() else HEADER
    new = replace_section(text, name, body)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(new)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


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
    from safecav.runtime import keep_freed_memory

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

"""Process-wide settings under which the batched CPU code runs fast: torch's thread count,
glibc's handling of freed memory and the cyclic garbage collector's view of long-lived objects.

A training cycle and a compiled env step allocate and free many large tensors every call.
glibc's malloc serves large sizes from fresh `mmap` pages and gives them back on `free`, so
every call first-touches (page-faults and zeroes) its buffers again (tests/test_runtime.py
counts the faults of an env step both ways). Measured by
`benchmarks/timing/train_throughput.py` (docs/benchmarks.md, "Training throughput"), gt-ca2c trains
1.1-1.2x faster when freed memory is kept for reuse. PyTorch's CPU tuning guides get
the same with jemalloc or tcmalloc through `LD_PRELOAD`, which needs a system library and must
be set before the interpreter starts; glibc's own `mallopt` does it from inside the process.
No maintained Python package wraps `mallopt`, hence the few lines of ctypes here.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import platform

import torch

# mallopt parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 * 1024 * 1024
"""Allocations below this size [bytes] come from the heap, not from fresh pages (glibc's
largest allowed value on 64-bit systems; its default starts at 128 KiB)."""
TRIM_THRESHOLD = 1024 * 1024 * 1024
"""Free memory [bytes] at the top of the heap that is kept rather than given back."""
TOP_PAD = 256 * 1024 * 1024
"""Extra memory [bytes] the heap grows by at a time, so that growth is rare."""

_kept = False


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for reuse instead of returning it to the system.

    Process-wide and not undone: the process's resident memory then stays near its peak
    (plus at most `TOP_PAD`). The `safecav` commands and the experiment jobs call it when they
    start; a program that uses safecav as a library may call it too. Returns True where it
    took effect (glibc) and False elsewhere (macOS, Windows, musl), where nothing changes.
    """
    global _kept
    if _kept:
        return True
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    mallopt = ctypes.CDLL(name).mallopt
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    settings = (
        (_M_MMAP_THRESHOLD, MMAP_THRESHOLD),
        (_M_TRIM_THRESHOLD, TRIM_THRESHOLD),
        (_M_TOP_PAD, TOP_PAD),
    )
    _kept = all(mallopt(param, value) == 1 for param, value in settings)
    return _kept


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def default_threads() -> int:
    """Threads for one command of ours: the cores other processes leave free (this machine's
    1-minute load average taken off the cores this process may use), at least one.

    Results do not depend on it (see `set_threads`). Two threads on two cores that another
    process keeps busy trained 8x slower than one (docs/benchmarks.md, "Determinism and threads
    under load"), while on quiet cores they gained little, so a busy machine gets fewer.
    """
    cores = available_cores()
    try:
        busy = os.getloadavg()[0]
    except (AttributeError, OSError):  # no load average on this OS
        busy = 0.0
    return max(1, min(cores, round(cores - busy)))


def set_threads(threads: int) -> int:
    """Set torch's intra-op threads to `threads` (0: keep the process's current count, torch's
    default of every core unless a caller set it); returns the count in use.

    Results do not depend on it: training and the env give the same numbers bit for bit with
    one thread or several (tests/experiments/test_train.py), so it only trades speed. On a
    machine whose cores other processes keep busy, one thread per process is much faster than
    oversubscribed ones (docs/benchmarks.md, "Determinism and threads under load").
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ValueError(
            f"threads must be a number of torch threads >= 1 (0: keep the current count), "
            f"got {threads!r}"
        )
    if threads:
        torch.set_num_threads(threads)
    return torch.get_num_threads()


def freeze_long_lived_objects() -> None:
    """Collect garbage once, then take every object alive now out of the cyclic garbage
    collector's scans (`gc.freeze`).

    A full collection scans every tracked object of the process: torch's and its imports'
    (sympy and inductor's under torch.compile) make that 214,000 objects and 110-150 ms, within
    every 60-120 intersection steps at B = 512: about 1 ms per step of a 54 ms step over 120
    steps, 0.01 frozen (benchmarks/timing/gc_pauses.py), and the step it lands on takes three
    times its usual time. The objects frozen are the modules and the state a command keeps until it
    exits; anything made later is collected as before, but an object frozen here that a later
    cycle of references alone keeps is never freed, so only a process that runs one command
    calls it: the `safecav` command (`safecav.experiments.cli.entry`) and the harness's worker
    processes, when they start (not `cli.main`, which tests call in their own process).
    """
    gc.collect()
    gc.freeze()


def freeze_again() -> None:
    """In a process that froze its objects (`freeze_long_lived_objects`), freeze what it made
    since, e.g. the modules and graphs a first compiled training cycle imported; elsewhere
    nothing."""
    if gc.get_freeze_count():
        freeze_long_lived_objects()

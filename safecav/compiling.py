"""torch.compile with the settings this project's batched code runs fastest with on a CPU."""

from __future__ import annotations

import functools
import shutil
import warnings
from collections.abc import Callable
from typing import Any

import torch

TRAIN_COMPILE_MIN_STEPS = 500_000
"""A new training run of at least this many transitions compiles its step by default
(`default_compile`). Measured for gt-ca2c at B = 64 with one thread, as a harness job trains
(docs/benchmarks/train-throughput.md, section `compile_payoff`): compiled, a transition took
0.30 against 0.46 ms eager on `highway` and 0.31 against 0.70 ms at the intersection, and the
compilation cost 19-26 s from a warm inductor cache and 156-162 s from an empty one. A run
wins that back after 42,000-150,000 transitions warm and 403,000-946,000 cold: from 500,000
on it pays for itself from the second run of a machine on (the cache persists), and at the
intersection from the first. The quick preset's runs (102,400 transitions) stay eager, the
paper preset's (1.5 M) compile."""


def compiler_available() -> bool:
    """Whether torch.compile can build code here: inductor compiles C++ on a CPU."""
    return shutil.which("g++") is not None or shutil.which("c++") is not None


STATIC_OPTIONS: dict[str, Any] = {"cpp.vec_isa_ok": False, "cpp.simdlen": 1}
"""Inductor's options for every graph compiled here (`compile_static`, and the probe of
`compiler_works`): scalar C++ loops. `cpp.vec_isa_ok=False` alone does not make them so:
inductor decides once per process which SIMD instruction sets its C++ may use
(`torch._inductor.cpu_vec_isa.valid_vec_isa_list` is cached on its first call, under the
options of the graph compiled first), and the probe compiled without it until 2026-12-25, so
every graph of a default-compiled training run was vectorised after all; one of them (a masked
tail of the shield's verdict at the intersection) failed its bounds check on lanes past the
tail minutes into paper-preset gt-ca2c runs. `cpp.simdlen` = 1 matches no instruction set, and
inductor reads it on every compilation, so a graph compiles scalar whatever the process
compiled before. It also keys inductor's cache apart from the vectorised sources those runs
left under the old options, which a scalar build cannot compile ("'at::vec' has not been
declared"). tests/test_compiling.py checks a fresh process."""


@functools.cache
def compiler_works() -> bool:
    """Whether torch.compile builds and runs a small function here (once per process): a C++
    compiler on the PATH is not enough where, for example, Python's headers are missing, and
    a default that then failed deep inside inductor would stop a run that eager would train.
    The probe compiles with `STATIC_OPTIONS`, as every graph after it."""
    if not compiler_available():
        return False
    try:
        double = torch.compile(
            lambda x: 2.0 * x + 1.0, dynamic=False, fullgraph=True, options=dict(STATIC_OPTIONS)
        )
        return bool((double(torch.ones(3)) == 3.0).all())
    except Exception:  # any failure of the toolchain means: step eagerly
        return False


def default_compile(total_steps: int) -> bool:
    """The step mode a new training run of `total_steps` transitions takes when none is given:
    compiled when the run is long enough to win back the compilation
    (`TRAIN_COMPILE_MIN_STEPS`) and torch.compile works here (`compiler_works`), eager
    otherwise."""
    return total_steps >= TRAIN_COMPILE_MIN_STEPS and compiler_works()


def nothing_selected(index: torch.Tensor) -> bool:
    """Whether `index` (indices from `nonzero`) selects nothing and the code runs eagerly, so
    that the work on the selected cases can be skipped. A compiled graph cannot branch on a
    tensor's size: there the work runs on the (data-dependent, maybe empty) selection, which
    is why the shield's subsets compile with `compile_static(..., data_dependent=True)`."""
    return not torch.compiler.is_compiling() and index.numel() == 0


def compile_static(
    fn: Callable[..., Any], *, data_dependent: bool = False, store_shared: bool = False
) -> Callable[..., Any]:
    """`fn` compiled as one graph for fixed shapes (`fullgraph`, `dynamic=False`).

    Inductor's SIMD code vectorises the innermost dimension, which here is a handful of
    vehicles, rows or agents (3-13): every vector load is a masked tail. Scalar loops were
    1.6x faster for the step (highway-hard, B = 512: 10.3 against 16.7 ms per step, 1
    thread), so vectorisation is off. `data_dependent`: ops whose output shape depends on
    the data (`nonzero`) stay inside the graph instead of failing it.

    `store_shared`: every intermediate that more than one consumer reads is stored once
    (inductor's `realize_reads_threshold` = 1) instead of recomputed inside each consumer's
    loop. The V2X channel needs it: inductor inlined its hashed loss draws and ring-buffer
    gathers into reductions over vehicles and fields, and the compiled step of
    `highway-hard` with a lossy channel took 185 ms at B = 512 (eager: 54 ms); stored, 53 ms
    under the same load, and 9 ms instead of 67 at B = 128. Without a channel it changes
    nothing measurable (13.4 against 13.5 ms), so it stays opt-in. With it, an intermediate
    of more than 30 ops is stored too (`realize_opcount_threshold`, which was inductor's
    default before torch 2.13 made it unbounded): with torch 2.13 the same step took 201 ms
    again, the hash and noise draws inlined into one giant loop nest, and 32 ms with it
    (eager: 44 ms; measured beside two benchmark processes on the 2 cores).
    """
    options = dict(STATIC_OPTIONS)
    if store_shared:
        options["realize_reads_threshold"] = 1
        options["realize_opcount_threshold"] = 30
    compiled = torch.compile(fn, dynamic=False, fullgraph=True, options=options)
    if not data_dependent:
        return eager_on_failure(compiled, fn)

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True):
            return compiled(*args, **kwargs)

    return eager_on_failure(run, fn)


class CompileFallbackWarning(RuntimeWarning):
    """A compiled function failed where its eager reference ran: the process steps eagerly
    from there on (slower, and equal to the compiled results only to float rounding)."""


def eager_on_failure(compiled: Callable[..., Any], eager: Callable[..., Any]) -> Callable[..., Any]:
    """`compiled`, or `eager` from the first call on which `compiled` raises and `eager` does
    not, with one `CompileFallbackWarning` that names the function and the error.

    Compiling is a default chosen for speed (`default_compile`), so it must not stop a run that
    eager would finish: paper-preset runs of 2026-12-25 died minutes in on an inductor kernel's
    own bounds check ("index out of bounds" in its C++; see `STATIC_OPTIONS` for that cause),
    and a kernel loaded from a damaged cache fails the same way. An error that eager raises
    too is the function's own and is raised as is.
    The functions compiled here return new tensors and write none of their inputs, so the
    eager call sees the inputs the compiled one got."""
    fallen_back = False

    @functools.wraps(eager)
    def call(*args: Any, **kwargs: Any) -> Any:
        nonlocal fallen_back
        if fallen_back:
            return eager(*args, **kwargs)
        try:
            return compiled(*args, **kwargs)
        except Exception as error:
            result = eager(*args, **kwargs)  # raises the function's own error, if it has one
            fallen_back = True
            warnings.warn(
                CompileFallbackWarning(
                    f"the compiled {function_name(eager)} failed ({describe(error)}); this "
                    "process runs it eagerly from now on. If inductor's cache was damaged, remove "
                    f"{inductor_cache_dir()} (or set TORCHINDUCTOR_CACHE_DIR) and run again."
                ),
                stacklevel=2,
            )
            return result

    return call


def describe(error: BaseException) -> str:
    """The error's type and first line, and its cause's (inductor wraps the compiler's error:
    "BackendCompilerFailed: backend='inductor' raised:")."""

    def line(e: BaseException) -> str:
        first = (str(e).strip().splitlines() or [""])[0]
        return f"{type(e).__name__}: {first[:300]}"

    cause = getattr(error, "inner_exception", None) or error.__cause__
    return line(error) + (f"; {line(cause)}" if cause is not None else "")


def function_name(fn: Callable[..., Any]) -> str:
    """`fn`'s qualified name, through `functools.partial`."""
    while isinstance(fn, functools.partial):
        fn = fn.func
    return getattr(fn, "__qualname__", repr(fn))


def inductor_cache_dir() -> str:
    """Where inductor keeps its compiled kernels between processes."""
    try:
        from torch._inductor.runtime.cache_dir_utils import cache_dir

        return cache_dir()
    except Exception:  # a private module of torch: its place may change between versions
        return "inductor's cache directory (TORCHINDUCTOR_CACHE_DIR)"

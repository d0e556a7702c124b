"""torch.compile with the settings this project's batched code runs fastest with on a CPU."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import torch


def compile_static(fn: Callable[..., Any], *, data_dependent: bool = False) -> Callable[..., Any]:
    """`fn` compiled as one graph for fixed shapes (`fullgraph`, `dynamic=False`).

    Inductor's SIMD code vectorises the innermost dimension, which here is a handful of
    vehicles, rows or agents (3-13): every vector load is a masked tail. Scalar loops were
    1.6x faster for the step (highway-hard, B = 512: 10.3 against 16.7 ms per step, 1
    thread), so vectorisation is off. `data_dependent`: ops whose output shape depends on
    the data (`nonzero`) stay inside the graph instead of failing it.
    """
    compiled = torch.compile(fn, dynamic=False, fullgraph=True, options={"cpp.vec_isa_ok": False})
    if not data_dependent:
        return compiled

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True):
            return compiled(*args, **kwargs)

    return run

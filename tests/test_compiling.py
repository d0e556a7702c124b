"""A compiled function that fails where its eager reference runs falls back to eager, says so
once, and gives the eager results; an error of the function itself is raised as is."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings

import pytest
import torch

import safecav
from safecav import compiling
from safecav.compiling import CompileFallbackWarning, eager_on_failure


def _double(x: torch.Tensor) -> torch.Tensor:
    if (x < 0).any():
        raise ValueError("x: must be non-negative")
    return 2.0 * x


def _broken_kernel(*args, **kwargs):
    raise RuntimeError("kernel, cache/ab.main.cpp:1313, index out of bounds: 0 <= tmp10 < 25L")


def test_a_failing_compiled_call_runs_eagerly_from_then_on_with_one_warning():
    calls = []

    def compiled(x):
        calls.append(x)
        _broken_kernel()

    step = eager_on_failure(compiled, functools.partial(_double))
    with pytest.warns(CompileFallbackWarning, match=r"compiled _double failed \(RuntimeError"):
        assert torch.equal(step(torch.ones(3)), torch.full((3,), 2.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        assert torch.equal(step(torch.arange(3.0)), torch.tensor([0.0, 2.0, 4.0]))
    assert len(calls) == 1  # the compiled function is not tried again


def test_an_error_of_the_function_itself_is_raised_and_compiled_stays_on():
    tried = []

    def compiled(x):
        tried.append(x)
        return _double(x)

    step = eager_on_failure(compiled, _double)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="x: must be non-negative"):
            step(-torch.ones(2))
        assert torch.equal(step(torch.ones(2)), torch.full((2,), 2.0))
    assert len(tried) == 2


def test_a_working_compiled_function_is_what_runs():
    step = eager_on_failure(lambda x: x + 1.0, _double)
    assert torch.equal(step(torch.ones(2)), torch.full((2,), 2.0))


@pytest.mark.parametrize("scenario", ["highway-hard", "intersection"])
@pytest.mark.parametrize("shield", ["mask", "off"])
def test_an_env_whose_compiled_step_fails_steps_as_the_eager_env(monkeypatch, scenario, shield):
    """Every graph of the compiled step (physics, exits, settling, verdict; or the fused
    unshielded step) fails here as a damaged inductor cache made one fail: the env goes on and
    gives the eager env's results bit for bit."""
    kw = {"num_envs": 4, "seed": 7, "shield": shield, "invalid_action": "substitute"}
    eager = safecav.make(scenario, **kw)
    monkeypatch.setattr(torch, "compile", lambda fn, **options: _broken_kernel)
    broken = safecav.make(scenario, compile=True, **kw)
    generator = torch.Generator().manual_seed(3)
    with pytest.warns(CompileFallbackWarning):
        eager.reset()
        broken.reset()
        for _ in range(8):
            actions = torch.randint(0, 7, (4, eager.num_agents), generator=generator)
            out_e, out_b = eager.step(actions), broken.step(actions)
            obs_e, obs_b = out_e[0], out_b[0]
            for key in obs_e:
                assert torch.equal(obs_b[key], obs_e[key]), key
            for left, right in zip(out_e[1:5], out_b[1:5], strict=True):
                assert torch.equal(left, right)
            assert torch.equal(broken.state.pos, eager.state.pos)
    assert compiling.function_name(_double) == "_double"


AFTER_ANOTHER_GRAPH = """
import torch
from safecav import compiling
if {probe_first}:
    assert compiling.compiler_works()
else:  # a third party compiles first, with inductor's default options
    torch.compile(lambda x: (x * 2.0 + 1.0).sum(-1))(torch.randn(64, 37))
step = compiling.compile_static(lambda x, i: (x[i] * 3.0 - 1.0).sum(-1))
step(torch.randn(64, 37), torch.randint(0, 64, (50,)))
"""


@pytest.mark.skipif(not compiling.compiler_available(), reason="no C++ compiler for inductor")
@pytest.mark.parametrize("probe_first", [True, False])
def test_a_graph_compiles_scalar_whatever_the_process_compiled_before(tmp_path, probe_first):
    """Inductor picks its SIMD sets once per process, under the graph compiled first: neither
    the probe of `compiler_works` nor another library's graph may make this project's graphs
    vectorised (a fresh process, with a cache of its own; the C++ of every graph read from
    inductor's output-code log)."""
    env = {
        **os.environ,
        "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor"),
        "TORCH_LOGS": "output_code",
    }
    out = subprocess.run(
        [sys.executable, "-c", AFTER_ANOTHER_GRAPH.format(probe_first=probe_first)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    graphs = out.stderr.split("Output code")[1:]
    assert len(graphs) >= 2, out.stderr[-2000:]
    if not probe_first:
        assert "at::vec" in graphs[0]  # the other library's graph: vectorised, as it asked
    # This project's graphs, the probe's included when it ran first.
    ours = graphs if probe_first else graphs[1:]
    assert not any("at::vec" in code for code in ours)

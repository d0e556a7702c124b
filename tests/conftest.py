import pytest
import torch

import safecav
from safecav.compiling import compiler_available

requires_compiler = pytest.mark.skipif(
    not compiler_available(), reason="torch.compile needs a C++ compiler"
)
"""Marks a test that compiles with torch.compile (inductor builds C++ on a CPU)."""


def random_actions(info, gen):
    """Uniform among available actions, [B, A]."""
    avail = info["available_actions"].float()
    b, a, k = avail.shape
    return torch.multinomial(avail.view(-1, k), 1, generator=gen).view(b, a)


def safe_random_actions(info, env, gen):
    """Uniform among the shield's safe actions (the emergency stop where none), [B, A]."""
    safe = info["safe_actions"]
    score = torch.rand(safe.shape, generator=gen).masked_fill(~safe, -1.0)
    return torch.where(safe.any(-1), score.argmax(-1), env.emergency_stop)


def make(name, **kw):
    return safecav.make(name, **kw)


# The suite runs on 2 shared cores: small tensor ops are fastest (and least disturbed by
# other processes) on one intra-op thread.
torch.set_num_threads(1)

"""The seed protocol: which episode seeds train a policy and which test it.

A leaf module (it imports nothing of safecav), so that the trainer, the evaluation, the
harness and the benchmarks all read the one definition.
"""

from __future__ import annotations

TEST_SEED_BASE = 1_000_000
"""First test seed: training seeds lie in [0, TEST_SEED_BASE), evaluation of a trained policy
in [TEST_SEED_BASE, ...), so no test episode (keyed by seed, lane, episode) was seen in
training."""


def is_test_seed(seed: int) -> bool:
    """Whether episodes of `seed` lie in the test range (never trained on)."""
    return seed >= TEST_SEED_BASE


__all__ = ["TEST_SEED_BASE", "is_test_seed"]

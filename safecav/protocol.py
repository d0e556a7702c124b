"""The seed protocol: which episode seeds train a policy, which choose its checkpoint and which
test it.

A leaf module (it imports nothing of safecav), so that the trainer, the evaluation, the
harness and the benchmarks all read the one definition.
"""

from __future__ import annotations

TEST_SEED_BASE = 1_000_000
"""First test seed: training seeds lie in [0, TEST_SEED_BASE), evaluation of a trained policy
in [TEST_SEED_BASE, ...), so no test episode (keyed by seed, lane, episode) was seen in
training."""


VALIDATION_SEED_BASE = 500_000
"""First validation seed: training seeds lie in [0, VALIDATION_SEED_BASE), and the run of
training seed s chooses its checkpoint on the episodes of VALIDATION_SEED_BASE + s, below
TEST_SEED_BASE: the episodes that choose a checkpoint are neither trained on nor tested."""


def validation_seed(training_seed: int) -> int:
    """The validation seed of the run of `training_seed`."""
    if not 0 <= training_seed < VALIDATION_SEED_BASE:
        raise ValueError(
            f"a training seed lies in [0, {VALIDATION_SEED_BASE}), got {training_seed}"
        )
    return VALIDATION_SEED_BASE + training_seed


def is_test_seed(seed: int) -> bool:
    """Whether episodes of `seed` lie in the test range (never trained on)."""
    return seed >= TEST_SEED_BASE


__all__ = ["TEST_SEED_BASE", "VALIDATION_SEED_BASE", "is_test_seed", "validation_seed"]

"""The fast first-True search against torch's argmax."""

from __future__ import annotations

import pytest
import torch

from safecav.safety.reductions import first_true


@pytest.mark.parametrize("points", [1, 7, 25, 300])
def test_first_true_against_argmax(points):
    gen = torch.Generator().manual_seed(points)
    mask = torch.rand(400, points, generator=gen) < min(0.5, 2.0 / points)
    want = torch.where(mask.any(-1), mask.to(torch.uint8).argmax(-1), points)
    assert (want == points).any() and (want < points).any()
    assert torch.equal(first_true(mask), want)

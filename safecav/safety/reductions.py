"""Reductions over a short last dimension, as fast as this CPU build of torch runs them.

The shield's tensors keep their points in the last dimension (25-80 long), and torch's
`argmax` over such a dimension takes about 5 ns per element eagerly on a CPU, against 0.8 ns
for `first_true`, which gives argmax's answer from a byte product and maximum
(`python -m benchmarks.timing.op_costs`, docs/benchmarks/shield-latency.md, torch 2.13).
Written by hand because no library offers it: the cost is a property of torch's CPU kernels,
not of the operation. (A `min(-1)` with its index rebuilt the same way, through the dimension
moved first, measured no faster in the shield's verdict: 1.02x on highway-hard, 0.99x at the
intersection, `benchmarks.timing.shield_ab`.)
"""

from __future__ import annotations

import torch


def first_true(mask: torch.Tensor) -> torch.Tensor:
    """Index of the first True along the last dimension, [...] long; its length P where there
    is none. Through the largest of `mask` times P, P - 1, ..., 1 in bytes."""
    points = mask.shape[-1]
    if points > 255:
        first = mask.to(torch.uint8).argmax(-1)
        return torch.where(mask.any(-1), first, points)
    desc = torch.arange(points, 0, -1, dtype=torch.uint8, device=mask.device)
    return points - (mask * desc).amax(-1).to(torch.long)

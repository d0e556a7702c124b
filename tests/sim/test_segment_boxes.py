"""The sight line's building test (`sensing.segment_hits_boxes`): closed-form cases, and the
batched slab test against a plain one segment and one box at a time."""

from __future__ import annotations

import pytest
import torch

from safecav.sim.sensing import segment_hits_boxes

BOX = torch.tensor([[0.0, 0.0, 10.0, 4.0]], dtype=torch.float64)  # x 0..10 m, y 0..4 m


def plain_slab(p0: list[float], p1: list[float], box: list[float], eps: float = 1e-9) -> bool:
    """The slab test of one segment against one box, with Python floats (IEEE doubles)."""
    t_near, t_far = -float("inf"), float("inf")
    for axis in (0, 1):
        d = p1[axis] - p0[axis]
        inv = 1.0 / (eps if abs(d) < eps else d)
        t1 = (box[axis] - p0[axis]) * inv
        t2 = (box[2 + axis] - p0[axis]) * inv
        t_near = max(t_near, min(t1, t2))
        t_far = min(t_far, max(t1, t2))
    return t_near <= t_far and t_far >= 0 and t_near <= 1


@pytest.mark.parametrize(
    ("p0", "p1", "hits"),
    [
        ((-5.0, 2.0), (15.0, 2.0), True),  # straight through
        ((-5.0, 2.0), (-1.0, 2.0), False),  # stops short of the box
        ((11.0, 2.0), (15.0, 2.0), False),  # starts beyond it
        ((2.0, 1.0), (3.0, 2.0), True),  # wholly inside
        ((-5.0, 5.0), (15.0, 5.0), False),  # parallel, 1 m above
        ((-5.0, -5.0), (15.0, 15.0), True),  # diagonal through
        ((-2.0, 2.0), (2.0, 6.0), True),  # cuts the corner at (0, 4)
        ((-2.0, 3.0), (2.0, 7.0), False),  # passes 1 m outside that corner
        ((5.0, 8.0), (5.0, 8.0), False),  # a point outside
    ],
)
def test_closed_form_cases(p0, p1, hits):
    got = segment_hits_boxes(
        torch.tensor(p0, dtype=torch.float64), torch.tensor(p1, dtype=torch.float64), BOX
    )
    assert bool(got) is hits


def test_batched_equals_one_segment_and_box_at_a_time():
    gen = torch.Generator().manual_seed(7)
    boxes = torch.tensor(
        [[-30, -30, -8, -8], [8, -30, 30, -8], [-30, 8, -8, 30], [8, 8, 30, 30]],
        dtype=torch.float64,
    )
    p0 = torch.round((torch.rand(3, 40, 2, generator=gen, dtype=torch.float64) - 0.5) * 80)
    p1 = torch.round((torch.rand(3, 40, 2, generator=gen, dtype=torch.float64) - 0.5) * 80)
    p1[0, :10, 0] = p0[0, :10, 0]  # vertical segments: the slab's near-zero direction
    p1[1, :10] = p0[1, :10]  # points
    got = segment_hits_boxes(p0, p1, boxes)  # [3, 40]
    assert got.shape == (3, 40)
    want = [
        [
            any(plain_slab(p0[i, j].tolist(), p1[i, j].tolist(), b.tolist()) for b in boxes)
            for j in range(40)
        ]
        for i in range(3)
    ]
    assert got.tolist() == want
    assert 10 < int(got.sum()) < 110  # both answers are well represented


def test_a_start_broadcast_over_the_ends():
    # The sensing passes each observer expanded over its targets.
    start = torch.tensor([-5.0, 2.0], dtype=torch.float64).expand(3, 2)
    ends = torch.tensor([[15.0, 2.0], [-1.0, 2.0], [5.0, 2.0]], dtype=torch.float64)
    assert segment_hits_boxes(start, ends, BOX).tolist() == [True, False, True]

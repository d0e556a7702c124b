"""Which points along straight lanes known vehicles hide from the ego, tested only where they can.

The shield asks, for the points of a lane (behind the ego for `hidden.py`, along the junction's
approach lanes for `phantoms.py`), whether a known vehicle stands on the sight line from the
ego, with the sensors' own occlusion model (`safecav.sim.sensing.hides_sight_line`, computed
here on components). Testing every point against every vehicle is a [B, A, L, P, N] tensor:
1.9 million elements per operation at B = 512 on highway-hard, and two thirds of the shield's
step. Most pairs cannot decide it: a vehicle hides a point only when it stands within its
radius of the sight line, and every sight line to a lane's points lies in the triangle of the
ego and the lane's first and last point (a lane is a straight line). So the pairs of a lane
and a vehicle are screened first by the vehicle's distance to that triangle, on [R, N] for the
R lanes that have a point to test (the lane changes' target lanes, the crossing lanes in
range), and the exact test runs on the pairs that pass.

The screen only drops pairs that the exact test would reject, so the answer is the exact
test's, bit for bit: the exact test runs on the same values with the same arithmetic, and its
three comparisons become one that is equivalent in floating point (`first_hidden`).
`SCREEN_MARGIN` widens the screen far beyond the rounding of either computation. Only the
first hidden point of a lane counts for both callers, so that is what comes back.
"""

from __future__ import annotations

import torch

from safecav.compiling import nothing_selected
from safecav.safety.reductions import first_true

SCREEN_MARGIN = 0.05
"""How much further than its radius from the triangle a vehicle still gets the exact test [m]:
float32 rounding of positions within a few kilometres is below 1 mm."""


def _segment_distance2(px, py, ax, ay, bx, by) -> torch.Tensor:
    """Squared distance of the points (px, py) to the segments from (ax, ay) to (bx, by)
    [m^2]."""
    abx, aby = bx - ax, by - ay
    apx, apy = px - ax, py - ay
    len2 = abx * abx + aby * aby
    t = ((apx * abx + apy * aby) / len2.clamp(min=1e-12)).clamp(0.0, 1.0)
    offx, offy = apx - t * abx, apy - t * aby
    return offx * offx + offy * offy


def _near_triangle(px, py, ax, ay, bx, by, reach: torch.Tensor) -> torch.Tensor:
    """Whether the points (px, py) lie within `reach` of the triangle of the origin, (ax, ay)
    and (bx, by): inside it, or that near one of its edges."""
    zero = torch.zeros_like(ax)
    reach2 = reach * reach
    near = (
        (_segment_distance2(px, py, zero, zero, ax, ay) < reach2)
        | (_segment_distance2(px, py, zero, zero, bx, by) < reach2)
        | (_segment_distance2(px, py, ax, ay, bx, by) < reach2)
    )
    # The sign of (v - u) x (p - u) for each edge u -> v.
    s1 = ax * py - ay * px
    s2 = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    s3 = -bx * (py - by) + by * (px - bx)
    inside = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    return near | inside


def first_hidden(
    lx: torch.Tensor,  # [R, P] points of R lanes relative to their ego, x, collinear per lane [m]
    ly: torch.Tensor,  # [R, P] and y [m]
    test: torch.Tensor,  # [R, P] bool, the points whose answer is needed
    ox: torch.Tensor,  # [E, N] vehicle centres relative to each ego, x [m]
    oy: torch.Tensor,  # [E, N] and y [m]
    radius: torch.Tensor,  # [E, N] their occlusion radii [m]
    known: torch.Tensor,  # [E, N] bool, the vehicles that occlude (those the ego knows)
    owner: torch.Tensor,  # [R] long, the ego (row of ox, oy, radius, known) of every lane
) -> torch.Tensor:
    """Index of the first `test` point of each lane that a known vehicle of its ego hides, [R]
    long, P where none: the same as the first point where `known & hides_sight_line(occluder,
    line, radius)` holds for some vehicle, computed on the pairs of a lane and a vehicle that
    can hide one of its points (module docstring). Components come apart: a trailing
    dimension of 2 makes every operation several times slower; gathers go through
    `index_select`, four times faster than advanced indexing here."""
    rows, points = test.shape
    # Only the lanes with a point to test are screened, each against its ego's vehicles:
    # [R'] rows, [N, R'] pairs, vehicles first so that the lanes' values broadcast along the
    # contiguous dimension (over [R', N] a short last dimension makes each operation 4-8x
    # slower).
    live = test.any(-1).nonzero().squeeze(1)
    first = torch.full((rows,), points, dtype=torch.long, device=test.device)
    if nothing_selected(live):
        return first
    lanes = live.shape[0]
    own = owner.index_select(0, live)
    ox_r, oy_r = ox.t().index_select(1, own), oy.t().index_select(1, own)
    radius_r = radius.t().index_select(1, own)

    def end(x: torch.Tensor, at: int) -> torch.Tensor:  # [R, P] -> [1, R']
        return x[:, at].index_select(0, live).unsqueeze(0)

    # The triangle of the ego and the lane's end points holds every sight line to the lane.
    near = _near_triangle(
        ox_r, oy_r, end(lx, 0), end(ly, 0), end(lx, -1), end(ly, -1), radius_r + SCREEN_MARGIN
    )  # [N, R']
    pair = (near & known.t().index_select(1, own)).view(-1).nonzero().squeeze(1)  # [S]
    ir = live.index_select(0, torch.remainder(pair, lanes))
    # The exact test (`hides_sight_line`) on the pairs that passed, [S, P], with the same
    # arithmetic on the same values (points first measured slower: the gathers then run over
    # a strided dimension).
    px, py = lx.index_select(0, ir), ly.index_select(0, ir)
    qx = ox_r.view(-1).index_select(0, pair).unsqueeze(1)
    qy = oy_r.view(-1).index_select(0, pair).unsqueeze(1)
    r = radius_r.view(-1).index_select(0, pair).unsqueeze(1)
    len2 = px * px + py * py
    dot = qx * px + qy * py
    cross = qx * py - qy * px
    # (dot > 0) & (dot < len2) & (cross^2 < r^2 len2) as one comparison: for finite floats
    # y - x > 0 exactly when x < y (the difference is rounded to nearest, with subnormals it
    # is 0 only where x == y), and a nan anywhere is False either way.
    # Comparisons are several times slower than arithmetic on a CPU.
    margin = torch.minimum(torch.minimum(dot, len2 - dot), r * r * len2 - cross * cross)
    hides = (margin > 0) & test.index_select(0, ir)
    return first.scatter_reduce(0, ir, first_true(hides), reduce="amin")

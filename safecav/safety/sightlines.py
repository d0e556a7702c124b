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
test's, bit for bit: the exact test runs on the same values with the same operations.
`SCREEN_MARGIN` widens the screen far beyond the rounding of either computation.
"""

from __future__ import annotations

import torch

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


def vehicles_hide(
    lx: torch.Tensor,  # [B, A, L, P] points relative to the ego, x, collinear along each lane [m]
    ly: torch.Tensor,  # [B, A, L, P] and y [m]
    test: torch.Tensor,  # [B, A, L, P] bool, the points whose answer is needed
    ox: torch.Tensor,  # [B, A, N] vehicle centres relative to the ego, x [m]
    oy: torch.Tensor,  # [B, A, N] and y [m]
    radius: torch.Tensor,  # [B, A, N] their occlusion radii [m]
    known: torch.Tensor,  # [B, A, N] bool, the vehicles that occlude (those the ego knows)
) -> torch.Tensor:
    """Which `test` points a known vehicle hides from the ego, [B, A, L, P] bool: the same as
    `known & hides_sight_line(occluder, line, radius)` for any vehicle, computed on the pairs
    of a lane and a vehicle that can hide one of its points (module docstring). False where
    `test` is False. Components come apart: a trailing dimension of 2 makes every operation
    several times slower."""
    b, a, lanes, points = test.shape
    # Only the lanes with a point to test are screened (at most the lane changes' target lanes
    # of the live agents), each a row of its own: [R] indices, lexicographic as `nonzero` of
    # the full table would give them.
    rb, ra, rl = test.any(-1).nonzero(as_tuple=True)
    row_x, row_y = lx[rb, ra, rl], ly[rb, ra, rl]  # [R, P]
    ox_r, oy_r = ox[rb, ra], oy[rb, ra]  # [R, N]
    radius_r = radius[rb, ra]
    # The triangle of the ego and the lane's end points holds every sight line to the lane.
    near = _near_triangle(
        ox_r,
        oy_r,
        row_x[:, :1],
        row_y[:, :1],
        row_x[:, -1:],
        row_y[:, -1:],
        radius_r + SCREEN_MARGIN,
    )  # [R, N]
    ir, ik = (near & known[rb, ra]).nonzero(as_tuple=True)
    ib, ia, il = rb[ir], ra[ir], rl[ir]
    # The exact test (`hides_sight_line`) on the pairs that passed, [S, P], with the same
    # operations on the same values.
    px, py = row_x[ir], row_y[ir]
    qx, qy = ox_r[ir, ik].unsqueeze(1), oy_r[ir, ik].unsqueeze(1)
    r = radius_r[ir, ik].unsqueeze(1)
    len2 = px * px + py * py
    dot = qx * px + qy * py
    cross = qx * py - qy * px
    hides = (dot > 0) & (dot < len2) & (cross * cross < r * r * len2) & test[ib, ia, il]
    row = (ib * a + ia) * lanes + il
    count = torch.zeros(b * a * lanes, points, dtype=torch.int32, device=test.device)
    count.index_add_(0, row, hides.to(torch.int32))
    return (count > 0).view(b, a, lanes, points)

"""Barrier functions of the shield (the paper's safety distances) and their discrete CBF rows.

Every relevant vehicle becomes one *row*: a pair (ego, other) on a common axis, with the other
either in front of the ego (front role, the paper's h_f) or behind it (rear role, h_b). For
vehicles on the ego's road the axis is the Frenet progress s; for crossing traffic it is the
distance to the conflict point (a virtual vehicle, see `relevant.py`). The row stores only what
the barriers need, so the same formulas serve both cases.

Each row carries two barriers: the paper's h = gap - D_f (or D_l), and the bumper-gap barrier
h_gap = gap - D. The second is needed because the paper's D_f turns negative when the front
vehicle is much faster (its braking distance exceeds the ego's), which would accept two bodies
overlapping side by side during a lane change.

Discrete-time CBF (docs/design.md "The safety shield"): with the one-step prediction under constant
acceleration, an action is safe when some admissible u gives h(x_{t+1}) >= (1 - gamma dt) h(x_t)
for every barrier of every row. Rows a lane change newly brings in (`fresh`) must moreover be
safe after the step, h(x_{t+1}) >= 0: a CBF only slows the approach to the boundary, so it
would let a car start a lane change into a gap that is already too short.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def following_distance(
    v: torch.Tensor,
    v_f: torch.Tensor,
    c1: float,
    c2: float,
    buffer: float,
    a_max: float,
    a_f_max: float,
) -> torch.Tensor:
    """Paper's safety following distance D_f(v, v_f) [m] for an ego at v behind a vehicle at v_f.

    c1 v (reaction) + c2 (v^2 / 2|a_max| - v_f^2 / 2|a_f,max|) (hard braking) + D; speeds [m/s],
    decelerations [m/s^2]; broadcasts.
    """
    return c1 * v + c2 * (v * v / (2.0 * a_max) - v_f * v_f / (2.0 * a_f_max)) + buffer


def leading_distance(
    v: torch.Tensor,
    v_b: torch.Tensor,
    c1: float,
    c2: float,
    buffer: float,
    a_max: float,
    a_b_max: float,
) -> torch.Tensor:
    """Paper's safety leading distance D_l(v, v_b) [m] for an ego at v ahead of a vehicle at v_b."""
    return c1 * v_b + c2 * (v_b * v_b / (2.0 * a_b_max) - v * v / (2.0 * a_max)) + buffer


BIG = 1.0e6
"""Penalty [m] that switches a row off: a row applies where its `pen` is 0 and not where it is
>= BIG / 2. Adding penalties is several times faster than boolean selections on a CPU, and an
off row's right-hand side becomes so large that it bounds nothing."""


@dataclass
class Rows:
    """Barrier rows; tensor fields broadcast to the rows' shape (e.g. [B, A, G, J]).

    `gap` is the centre-to-centre separation along the row's axis in the role's direction
    (other minus ego for a front row, ego minus other for a rear row) [m]; `half` the part of
    it the two bodies take up (half lengths, plus half widths for crossing traffic) [m];
    `travel` and `v_next` the other vehicle's predicted one-step travel [m] and speed [m/s]
    (its worst case where unknown); `gdt` the row's gamma * dt [-].
    """

    pen: torch.Tensor  # [m] 0: the row applies; >= BIG / 2: it does not
    front: torch.Tensor  # bool, True: other in front of the ego (h_f); False: behind (h_b)
    gap: torch.Tensor  # [m]
    half: torch.Tensor  # [m]
    v_other: torch.Tensor  # [m/s]
    v_next: torch.Tensor  # [m/s]
    travel: torch.Tensor  # [m]
    gdt: torch.Tensor | float  # [-]
    fresh: torch.Tensor | float = 0.0  # 1: brought in by a lane change, must hold after the step
    phantom: torch.Tensor | float = 0.0  # 1: an assumed vehicle the ego cannot see
    shortfall: torch.Tensor | float = 0.0  # [m] how much less than v dt + kappa u dt^2 the ego
    # may progress along its road this step (turned against it); rear rows carry it

    @property
    def valid(self) -> torch.Tensor:
        """Whether each row applies (bool)."""
        return self.pen < 0.5 * BIG

    def map(self, fn) -> Rows:
        """Apply `fn` to every tensor field (e.g. an index_select or an expand)."""
        return Rows(
            **{k: fn(v) if isinstance(v, torch.Tensor) else v for k, v in self.__dict__.items()}
        )


@dataclass(frozen=True)
class BarrierParams:
    """Constants of the barriers and of the one-step prediction."""

    c1: float  # [s]
    c2: float  # [-]
    buffer: float  # [m]
    a_max: float  # |max braking deceleration| of every vehicle [m/s^2]
    dt: float  # decision step [s]
    kappa: float  # ego travel = v dt + kappa u dt^2 [-] (the simulator's Euler sub-steps)


def barrier(
    rows: Rows, v: torch.Tensor, v_other: torch.Tensor, gap: torch.Tensor, p: BarrierParams
) -> torch.Tensor:
    """Paper's h [m] for ego speed `v`, the other's speed `v_other` and separation `gap`."""
    d_f = following_distance(v, v_other, p.c1, p.c2, p.buffer, p.a_max, p.a_max)
    d_l = leading_distance(v, v_other, p.c1, p.c2, p.buffer, p.a_max, p.a_max)
    return gap - rows.half - torch.where(rows.front, d_f, d_l)


def barrier_next(
    rows: Rows, v: torch.Tensor, u: torch.Tensor, p: BarrierParams
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact (h, h_gap) [m] after one step with ego acceleration `u` [m/s^2] (u >= -v/dt), the
    ego progressing `shortfall` less than it travels."""
    ego_travel = v * p.dt + p.kappa * u * p.dt * p.dt
    sign = torch.where(rows.front, 1.0, -1.0).to(v.dtype)
    gap = rows.gap + sign * (rows.travel - ego_travel) - rows.shortfall
    return barrier(rows, v + u * p.dt, rows.v_next, gap, p), gap - rows.half - p.buffer


def required(rows: Rows, h_now: torch.Tensor) -> torch.Tensor:
    """Right-hand side of the discrete CBF condition: h(x_{t+1}) >= this [m].

    (1 - gamma dt) h(x_t), and at least 0 for a fresh row.
    """
    rhs = (1.0 - rows.gdt) * h_now
    if isinstance(rows.fresh, float) and rows.fresh == 0.0:
        return rhs
    return rhs - rows.fresh * rhs.clamp(max=0.0)


@dataclass
class RowTerms:
    """The row-dependent parts of a block's linear rows, [B, A, G, J] (off rows: >= BIG / 2).

    All rows of a block share their coefficient of u for a given action (see `block_slopes`), so
    only the right-hand side differs from row to row: for an action with band [lo, hi] the
    paper barrier's row is  G u <= c - sign cq q0  with cq = c2 / (2 a_max) and q0 the
    intercept of the chord (front) or tangent (rear) of (v + u dt)^2 over the band, and the gap
    barrier's row is  G_gap u <= h_gap.
    """

    c: torch.Tensor
    h_gap: torch.Tensor
    h_now: torch.Tensor  # paper barrier now [m]
    h_gap_now: torch.Tensor  # gap barrier now [m]


def row_terms(rows: Rows, v: torch.Tensor, p: BarrierParams, front: bool) -> RowTerms:
    """Row terms of a block of rows (all front or all rear); `v` the ego speed [m/s]."""
    dt, cq = p.dt, p.c2 / (2.0 * p.a_max)
    sign = 1.0 if front else -1.0
    vn = rows.v_next
    if front:
        distance = following_distance(v, rows.v_other, p.c1, p.c2, p.buffer, p.a_max, p.a_max)
        c1_term = p.c1 * v
    else:
        distance = leading_distance(v, rows.v_other, p.c1, p.c2, p.buffer, p.a_max, p.a_max)
        c1_term = p.c1 * vn
    h_now = rows.gap - rows.half - distance
    h_gap_now = rows.gap - rows.half - p.buffer
    moved = rows.gap + sign * (rows.travel - v * dt) - rows.half - p.buffer - rows.shortfall
    rhs = (1.0 - rows.gdt) * h_now
    rhs_gap = (1.0 - rows.gdt) * h_gap_now
    c = moved - c1_term + sign * cq * vn * vn - rhs
    h_gap = moved - rhs_gap
    # Fresh rows must hold after the step: subtracting min(rhs, 0) turns the requirement into
    # max(rhs, 0). Done last, where the group dimension comes in (broadcasts are slow on a CPU).
    if isinstance(rows.fresh, float) and rows.fresh == 0.0:
        return RowTerms(c=c + rows.pen, h_gap=h_gap + rows.pen, h_now=h_now, h_gap_now=h_gap_now)
    c = c + (rows.pen + rows.fresh * rhs.clamp(max=0.0))
    h_gap = h_gap + (rows.pen + rows.fresh * rhs_gap.clamp(max=0.0))
    return RowTerms(c=c, h_gap=h_gap, h_now=h_now, h_gap_now=h_gap_now)


def block_slopes(
    slope: torch.Tensor, p: BarrierParams
) -> tuple[torch.Tensor, torch.Tensor, float, float]:
    """Coefficients of u shared by all rows of a block: (front, rear) for the paper barrier and
    (front, rear) for the gap barrier; `slope` from `band_terms`.

    Front rows bound u from above (G > 0), rear rows from below (G < 0); the gap rows' G is a
    constant (no v^2 term). A tiny floor keeps |G| > 0 so the sign never degenerates.
    h(x_{t+1}) holds the ego's (v + u dt)^2 through the hard-braking term. Its sign makes the
    term concave in u for a front row and convex for a rear row, so a linear bound that is
    never above h(x_{t+1}) on the band [lo, hi] exists in both cases: the chord of
    (v + u dt)^2 over [lo, hi] for a front row (the square lies below its chord there), its
    tangent at the band's middle for a rear row (a convex square lies above its tangents).
    Both have the slope dt (2v + (lo + hi) dt) and err by at most c2 dt^2 (hi - lo)^2 /
    (8 a_max) (about 2 mm for the brake band), only on the safe side: every u the QP accepts
    meets the exact condition (tests/safety/test_safety_barriers.py). A linearisation at u_nom would
    be tighter in the middle but could accept an unsafe u at the band's end.
    """
    k_term = max(p.kappa * p.dt * p.dt, TINY)
    cq = p.c2 / (2.0 * p.a_max)
    return k_term + p.c1 * p.dt + cq * slope, -k_term - cq * slope, k_term, -k_term


TINY = 1e-9
"""Smallest |G| of a row, so that G's sign always tells a front from a rear row."""


def band_terms(
    v: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(slope, t0, delta) of each band, shapes of `lo` (see `RowTerms`)."""
    slope = dt * (2.0 * v + (lo + hi) * dt)
    mid = 0.5 * (lo + hi)
    v_mid = v + mid * dt
    t0 = v_mid * v_mid - slope * mid
    half_width = 0.5 * (hi - lo) * dt
    return slope, t0, half_width * half_width

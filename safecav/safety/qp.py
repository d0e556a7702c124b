"""Exact batched solver of the shield's one-dimensional CBF-QPs.

Each QP is  min 0.5 (u - u_nom)^2  s.t.  g_j u <= h_j (j = 1..J),  lb <= u <= ub  over a scalar
u. Its feasible set is the interval [max(lb, max_{g<0} h/g), min(ub, min_{g>0} h/g)] (rows with
g = 0 need h >= 0), and the minimiser is u_nom clipped to it. This is hand-written because a
general QP library (OSQP, Clarabel, DAQP through qpsolvers) solves one QP per call and none
solves batches of scalar QPs in torch; the closed form is exact and costs a few tensor
reductions for all [B, A, K] QPs at once. tests/safety/test_safety_qp.py checks it against
qpsolvers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RowBounds:
    """What a block of rows implies for u, shaped like the batch (rows reduced)."""

    lower: torch.Tensor  # max over g < 0 of h / g (-inf: none) [m/s^2]
    lower_row: torch.Tensor  # long, its row
    upper: torch.Tensor  # min over g > 0 of h / g (+inf: none) [m/s^2]
    upper_row: torch.Tensor  # long
    zero_ok: torch.Tensor | None  # bool, every row with g = 0 has h >= -tol (None: no such row)
    zero_row: torch.Tensor | None  # long, first violated g = 0 row


def row_bounds(g: torch.Tensor, h: torch.Tensor, tol: float = 1e-6, offset: int = 0) -> RowBounds:
    """Reduce rows `g`, `h` [..., J] to bounds on u; row indices start at `offset`."""
    pos, neg = g > 0, g < 0
    ratio = h / torch.where(pos | neg, g, torch.ones_like(g))
    upper, upper_row = torch.where(pos, ratio, float("inf")).min(-1)
    lower, lower_row = torch.where(neg, ratio, float("-inf")).max(-1)
    zero_bad = ~(pos | neg) & (h < -tol)
    return RowBounds(
        lower,
        lower_row + offset,
        upper,
        upper_row + offset,
        ~zero_bad.any(-1),
        zero_bad.to(torch.uint8).argmax(-1) + offset,
    )


@dataclass
class IntervalSolution:
    """Solution of a batch of scalar QPs, every field shaped like the batch (e.g. [B, A, K])."""

    feasible: torch.Tensor  # bool
    u: torch.Tensor  # minimiser [m/s^2], nan where infeasible
    binding: torch.Tensor  # long: row whose bound is active at u (or empties the set); -1: none
    lower: torch.Tensor  # lower end of the feasible interval [m/s^2]
    upper: torch.Tensor  # upper end [m/s^2]


def solve_bounds(
    rb: RowBounds, lb: torch.Tensor, ub: torch.Tensor, u_nom: torch.Tensor, tol: float = 1e-6
) -> IntervalSolution:
    """Solve the QPs whose rows reduce to `rb`, with box [lb, ub] and target `u_nom`.

    `rb.zero_ok` may be None when no row has g = 0. Comparisons and selections are the slow
    tensor operations on a CPU, so the interval logic uses as few of them as it can.
    """
    lower = torch.maximum(lb, rb.lower)
    upper = torch.minimum(ub, rb.upper)
    feasible = lower <= upper + tol
    if rb.zero_ok is not None:
        feasible = feasible & rb.zero_ok
    u = torch.minimum(torch.maximum(u_nom, lower), upper)
    u = torch.where(feasible, u, float("nan"))
    # The row that bounds u: an upper row below both u_nom and ub clips u_nom (likewise a lower
    # row); where the interval is empty, the upper row below its lower end, else the lower row.
    at_hi = rb.upper < torch.minimum(u_nom, ub)
    at_lo = rb.lower > torch.maximum(u_nom, lb)
    none = torch.full_like(rb.upper_row, -1)
    binding = torch.where(at_hi, rb.upper_row, torch.where(at_lo, rb.lower_row, none))
    empty_by = torch.where(rb.upper < lower, rb.upper_row, rb.lower_row)
    if rb.zero_ok is not None:
        empty_by = torch.where(rb.zero_ok, empty_by, rb.zero_row)
    binding = torch.where(feasible, binding, empty_by)
    return IntervalSolution(feasible=feasible, u=u, binding=binding, lower=lower, upper=upper)


def solve_interval_qp(
    g: torch.Tensor,  # [..., J] row coefficients (0 and h = +inf for unused rows)
    h: torch.Tensor,  # [..., J]
    lb: torch.Tensor,  # [...]
    ub: torch.Tensor,  # [...]
    u_nom: torch.Tensor,  # [...]
    tol: float = 1e-6,
) -> IntervalSolution:
    """Solve every scalar QP of the batch exactly; `tol` absorbs rounding in the comparisons."""
    return solve_bounds(row_bounds(g, h, tol), lb, ub, u_nom, tol)

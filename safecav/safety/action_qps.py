"""From barrier rows to the scalar CBF-QP of every agent and action, and its export.

`action_bounds` turns the rows of every lane-change group (`relevant.all_rows`) into each
action's bounds on u: all rows of a block share their coefficient of u for a given action, so
each block's rows reduce to their smallest right-hand side per group before the actions are
looked at, and the rows of every action are never built. `qpsolvers_form` builds them, for the
export in qpsolvers' conventions (`shield.export_qps`). `QPData` is what `Shield.qp_data` hands
on: both, and the batched solver's answer (`qp.solve_bounds`).
"""

from __future__ import annotations

from typing import NamedTuple, TypedDict

import torch

from safecav.safety.bands import BandTable, action_bands
from safecav.safety.barriers import (
    BarrierParams,
    Rows,
    RowTerms,
    band_terms,
    block_slopes,
    row_terms,
)
from safecav.safety.phantoms import SightMemory
from safecav.safety.qp import IntervalSolution, RowBounds
from safecav.sim.vehicle import VehicleParams


class ActionBounds(NamedTuple):
    """Each action's QP before it is solved; K+1 actions (the emergency stop last) first."""

    terms_front: RowTerms  # [G, B, A, J] row terms of the front rows
    terms_rear: RowTerms  # [G, B, A, J]
    lb: torch.Tensor  # [K+1, B, A] lowest admissible acceleration of the band [m/s^2]
    ub: torch.Tensor  # [K+1, B, A] highest [m/s^2]
    u_nom: torch.Tensor  # [K+1, B, A] the action's nominal acceleration, in [lb, ub] [m/s^2]
    slope: torch.Tensor  # [K+1, B, A] `barriers.band_terms` of the band
    t0: torch.Tensor  # [K+1, B, A]
    delta: torch.Tensor  # [K+1, B, A]
    bounds: RowBounds  # [K+1, B, A] what the rows imply for u (no rows with g = 0)


class QPData(TypedDict):
    """The QPs of every agent and action incl. the emergency stop (index K), `Shield.qp_data`.

    Tensors are laid out with the lane-change group G or the action K+1 first (broadcasts over
    a leading dimension are cheap on a CPU).
    """

    front: Rows  # front rows, broadcastable to [G, B, A, J]
    rear: Rows  # rear rows
    terms_front: RowTerms  # [G, B, A, J]
    terms_rear: RowTerms  # [G, B, A, J]
    lb: torch.Tensor  # [K+1, B, A] [m/s^2]
    ub: torch.Tensor  # [K+1, B, A] [m/s^2]
    u_nom: torch.Tensor  # [K+1, B, A] [m/s^2]
    slope: torch.Tensor  # [K+1, B, A]
    t0: torch.Tensor  # [K+1, B, A]
    delta: torch.Tensor  # [K+1, B, A]
    sol: IntervalSolution  # [K+1, B, A]
    sight: SightMemory | None  # the sight memory to hand on (None without junction phantoms)


def action_bounds(
    front: Rows,  # [G, B, A, J] (broadcastable)
    rear: Rows,
    v: torch.Tensor,  # [B, A] ego speed [m/s]
    changing: torch.Tensor,  # [B, A] bool, the ego is changing lanes (`ego_changing_lanes`)
    bands: BandTable,
    vehicle: VehicleParams,
    params: BarrierParams,
    group: torch.Tensor,  # [K+1] long, the lane-change group of every action
) -> ActionBounds:
    """The bounds on u the rows imply for every action, from the rows of its group."""
    p = params
    vb = v.unsqueeze(0).unsqueeze(-1)  # [1, B, A, 1]
    t_front = row_terms(front, vb, p, front=True)
    t_rear = row_terms(rear, vb, p, front=False)
    dt = p.dt
    low, high, nominal = action_bands(bands, vehicle, v, changing)  # [K+1, B, A]
    # Speed cannot go negative: anything below -v/dt stops the car within the step, which
    # the QP's variable (the step's mean acceleration) expresses as -v/dt.
    lb = torch.maximum(low, -v / dt)
    ub = torch.maximum(high, lb)
    u_nom = torch.minimum(torch.maximum(nominal, lb), ub)
    slope, t0, delta = band_terms(v, lb, ub, dt)
    g_front, g_rear, g_gap_front, g_gap_rear = block_slopes(slope, p)
    cq = p.c2 / (2.0 * p.a_max)
    j = t_front.c.shape[-1]

    c_f, row_f = t_front.c.min(-1)  # [G, B, A]
    c_r, row_r = t_rear.c.min(-1)
    gap_f, gap_row_f = t_front.h_gap.min(-1)
    gap_r, gap_row_r = t_rear.h_gap.min(-1)
    # From groups to actions in one gather per dtype: [G, 4, B, A] -> [K+1, 4, B, A].
    vals = torch.stack([c_f, c_r, gap_f, gap_r], 1).index_select(0, group)
    rows = torch.stack([row_f, row_r + j, gap_row_f + 2 * j, gap_row_r + 3 * j], 1)
    rows = rows.index_select(0, group)
    upper = (vals[:, 0] - cq * (t0 + delta)) / g_front  # [K+1, B, A]
    lower = (vals[:, 1] + cq * t0) / g_rear
    gap_upper = vals[:, 2] * (1.0 / g_gap_front)
    gap_lower = vals[:, 3] * (1.0 / g_gap_rear)
    bounds = RowBounds(
        lower=torch.maximum(lower, gap_lower),
        lower_row=torch.where(gap_lower > lower, rows[:, 3], rows[:, 1]),
        upper=torch.minimum(upper, gap_upper),
        upper_row=torch.where(gap_upper < upper, rows[:, 2], rows[:, 0]),
        zero_ok=None,
        zero_row=None,
    )
    return ActionBounds(t_front, t_rear, lb, ub, u_nom, slope, t0, delta, bounds)


def qpsolvers_form(
    data: QPData,
    group: torch.Tensor,  # [K+1] long, the lane-change group of every action
    params: BarrierParams,
    num_actions: int,  # K, the policy actions (the emergency stop is left out)
) -> dict[str, torch.Tensor]:
    """The QPs of `data` in qpsolvers' conventions, leading dims [B, A, K] (see
    `shield.export_qps` for the keys)."""
    k = num_actions
    sol = data["sol"]
    p = params
    cq = p.c2 / (2.0 * p.a_max)
    grp = group[:k]
    slope, t0, delta = (data[key][:k].unsqueeze(-1) for key in ("slope", "t0", "delta"))
    g_front, g_rear, g_gap_front, g_gap_rear = block_slopes(slope, p)  # [K, B, A, 1]
    tf, tr = data["terms_front"], data["terms_rear"]
    valid_f = data["front"].valid.expand_as(tf.c).index_select(0, grp)  # [K, B, A, J]
    valid_r = data["rear"].valid.expand_as(tr.c).index_select(0, grp)
    zero = torch.zeros(valid_f.shape, dtype=slope.dtype, device=slope.device)
    g = torch.cat(
        [
            torch.where(valid_f, g_front + zero, zero),
            torch.where(valid_r, g_rear + zero, zero),
            torch.where(valid_f, g_gap_front + zero, zero),
            torch.where(valid_r, g_gap_rear + zero, zero),
        ],
        -1,
    )
    h = torch.cat(
        [
            tf.c.index_select(0, grp) - cq * (t0 + delta),
            tr.c.index_select(0, grp) + cq * t0,
            tf.h_gap.index_select(0, grp) + zero,
            tr.h_gap.index_select(0, grp) + zero,
        ],
        -1,
    )
    h = torch.where(torch.cat([valid_f, valid_r, valid_f, valid_r], -1), h, float("inf"))

    def out(x: torch.Tensor) -> torch.Tensor:  # [K(+1), B, A, ...] -> [B, A, K, ...]
        x = x[:k]
        return x.permute(1, 2, 0, *range(3, x.dim()))

    u_nom = out(data["u_nom"])
    return {
        "P": torch.ones_like(u_nom).unsqueeze(-1).unsqueeze(-1),
        "q": (-u_nom).unsqueeze(-1),
        "G": out(g).unsqueeze(-1),
        "h": out(h),
        "lb": out(data["lb"]).unsqueeze(-1),
        "ub": out(data["ub"]).unsqueeze(-1),
        "feasible": out(sol.feasible),
        "u": out(sol.u),
        "binding": out(sol.binding),
    }

"""Safe-set exits: whether the state after a step breaks a barrier row the agent had to keep.

`exit_check` judges from the ego's actual motion (travel along its route and speed from the
simulator) and the other vehicles at the worst case the rows assumed (with executed = verified
this happens only in emergencies); whether some control would have kept the broken row (an
avoidable exit, a loss of the guarantee) or none could; and the kinds of row broken (the row
columns' kinds, `columns.ROW_KINDS`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from safecav.safety.barriers import BarrierParams, Rows, barrier, required
from safecav.safety.context import full_brake, full_throttle, predict
from safecav.sim.vehicle import VehicleParams

EXIT_TOL = 1e-3
"""A row counts as broken when h(x_{t+1}) falls short of its requirement by more than this [m]
(the linear rows are conservative by up to ~2 mm; the simulator's speed-dependent drag moves the
realised travel by well under 0.1 mm per step)."""


def _group(x, group: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """A rows field broadcast to `shape` [G, B, A, J], taken at `group` [B, A] -> [B, A, J]."""
    if not isinstance(x, torch.Tensor):
        x = torch.tensor(x, device=group.device)
    if x.dim() < len(shape) or x.shape[0] == 1:  # the same for every group: nothing to take
        return x.expand(1, *shape[1:]).squeeze(0)
    x = x.expand(shape)
    idx = group.unsqueeze(0).unsqueeze(-1).expand(1, *shape[1:])
    return x.gather(0, idx).squeeze(0)


def rows_of_group(rows: Rows, group: torch.Tensor, num_groups: int = 3) -> Rows:
    """Each agent's rows of its own lane-change group: fields [G, B, A, J] -> [B, A, J]."""
    tensors = [v for v in rows.__dict__.values() if isinstance(v, torch.Tensor)]
    shape = torch.broadcast_shapes((num_groups, 1, 1, 1), *(t.shape for t in tensors))
    return Rows(**{k: _group(v, group, shape) for k, v in rows.__dict__.items()})


def _shortfalls(
    r: Rows,  # [B, A, J], one group's rows
    v: torch.Tensor,  # [B, A] ego speed at the decision [m/s]
    travel: torch.Tensor,  # [B, A] ego travel along its route over the step [m]
    v_next: torch.Tensor,  # [B, A] ego speed after the step [m/s]
    p: BarrierParams,
) -> torch.Tensor:
    """By how much each row fell short of its requirement after the step, [B, A, J] [m]."""
    vb, vn, tr = v.unsqueeze(-1), v_next.unsqueeze(-1), travel.unsqueeze(-1)
    sign = torch.where(r.front, 1.0, -1.0).to(v.dtype)
    gap_next = r.gap + sign * (r.travel - tr)
    h_now = barrier(r, vb, r.v_other, r.gap, p)
    h_next = barrier(r, vn, r.v_next, gap_next, p)
    gap_now = r.gap - r.half - p.buffer
    gap_after = gap_next - r.half - p.buffer
    short = torch.maximum(required(r, h_now) - h_next, required(r, gap_now) - gap_after)
    return torch.where(r.valid, short, -torch.inf)


def row_shortfalls(
    rows: Rows,  # [G, B, A, J] (broadcastable)
    group: torch.Tensor,  # [B, A] long, the lane-change group of the executed action
    v: torch.Tensor,  # [B, A] ego speed at the decision [m/s]
    travel: torch.Tensor,  # [B, A] ego travel along its route over the step [m]
    v_next: torch.Tensor,  # [B, A] ego speed after the step [m/s]
    p: BarrierParams,
) -> torch.Tensor:
    """By how much each row of the executed action's group fell short of its requirement after
    the step, [B, A, J] [m] (-inf where the row does not apply; > EXIT_TOL: broken)."""
    return _shortfalls(rows_of_group(rows, group), v, travel, v_next, p)


class ExitCheck(NamedTuple):
    """The safe-set exit check of one step, per agent."""

    exit: torch.Tensor  # [B, A] bool, the new state breaks a row of the executed action
    shortfall: torch.Tensor  # [B, A] the largest shortfall of a row [m] (0: none)
    avoidable: torch.Tensor  # [B, A] bool, some control of the ego would have kept a broken
    # row (full brake for a row in front, full throttle for one behind): a loss of the
    # guarantee, where the others are rows no control could keep
    kinds: torch.Tensor  # [B, A, 2R] bool, the kinds of row broken (front kinds, then rear)


def exit_check(
    front: Rows,  # [G, B, A, J] (broadcastable)
    rear: Rows,
    group: torch.Tensor,  # [B, A] long, the lane-change group of the executed action
    v: torch.Tensor,  # [B, A] ego speed at the decision [m/s]
    travel: torch.Tensor,  # [B, A] ego travel along its route over the step [m]
    v_next: torch.Tensor,  # [B, A] ego speed after the step [m/s]
    p: BarrierParams,
    vp: VehicleParams,
    substeps: int,
    column_kind: torch.Tensor,  # [J] long, the kind of each row column, in [0, R)
    num_kinds: int,
) -> ExitCheck:
    """Whether each agent's new state broke a row it had to keep, and of what kind.

    A row in front only gets easier with less acceleration and one behind with more, so "some
    control would have kept it" is the row at the powertrain's full brake (front) or full
    throttle (behind), with the ego's travel as the simulator's sub-steps make it (`predict`).
    That travel ignores the progress a turned car loses (`Rows.shortfall`), so a row counts as
    avoidable rather than not where in doubt.
    """
    r_front, r_rear = rows_of_group(front, group), rows_of_group(rear, group)
    short_f = _shortfalls(r_front, v, travel, v_next, p)
    short_r = _shortfalls(r_rear, v, travel, v_next, p)
    worst = torch.maximum(short_f.amax(-1), short_r.amax(-1))
    brake_travel, brake_v = predict(v, full_brake(vp, v), p.dt, substeps)
    gas_travel, gas_v = predict(v, full_throttle(vp, v), p.dt, substeps)
    broke_f, broke_r = short_f > EXIT_TOL, short_r > EXIT_TOL
    if torch.compiler.is_compiling() or bool((broke_f.any() | broke_r.any()).item()):
        keepable_f = _shortfalls(r_front, v, brake_travel, brake_v, p) <= EXIT_TOL
        keepable_r = _shortfalls(r_rear, v, gas_travel, gas_v, p) <= EXIT_TOL
        avoidable = (broke_f & keepable_f).any(-1) | (broke_r & keepable_r).any(-1)
        onehot = column_kind.unsqueeze(-1) == torch.arange(num_kinds, device=column_kind.device)
        kinds = torch.cat(
            [(broke_f.unsqueeze(-1) & onehot).any(-2), (broke_r.unsqueeze(-1) & onehot).any(-2)],
            -1,
        )
    else:  # no row broke (the rule under executed = verified): nothing avoidable, no kind
        avoidable = torch.zeros_like(worst, dtype=torch.bool)
        kinds = torch.zeros((*worst.shape, 2 * num_kinds), dtype=torch.bool, device=worst.device)
    return ExitCheck(
        exit=worst > EXIT_TOL, shortfall=worst.clamp(min=0.0), avoidable=avoidable, kinds=kinds
    )

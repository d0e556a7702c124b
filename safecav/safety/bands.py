"""Admissible acceleration band of every action at every ego speed, in few tensor operations.

Same result as `safecav.sim.actions.accel_band` (tests/safety/test_safety_qp.py checks
equality), but
the powertrain's speed terms are computed once per ego instead of once per action and band end:
the shield calls this for all [B, A, K+1] pairs every step, and accel_band's generality (eight
powertrain evaluations and a dozen selections per call) was a third of the shield's time.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from safecav.sim.actions import KIND_BRAKE, KIND_HOLD, KIND_THROTTLE, ActionTable
from safecav.sim.vehicle import VehicleParams, engine_accel, resistance


@dataclass(frozen=True)
class BandTable:
    """Per-action coefficients: a band end = e * engine(v) + c - r * resistance(v), bounded by
    the powertrain's full-brake / full-throttle limits for the speed-holding kind."""

    e: torch.Tensor  # [3, K+1] engine coefficient of (low, high, nominal)
    c: torch.Tensor  # [3, K+1] constant [m/s^2]
    r: torch.Tensor  # [3, K+1] resistance coefficient (1 for pedal kinds, 0 for hold)
    hold: torch.Tensor  # [K+1] bool
    lateral: torch.Tensor  # [K+1] bool, a lane change
    floor_speed: float  # the lane change's speed floor [m/s] (`ActionTable`)
    floor_accel: float  # its acceleration below the floor [m/s^2]

    @staticmethod
    def build(table: ActionTable, p: VehicleParams) -> BandTable:
        kind = table.kind
        thr, brk = kind == KIND_THROTTLE, kind == KIND_BRAKE
        hold = kind == KIND_HOLD
        ends = (table.low, table.high, table.nominal)
        # The firmest brake gives the lowest acceleration: brake band ends swap.
        brake_pedal = (table.high, table.low, table.nominal)
        e = torch.stack([torch.where(thr, x, torch.zeros_like(x)) for x in ends])
        c = torch.stack(
            [
                torch.where(brk, -bp * p.max_brake_decel, torch.where(hold, x, torch.zeros_like(x)))
                for x, bp in zip(ends, brake_pedal, strict=True)
            ]
        )
        r = (~hold).to(torch.float32).expand(3, -1).clone()
        return BandTable(
            e=e,
            c=c,
            r=r,
            hold=hold,
            lateral=table.lane_delta != 0,
            floor_speed=table.floor_speed,
            floor_accel=table.floor_accel,
        )


def action_bands(
    bt: BandTable, p: VehicleParams, speed: torch.Tensor, changing: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(low, high, nominal) accelerations [m/s^2] of every action at `speed` [...], each
    [K+1, ...] (the action first, like the shield's other per-action tensors); `changing`
    [...] bool: a lane change under way (None: none)."""
    v = speed.unsqueeze(0)
    col = (-1,) + (1,) * speed.dim()
    eng = engine_accel(p, v)
    res = resistance(p, v)
    # A stopped car does not roll back: pedal accelerations are floored at 0 there.
    stopped = v <= 1e-6
    hold = bt.hold.view(col)
    floor = torch.where(stopped & ~hold, 0.0, float("-inf"))
    low, high, nom = (
        torch.maximum(bt.e[i].view(col) * eng + bt.c[i].view(col) - bt.r[i].view(col) * res, floor)
        for i in range(3)
    )
    # Speed holding is limited by what the powertrain can do at this speed.
    a_min = -p.max_brake_decel - res
    a_max = eng - res
    a_min = torch.where(stopped, a_min.clamp(min=0.0), a_min)
    a_max = torch.where(stopped, a_max.clamp(min=0.0), a_max)
    low = torch.where(hold, torch.maximum(low, a_min), low)
    high = torch.where(hold, torch.minimum(high, a_max), high)
    nom = torch.where(hold, torch.minimum(torch.maximum(nom, low), high), nom)
    # A lane change's speed floor (`safecav.sim.actions`).
    lateral = bt.lateral.view(col)
    if changing is not None:
        lateral = lateral | changing.unsqueeze(0)
    floor = hold & lateral & (v < bt.floor_speed)
    floor_nom = torch.minimum(torch.full_like(a_max, bt.floor_accel), a_max)
    high = torch.where(floor, torch.maximum(high, floor_nom), high)
    nom = torch.where(floor, floor_nom, nom)
    return low, high, nom

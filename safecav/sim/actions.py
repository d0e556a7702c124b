"""The discrete action set of a CAV (the paper's order) and how each action drives the car.

Actions, for k throttle bands (K = 4 + k):
  0 KEEP_LANE_SPEED, 1 CHANGE_LANE_LEFT, 2 CHANGE_LANE_RIGHT, 3 BRAKE, 4.. THROTTLE_1..THROTTLE_k.
EMERGENCY_STOP (index K) is not a policy action: it is what the shield commands when no action
of an agent is safe (full brake, keep lane).

Each action has a longitudinal kind and band:
  HOLD: the speed-holding controller, acceleration in [-hold_band, +hold_band], nominal 0;
  THROTTLE: throttle in [(j-1)/k, j/k], no brake, nominal the band's middle;
  BRAKE: brake in [brake_lo, brake_hi], no throttle, nominal brake_hi;
and a lane change of +1 (left), -1 (right) or 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from safecav.sim.vehicle import VehicleParams, powertrain_accel, throttle_brake_for

KIND_HOLD, KIND_THROTTLE, KIND_BRAKE = 0, 1, 2

KEEP_LANE_SPEED, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, BRAKE = 0, 1, 2, 3
FIRST_THROTTLE = 4


def action_names(k: int) -> list[str]:
    """Names of the K = 4 + k policy actions, in index order."""
    base = ["KEEP_LANE_SPEED", "CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT", "BRAKE"]
    return base + [f"THROTTLE_{j}" for j in range(1, k + 1)]


@dataclass(frozen=True)
class ActionTable:
    """Per-action lookup tensors over K + 1 entries (the last one is EMERGENCY_STOP)."""

    kind: torch.Tensor  # [K+1] long
    low: torch.Tensor  # [K+1] band start: accel [m/s^2] (HOLD) or pedal [0, 1]
    high: torch.Tensor  # [K+1] band end
    nominal: torch.Tensor  # [K+1] nominal value inside the band
    lane_delta: torch.Tensor  # [K+1] long, +1 left, -1 right, 0 keep

    @property
    def num_actions(self) -> int:
        return int(self.kind.shape[0]) - 1

    @property
    def emergency_stop(self) -> int:
        return self.num_actions


def make_action_table(
    k: int, hold_band: float, brake_band: tuple[float, float], device: torch.device | str = "cpu"
) -> ActionTable:
    """Build the table for k throttle bands; `hold_band` [m/s^2], `brake_band` pedal in [0, 1]."""
    kinds = [KIND_HOLD, KIND_HOLD, KIND_HOLD, KIND_BRAKE] + [KIND_THROTTLE] * k + [KIND_BRAKE]
    low = [-hold_band] * 3 + [brake_band[0]] + [(j - 1) / k for j in range(1, k + 1)] + [1.0]
    high = [hold_band] * 3 + [brake_band[1]] + [j / k for j in range(1, k + 1)] + [1.0]
    nominal = [0.0] * 3 + [brake_band[1]] + [(j - 0.5) / k for j in range(1, k + 1)] + [1.0]
    delta = [0, 1, -1, 0] + [0] * k + [0]
    return ActionTable(
        kind=torch.tensor(kinds, dtype=torch.long, device=device),
        low=torch.tensor(low, dtype=torch.float32, device=device),
        high=torch.tensor(high, dtype=torch.float32, device=device),
        nominal=torch.tensor(nominal, dtype=torch.float32, device=device),
        lane_delta=torch.tensor(delta, dtype=torch.long, device=device),
    )


def accel_band(
    table: ActionTable, p: VehicleParams, action: torch.Tensor, speed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Admissible acceleration interval and nominal acceleration of `action` at `speed`.

    `action` and `speed` broadcast (e.g. [B, A, K] and [B, A, 1]); returns (low, high, nominal)
    in [m/s^2], the accelerations the action's throttle or brake band produces through the
    powertrain model.
    """
    kind = table.kind[action]
    lo, hi, nom = table.low[action], table.high[action], table.nominal[action]
    zero = torch.zeros_like(lo)
    speed = speed.expand_as(lo)
    thr_lo = powertrain_accel(p, speed, lo, zero)
    thr_hi = powertrain_accel(p, speed, hi, zero)
    thr_nom = powertrain_accel(p, speed, nom, zero)
    brk_lo = powertrain_accel(p, speed, zero, hi)  # firmest brake gives the lowest accel
    brk_hi = powertrain_accel(p, speed, zero, lo)
    brk_nom = powertrain_accel(p, speed, zero, nom)
    # HOLD is limited by what the powertrain can deliver at this speed.
    a_min = powertrain_accel(p, speed, zero, torch.ones_like(lo))
    a_max = powertrain_accel(p, speed, torch.ones_like(lo), zero)
    hold_lo = torch.maximum(lo, a_min)
    hold_hi = torch.minimum(hi, a_max)
    hold_nom = torch.minimum(torch.maximum(nom, hold_lo), hold_hi)
    low = torch.where(
        kind == KIND_HOLD, hold_lo, torch.where(kind == KIND_THROTTLE, thr_lo, brk_lo)
    )
    high = torch.where(
        kind == KIND_HOLD, hold_hi, torch.where(kind == KIND_THROTTLE, thr_hi, brk_hi)
    )
    nominal = torch.where(
        kind == KIND_HOLD, hold_nom, torch.where(kind == KIND_THROTTLE, thr_nom, brk_nom)
    )
    return low, high, nominal


def pedals_for_action(
    table: ActionTable,
    p: VehicleParams,
    action: torch.Tensor,
    speed: torch.Tensor,
    accel_override: torch.Tensor | None = None,
    substep: float = 0.0,
    substeps: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Throttle and brake in [0, 1] that carry out `action` at `speed` (same shapes).

    With `accel_override` (the shield's filter mode) the given acceleration is realised through
    the inverse powertrain instead of the action's nominal pedal, as the mean over `substeps`
    physics sub-steps of `substep` [s] (see `throttle_brake_for`).
    """
    kind = table.kind[action]
    nom = table.nominal[action]
    zero = torch.zeros_like(nom)
    hold_throttle, hold_brake = throttle_brake_for(p, speed, zero + nom * (kind == KIND_HOLD))
    throttle = torch.where(
        kind == KIND_THROTTLE, nom, torch.where(kind == KIND_HOLD, hold_throttle, zero)
    )
    brake = torch.where(kind == KIND_BRAKE, nom, torch.where(kind == KIND_HOLD, hold_brake, zero))
    if accel_override is not None:
        throttle, brake = throttle_brake_for(p, speed, accel_override, substep, substeps)
    return throttle, brake

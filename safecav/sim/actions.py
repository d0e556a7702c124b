"""The discrete action set of a CAV (the paper's order) and how each action drives the car.

Actions, for k throttle bands (K = 4 + k):
  0 KEEP_LANE_SPEED, 1 CHANGE_LANE_LEFT, 2 CHANGE_LANE_RIGHT, 3 BRAKE, 4.. THROTTLE_1..THROTTLE_k.
EMERGENCY_STOP (index K) is not a policy action: it is what the shield commands when no action
of an agent is safe (full brake, keep lane).

Each action has a longitudinal kind and band:
  HOLD: the speed-holding controller, acceleration in [-hold_band, +hold_band], nominal 0;
    below the lane-change speed floor, a lane change's HOLD actions (CHANGE_LANE_*, and
    KEEP_LANE_SPEED while a change is under way) accelerate at the floor's acceleration
    instead (nominal, and the band's top at least that);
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
    floor_speed: float = 0.0  # speed floor of a lane change [m/s]
    floor_accel: float = 0.0  # acceleration below it [m/s^2]

    @property
    def num_actions(self) -> int:
        return int(self.kind.shape[0]) - 1

    @property
    def emergency_stop(self) -> int:
        return self.num_actions


def make_action_table(
    k: int,
    hold_band: float,
    brake_band: tuple[float, float],
    device: torch.device | str = "cpu",
    floor_speed: float = 0.0,
    floor_accel: float = 0.0,
) -> ActionTable:
    """Build the table for k throttle bands; `hold_band` [m/s^2], `brake_band` pedal in [0, 1],
    the lane change's speed floor `floor_speed` [m/s] and acceleration below it `floor_accel`
    [m/s^2]."""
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
        floor_speed=float(floor_speed),
        floor_accel=float(floor_accel),
    )


def lane_change_under_way(
    lane: torch.Tensor,
    target_lane: torch.Tensor,
    d: torch.Tensor,
    lane_width: float,
    settled: float,
) -> torch.Tensor:
    """Whether a car is still changing lanes (same shapes, bool): it has a target lane other
    than its lane, or is further than `settled` [m] from its target lane's centre (lanes are
    `lane_width` [m] wide, lane 0 at offset 0). Indices may be exact floats (observations)."""
    offset = target_lane * lane_width
    return (lane != target_lane) | ((d - offset).abs() >= settled)


def _floored(table: ActionTable, action: torch.Tensor, speed: torch.Tensor, changing):
    """Where a lane change's speed floor applies to `action` at `speed` (see the module doc):
    its kind is HOLD, it changes lanes or a change is under way (`changing`, None: none), and
    the car is below the floor."""
    kind = table.kind[action]
    lateral = table.lane_delta[action] != 0
    if changing is not None:
        lateral = lateral | changing
    return (kind == KIND_HOLD) & lateral & (speed < table.floor_speed)


def accel_band(
    table: ActionTable,
    p: VehicleParams,
    action: torch.Tensor,
    speed: torch.Tensor,
    changing: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Admissible acceleration interval and nominal acceleration of `action` at `speed`.

    `action`, `speed` and `changing` (a lane change under way, see `lane_change_under_way`;
    None: none) broadcast (e.g. [B, A, K] and [B, A, 1]); returns (low, high, nominal) in
    [m/s^2], the accelerations the action's throttle or brake band produces through the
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
    floor = _floored(table, action, speed, changing)
    floor_nom = torch.minimum(torch.full_like(lo, table.floor_accel), a_max)
    hold_hi = torch.where(floor, torch.maximum(hold_hi, floor_nom), hold_hi)
    hold_nom = torch.where(floor, floor_nom, hold_nom)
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
    changing: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Throttle and brake in [0, 1] that carry out `action` at `speed` (same shapes; `changing`
    as in `accel_band`).

    With `accel_override` (the shield's filter mode) the given acceleration is realised through
    the inverse powertrain instead of the action's nominal pedal, as the mean over `substeps`
    physics sub-steps of `substep` [s] (see `throttle_brake_for`).
    """
    kind = table.kind[action]
    nom = table.nominal[action]
    zero = torch.zeros_like(nom)
    hold_accel = zero + nom * (kind == KIND_HOLD)
    floor = _floored(table, action, speed, changing)
    hold_accel = torch.where(floor, torch.full_like(hold_accel, table.floor_accel), hold_accel)
    hold_throttle, hold_brake = throttle_brake_for(p, speed, hold_accel)
    throttle = torch.where(
        kind == KIND_THROTTLE, nom, torch.where(kind == KIND_HOLD, hold_throttle, zero)
    )
    brake = torch.where(kind == KIND_BRAKE, nom, torch.where(kind == KIND_HOLD, hold_brake, zero))
    if accel_override is not None:
        throttle, brake = throttle_brake_for(p, speed, accel_override, substep, substeps)
    return throttle, brake

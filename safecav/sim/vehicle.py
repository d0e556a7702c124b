"""Vehicle physics: the powertrain model and the kinematic bicycle model, batched.

Every vehicle of every role uses the same `VehicleParams`, so a throttle band means the same
acceleration for a CAV, a UCV and the hazard vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from safecav.config import require

GRAVITY = 9.81
"""Standard gravity [m/s^2]."""


@dataclass(frozen=True)
class VehicleParams:
    """Physical constants shared by all vehicles."""

    length: float = 4.8
    """Body length of the collision box [m]."""
    width: float = 2.0
    """Body width of the collision box [m]."""
    wheelbase: float = 2.8
    """Distance between the axles [m]."""
    rear_axle_to_cg: float = 1.4
    """Distance from the rear axle to the centre of gravity, l_r [m]."""
    max_steering: float = 0.6
    """Steering angle limit [rad]."""
    max_engine_accel: float = 4.0
    """Acceleration of full throttle at standstill, before resistances [m/s^2]."""
    engine_top_speed: float = 45.0
    """Speed at which the engine force has fallen to zero [m/s]."""
    max_brake_decel: float = 6.0
    """Deceleration of full brake, about 0.6 g [m/s^2]."""
    rolling_resistance: float = 0.015
    """Rolling-resistance coefficient (times g gives a deceleration) [-]."""
    air_drag: float = 0.00026
    """Aerodynamic drag per unit mass, 0.5 rho C_d A / m [1/m]."""

    def validate(self) -> None:
        require(0 < self.rear_axle_to_cg < self.wheelbase, "rear_axle_to_cg", "in (0, wheelbase)")
        require(0 < self.max_steering < math.pi / 2, "max_steering", "in (0, pi/2) [rad]")
        for name in ("length", "width", "max_engine_accel", "engine_top_speed", "max_brake_decel"):
            require(getattr(self, name) > 0, name, "must be positive")

    @property
    def max_accel(self) -> float:
        """Largest acceleration the powertrain can produce at any speed [m/s^2]."""
        return self.max_engine_accel - self.rolling_resistance * GRAVITY

    @property
    def max_decel(self) -> float:
        """Largest deceleration (full brake plus resistances at standstill) [m/s^2]."""
        return self.max_brake_decel + self.rolling_resistance * GRAVITY


def resistance(p: VehicleParams, speed: torch.Tensor) -> torch.Tensor:
    """Deceleration from rolling resistance and air drag at `speed` [m/s^2], same shape."""
    return p.rolling_resistance * GRAVITY + p.air_drag * speed * speed


def engine_accel(p: VehicleParams, speed: torch.Tensor) -> torch.Tensor:
    """Acceleration of full throttle at `speed`, falling linearly to 0 at top speed [m/s^2]."""
    return p.max_engine_accel * (1.0 - speed / p.engine_top_speed).clamp(min=0.0)


def powertrain_accel(
    p: VehicleParams, speed: torch.Tensor, throttle: torch.Tensor, brake: torch.Tensor
) -> torch.Tensor:
    """Longitudinal acceleration of throttle and brake in [0, 1] at `speed` [m/s^2].

    A stopped vehicle does not roll backwards: resistances and brake cannot make it reverse.
    """
    a = throttle * engine_accel(p, speed) - brake * p.max_brake_decel - resistance(p, speed)
    stopped = speed <= 1e-6
    return torch.where(stopped, a.clamp(min=0.0), a)


def throttle_brake_for(
    p: VehicleParams,
    speed: torch.Tensor,
    accel: torch.Tensor,
    substep: float = 0.0,
    substeps: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert the powertrain: throttle and brake in [0, 1] that produce `accel` at `speed`.

    With `substeps` > 1 the pedals are held for that many physics sub-steps of `substep` [s]
    each, during which the speed (and with it engine force and drag) changes: they are chosen
    so that `accel` is the mean acceleration over the sub-steps (to first order), which is what
    the shield's one-step prediction plans with. Accelerations beyond what the powertrain can do
    saturate at full throttle or full brake.
    """
    engine = torch.zeros_like(speed)
    drag = torch.zeros_like(speed)
    for i in range(substeps):  # a fixed count of sub-steps, not a loop over vehicles
        v = (speed + (i * substep) * accel).clamp(min=0.0)
        engine = engine + engine_accel(p, v)
        drag = drag + resistance(p, v)
    engine, drag = engine / substeps, drag / substeps
    need = accel + drag
    throttle = (need / engine.clamp(min=1e-3)).clamp(0.0, 1.0)
    brake = (-need / p.max_brake_decel).clamp(0.0, 1.0)
    throttle = torch.where(need > 0, throttle, torch.zeros_like(throttle))
    brake = torch.where(need < 0, brake, torch.zeros_like(brake))
    return throttle, brake


def bicycle_step(
    p: VehicleParams,
    x: torch.Tensor,
    y: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    accel: torch.Tensor,
    steering: torch.Tensor,
    dt: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One explicit-Euler step of the kinematic bicycle model at the centre of gravity.

    x' = v cos(psi + beta), y' = v sin(psi + beta), psi' = v sin(beta) / l_r, v' = a,
    beta = atan(l_r / L tan(delta)). Speed never goes negative (no reverse). All inputs share
    one shape (e.g. [B, N]); returns the new (x, y, heading, speed).
    """
    delta = steering.clamp(-p.max_steering, p.max_steering)
    beta = torch.atan(p.rear_axle_to_cg / p.wheelbase * torch.tan(delta))
    x_new = x + speed * torch.cos(heading + beta) * dt
    y_new = y + speed * torch.sin(heading + beta) * dt
    heading_new = heading + speed * torch.sin(beta) / p.rear_axle_to_cg * dt
    speed_new = (speed + accel * dt).clamp(min=0.0)
    return x_new, y_new, heading_new, speed_new

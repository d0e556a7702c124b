"""The pure batched physics step and the world-level configuration."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from safecav.config import require
from safecav.sim.actions import ActionTable, make_action_table
from safecav.sim.channel import FAULTS, LOSS_MODELS, ChannelParams
from safecav.sim.collision import box_overlap
from safecav.sim.control import ControlParams, pure_pursuit_steering
from safecav.sim.road import RoadMap
from safecav.sim.sensing import SensingParams
from safecav.sim.state import ROLE_CAV, WorldState
from safecav.sim.vehicle import VehicleParams, bicycle_step, powertrain_accel

SHORT_SENSOR_RANGE = 50.0
"""The on-board detection range of earlier versions [m] (`sensor_range=50`): a named option
whose cost docs/price_of_safety.md shows next to the default's."""
V2X_MAX_AGE = 1.0
"""Default memory horizon of the V2X channel [s]."""
V2X_MAX_AGE_RADAR = 3.5
"""Default memory horizon on a road with a roadside radar [s]: long enough for the shield's
use of the radar's last view (which must be gone before what it reported is forgotten)."""


@dataclass(frozen=True)
class WorldConfig:
    """Settings shared by every scenario: timing, actions, sensing, reward and cost."""

    dt: float = 0.1
    """Decision (control) step [s]."""
    substeps: int = 2
    """Physics sub-steps per decision step (0.05 s each by default) [-]."""
    horizon: float = 20.0
    """Episode length limit [s]."""
    k: int = 3
    """Number of throttle bands; the action set has 4 + k actions [-]."""
    hold_band: float = 0.5
    """Acceleration band of the speed-holding controller (keep lane, lane changes) [m/s^2]."""
    brake_band: tuple[float, float] = (0.0, 0.5)
    """Brake pedal band of the BRAKE action [-]."""
    lane_change_speed: float = 2.0
    """Speed floor of a lane change [m/s]: below it the speed-holding actions of a lane change
    (CHANGE_LANE_*, and KEEP_LANE_SPEED while a change is under way) accelerate at
    `lane_change_accel`, so that a car pulls out from standstill or a crawl (the path tracker
    steers only a moving car)."""
    lane_change_accel: float = 1.0
    """Acceleration of a lane change below its speed floor [m/s^2]."""
    lane_settled: float = 0.5
    """A lane change is over once the lateral error is below this [m]."""
    sensor_range: float = 100.0
    """On-board detection range [m]: the paper's 100 m (its own observation is every vehicle
    within 100 m). `SHORT_SENSOR_RANGE` (50 m) was the default of earlier versions; what each
    costs is in docs/price_of_safety.md."""
    comm_range: float = 100.0
    """V2V and infrastructure radio range [m]."""
    vehicle_occlusion: bool = True
    """Whether vehicles hide what lies behind them from on-board sensors."""
    perfect_sensing: bool = False
    """Every agent knows every vehicle exactly, whatever the range and the sight lines: a
    privileged reference (benchmarks/studies/price_of_safety.py runs unshielded drivers with
    it), not a sensor model."""
    v2x_latency: float = 0.0
    """V2X delay from send to receipt, rounded to whole steps [s] (0: the perfect channel)."""
    v2x_loss: float = 0.0
    """V2X packet loss: probability (iid), scale (distance) or stationary rate (bursty) [0-1]."""
    v2x_loss_model: str = "iid"
    """How packets are lost: iid, distance or bursty (see `safecav.sim.channel`)."""
    v2x_burst_length: float = 0.5
    """Mean length of a bad spell of the bursty loss model [s]."""
    v2x_pdr_midpoint: float = 70.0
    """Link distance at which the distance loss model delivers half the packets [m]."""
    v2x_pdr_width: float = 10.0
    """Width of the distance loss model's fall-off [m]."""
    v2x_position_noise: float = 0.0
    """Standard deviation of shared positions along and across the road [m]."""
    v2x_speed_noise: float = 0.0
    """Standard deviation of shared speeds [m/s]."""
    v2x_max_age: float | None = None
    """Received knowledge older than this is forgotten [s]. None: `V2X_MAX_AGE` s, or
    `V2X_MAX_AGE_RADAR` s on a road with a roadside radar, whose last view the shield needs
    to outlast (3.3 s at `intersection`, see `safecav.safety.context.RadarView`); never less
    than `v2x_latency`."""
    v2x_randomize: bool = False
    """Draw each episode's latency in [0, v2x_latency] and loss in [0, v2x_loss] (training)."""
    v2x_fault: str = "none"
    """Injected fault: none, shifted-position, silent-sender or silent-radar."""
    v2x_fault_sender: int = 0
    """The faulty CAV (agent index) of shifted-position and silent-sender [-]."""
    v2x_fault_shift: float = 10.0
    """Shift of the faulty CAV's shared position along its road [m]."""
    v2x_fault_onset: float = 0.0
    """Time from which the fault acts [s]."""
    cost_cap: float = 100.0
    """Cost (distance) reported when an agent knows of no other vehicle [m]."""
    reward_weights: tuple[tuple[float, ...], ...] | None = None
    """Weights mu_ij of agent i's reward on CAV j's speed, A x A; None: the team mean [-]."""
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    """Physical constants of all vehicles."""
    control: ControlParams = field(default_factory=ControlParams)
    """Gains of the low-level controllers."""

    def action_table(self, device: torch.device | str = "cpu") -> ActionTable:
        """The action set of this world: `k` throttle bands, the hold and brake bands and the
        lane change's speed floor (the env's and the shield's, from one place)."""
        return make_action_table(
            self.k,
            self.hold_band,
            self.brake_band,
            device,
            floor_speed=self.lane_change_speed,
            floor_accel=self.lane_change_accel,
        )

    def validate(self) -> None:
        require(self.dt > 0, "dt", "must be positive [s]")
        require(self.substeps >= 1, "substeps", "at least 1")
        require(self.horizon >= self.dt, "horizon", "at least one step [s]")
        require(self.k >= 1, "k", "at least 1 throttle band")
        lo, hi = self.brake_band
        require(0 <= lo <= hi <= 1, "brake_band", "0 <= low <= high <= 1")
        require(self.hold_band >= 0, "hold_band", "non-negative [m/s^2]")
        require(self.lane_change_speed >= 0, "lane_change_speed", "non-negative [m/s]")
        require(self.lane_change_accel >= 0, "lane_change_accel", "non-negative [m/s^2]")
        require(self.sensor_range > 0 and self.comm_range > 0, "sensor_range", "ranges positive")
        require(self.v2x_latency >= 0, "v2x_latency", "non-negative [s]")
        require(0 <= self.v2x_loss <= 1, "v2x_loss", "in [0, 1]")
        require(
            self.v2x_loss_model in LOSS_MODELS,
            "v2x_loss_model",
            f"one of {', '.join(LOSS_MODELS)}, got {self.v2x_loss_model!r}",
        )
        require(self.v2x_burst_length > 0, "v2x_burst_length", "positive [s]")
        require(self.v2x_pdr_width > 0, "v2x_pdr_width", "positive [m]")
        require(self.v2x_position_noise >= 0, "v2x_position_noise", "non-negative [m]")
        require(self.v2x_speed_noise >= 0, "v2x_speed_noise", "non-negative [m/s]")
        require(
            self.v2x_max_age is None or self.v2x_max_age >= self.v2x_latency,
            "v2x_max_age",
            f"at least v2x_latency ({self.v2x_latency} s), or nothing received is ever used",
        )
        require(
            self.v2x_fault in FAULTS,
            "v2x_fault",
            f"one of {', '.join(FAULTS)}, got {self.v2x_fault!r}",
        )
        require(self.v2x_fault_sender >= 0, "v2x_fault_sender", "an agent index (>= 0)")
        self.vehicle.validate()

    def max_age(self, has_radar: bool) -> float:
        """The channel's memory horizon [s] (`v2x_max_age`, or its default for the road)."""
        if self.v2x_max_age is not None:
            return self.v2x_max_age
        return max(V2X_MAX_AGE_RADAR if has_radar else V2X_MAX_AGE, self.v2x_latency)

    @property
    def horizon_steps(self) -> int:
        return int(round(self.horizon / self.dt))

    @property
    def channel(self) -> ChannelParams | None:
        """The V2X channel's settings, or None for the perfect channel (every packet at once,
        exact)."""
        params = ChannelParams(
            dt=self.dt,
            comm_range=self.comm_range,
            latency=self.v2x_latency,
            loss=self.v2x_loss,
            loss_model=self.v2x_loss_model,
            burst_length=self.v2x_burst_length,
            pdr_midpoint=self.v2x_pdr_midpoint,
            pdr_width=self.v2x_pdr_width,
            position_noise=self.v2x_position_noise,
            speed_noise=self.v2x_speed_noise,
            max_age=self.max_age(has_radar=False),
            randomize=self.v2x_randomize,
            fault=self.v2x_fault,
            fault_sender=self.v2x_fault_sender,
            fault_shift=self.v2x_fault_shift,
            fault_onset=self.v2x_fault_onset,
        )
        perfect = ChannelParams(dt=self.dt, comm_range=self.comm_range)
        impaired = dataclasses.replace(params, max_age=perfect.max_age) != perfect
        return params if impaired else None

    @property
    def sensing(self) -> SensingParams:
        return SensingParams(
            sensor_range=self.sensor_range,
            comm_range=self.comm_range,
            vehicle_occlusion=self.vehicle_occlusion,
            perfect=self.perfect_sensing,
        )


def physics_step(
    state: WorldState,
    road: RoadMap,
    cfg: WorldConfig,
    throttle: torch.Tensor,  # [B, N]
    brake: torch.Tensor,  # [B, N]
) -> WorldState:
    """Advance every vehicle by one decision step; returns a new state (input untouched).

    Steering comes from the path tracker towards each vehicle's target lane, recomputed at each
    physics sub-step. Vehicles that left the scene or crashed do not move. Afterwards the
    Frenet coordinates, lanes, scene exits and collisions (boxes, and CAVs leaving the
    pavement) are updated.
    """
    vp, cp = cfg.vehicle, cfg.control
    h = cfg.dt / cfg.substeps
    moving = state.alive & ~state.crashed
    x, y = state.pos[..., 0], state.pos[..., 1]
    heading, speed, d = state.heading, state.speed, state.d
    accel = torch.zeros_like(speed)
    steer = state.steering
    for _ in range(cfg.substeps):  # fixed count of sub-steps, not a loop over vehicles
        steer = pure_pursuit_steering(
            road, vp, cp, state.road, d, heading, speed, state.target_lane
        )
        accel = powertrain_accel(vp, speed, throttle, brake)
        nx, ny, nh, nv = bicycle_step(vp, x, y, heading, speed, accel, steer, h)
        x, y = torch.where(moving, nx, x), torch.where(moving, ny, y)
        heading, speed = torch.where(moving, nh, heading), torch.where(moving, nv, speed)
        _, d = road.frenet(torch.stack([x, y], -1), state.road)
    pos = torch.stack([x, y], dim=-1)
    s, d = road.frenet(pos, state.road)
    new = WorldState(**{**state.__dict__})
    new.pos, new.heading, new.s, new.d = pos, heading, s, d
    new.speed = speed
    new.accel = torch.where(moving, accel, torch.zeros_like(accel))
    new.steering = torch.where(moving, steer, torch.zeros_like(steer))
    new.lane = road.lane_of(d, state.road)
    left = state.alive & (s > road.length[state.road])  # centre past the road's end
    new.alive = state.alive & ~left
    hit = box_overlap(pos, heading, state.length, state.width, new.alive).any(-1)
    offroad = (state.role == ROLE_CAV) & new.alive & ~road.on_pavement(pos)
    new.crashed = state.crashed | hit | offroad
    new.speed = torch.where(new.crashed, torch.zeros_like(speed), speed)
    return new

"""Intersection: CAVs cross a four-way junction on green while a hazard vehicle runs the red.

Geometry: four straight roads of two lanes each way (right-hand traffic), a square junction of
half side `num_lanes * lane_width` at the origin, buildings at the four corners that hide the
cross streets, and a roadside radar at the junction. Roads: 0 northbound (the CAVs), 1
eastbound, 2 westbound, 3 southbound. Signal group 0 (north-south) is green for the whole
horizon; group 1 (east-west, the HAZV's) is red. UCVs: one oncoming southbound, and one on the
HAZV's approach, in the other lane, that stops for the red. The HAZV is placed so that its
arrival at the junction falls close to a random CAV's, which makes the conflict real.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from safecav.config import require
from safecav.scenarios.base import (
    Draws,
    Spawn,
    SpawnKeys,
    desired_speed_of,
    slots_from_scores,
)
from safecav.sim.road import RoadMap, SignalPlan
from safecav.sim.state import ROLE_CAV, ROLE_HAZV, ROLE_UCV, WorldState
from safecav.sim.vehicle import VehicleParams, powertrain_accel

_S_SLOTS, _S_JIT, _S_SPEED, _S_BEHAV, _S_HROAD, _S_HLANE, _S_HWHO, _S_HDT = range(40, 48)
_S_HSPEED, _S_U0, _S_U1, _S_U0LANE, _S_OFFSET, _S_U1S = range(48, 54)
_S_PERTURB = 60

ROAD_NORTH, ROAD_EAST, ROAD_WEST, ROAD_SOUTH = 0, 1, 2, 3

HAZARD_STARTS = ("moving", "standstill")
"""Values of IntersectionConfig.hazard_start."""

WAITING_SPEED_MAX = 6.0
"""Highest initial speed of the UCV that waits at the red light [m/s]."""


@dataclass(frozen=True)
class IntersectionConfig:
    """Geometry, spawn ranges and behaviours of the intersection family."""

    num_cavs: int = 3
    """Number of CAV agents (all northbound) [-]."""
    hazard: bool = True
    """Whether the HAZV runs the red light (False: it drives like a UCV and stops)."""
    lane_width: float = 3.5
    """Lane width [m]."""
    approach_length: float = 150.0
    """Length of each road before the junction box [m]."""
    exit_length: float = 400.0
    """Length of each road after the junction box [m]."""
    building_setback: float = 5.0
    """Distance from the junction box edge to the corner buildings [m]."""
    radar_range: float = 60.0
    """Detection range of the roadside radar at the junction centre [m]."""
    cav_first_distance: tuple[float, float] = (25.0, 35.0)
    """Distance from the first CAV row's front to the junction entry [m]."""
    cav_row_spacing: float = 12.0
    """Distance between CAV spawn rows [m]."""
    cav_rows: int = 3
    """Rows of CAV spawn slots (two lanes each) [-]."""
    cav_speed: tuple[float, float] = (8.0, 12.0)
    """Range of the CAVs' common initial speed [m/s]."""
    cav_speed_jitter: float = 0.5
    """Per-CAV deviation from the common speed, in +-[m/s]."""
    hazard_throttle: tuple[float, float] = (0.65, 0.85)
    """Throttle level of the HAZV, drawn once per episode [-]."""
    hazard_perturbation: float = 0.03
    """Step-wise throttle perturbation of the HAZV, in +-[-]."""
    hazard_speed: tuple[float, float] = (8.0, 12.0)
    """Initial speed of the HAZV [m/s]."""
    hazard_start: str = "moving"
    """How the red-light runner starts: "moving" (approaching at `hazard_speed`, never stopping)
    or "standstill" (waiting at its stop line at red like any car, then starting at its
    throttle at a time that puts its arrival close to its target CAV's)."""
    hazard_arrival_offset: tuple[float, float] = (-1.0, 1.0)
    """HAZV arrival time at the junction relative to its target CAV's [s]."""
    hazard_distance: tuple[float, float] = (15.0, 50.0)
    """Allowed distance from the HAZV's front to the junction entry [m]."""
    ucv_throttle: tuple[float, float] = (0.3, 0.7)
    """Throttle band of unconnected vehicles [-]."""
    ucv_desired_speed: tuple[float, float] = (10.0, 14.0)
    """Free-road speed of UCVs, mapped from their throttle level [m/s]."""
    oncoming_distance: tuple[float, float] = (30.0, 90.0)
    """Distance of the oncoming UCV to its junction entry [m]."""
    waiting_distance: tuple[float, float] = (5.0, 30.0)
    """Distance of the cross-street UCV to its stop line [m]."""
    exit_margin: float = 10.0
    """A CAV has passed once its centre is this far beyond the junction [m]."""

    @property
    def half_size(self) -> float:
        return 2 * self.lane_width

    def validate(self) -> None:
        require(1 <= self.num_cavs <= 2 * self.cav_rows, "num_cavs", f"1..{2 * self.cav_rows}")
        for name in (
            "cav_first_distance",
            "cav_speed",
            "hazard_throttle",
            "hazard_speed",
            "hazard_distance",
            "ucv_throttle",
            "oncoming_distance",
            "waiting_distance",
        ):
            lo, hi = getattr(self, name)
            require(lo <= hi, name, "low must not exceed high")
        require(self.cav_row_spacing > 7.0, "cav_row_spacing", "more than 7 m")
        require(
            self.hazard_start in HAZARD_STARTS,
            "hazard_start",
            f"must be one of {', '.join(HAZARD_STARTS)}, got {self.hazard_start!r}",
        )
        require(
            self.hazard_distance[1] <= self.approach_length,
            "hazard_distance",
            f"at most approach_length ({self.approach_length})",
        )


class Intersection:
    """The intersection scenario family (`intersection`, `intersection-normal`)."""

    NUM_UCVS = 2

    def __init__(self, name: str, config: IntersectionConfig, vehicle: VehicleParams | None = None):
        config.validate()
        self.name = name
        self.config = config
        self.num_agents = config.num_cavs
        self.num_vehicles = config.num_cavs + self.NUM_UCVS + 1
        self.hazard = config.hazard
        self.vehicle = vehicle or VehicleParams()

    def road_map(self) -> RoadMap:
        c = self.config
        j, w = c.half_size, c.lane_width
        far = c.approach_length + j
        origin = torch.tensor(
            [[j - w / 2, -far], [-far, -(j - w / 2)], [far, j - w / 2], [-(j - w / 2), far]]
        )
        direction = torch.tensor([[0.0, 1.0], [1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
        length = c.approach_length + 2 * j + c.exit_length
        inner, outer = j + c.building_setback, far + c.building_setback
        buildings = torch.tensor(
            [
                [inner, inner, outer, outer],
                [-outer, inner, -inner, outer],
                [-outer, -outer, -inner, -inner],
                [inner, -outer, outer, -inner],
            ]
        )
        return RoadMap(
            origin=origin,
            direction=direction,
            num_lanes=torch.full((4,), 2),
            length=torch.full((4,), length),
            lane_width=w,
            junction_half_size=j,
            junction_entry_s=torch.full((4,), c.approach_length),
            signal_group=torch.tensor([0, 1, 1, 0]),
            buildings=buildings,
            radar_position=(0.0, 0.0),
            radar_range=c.radar_range,
        )

    def roles(self) -> torch.Tensor:
        return torch.tensor([ROLE_CAV] * self.num_agents + [ROLE_UCV] * self.NUM_UCVS + [ROLE_HAZV])

    def signal_plan(self) -> SignalPlan:
        return SignalPlan(green=30.0, yellow=3.0, all_red=1.0)

    def desired_speed(self, behavior: torch.Tensor) -> torch.Tensor:
        c = self.config
        return desired_speed_of(behavior, c.ucv_throttle, c.ucv_desired_speed)

    def pass_line(self) -> float:
        c = self.config
        return c.approach_length + 2 * c.half_size + c.exit_margin

    def spawn_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        c, half, entry = self.config, self.vehicle.length / 2, self.config.approach_length
        cav_far = c.cav_first_distance[1] + (c.cav_rows - 1) * c.cav_row_spacing
        cross_far = max(c.hazard_distance[1], 1.0 + c.waiting_distance[1])
        cross_speed = max(c.hazard_speed[1], WAITING_SPEED_MAX)
        far = torch.tensor([cav_far, cross_far, cross_far, c.oncoming_distance[1]])
        speed = torch.tensor(
            [c.cav_speed[1] + c.cav_speed_jitter, cross_speed, cross_speed, c.cav_speed[1]]
        )
        return speed, entry - far - half

    def spawn(self, keys: SpawnKeys) -> Spawn:
        c = self.config
        vp = self.vehicle
        dev = keys.lane_index.device
        e, a, n = keys.lane_index.shape[0], self.num_agents, self.num_vehicles
        half_len = vp.length / 2
        entry = c.approach_length
        road = torch.zeros(e, n, dtype=torch.long, device=dev)
        lane = torch.zeros(e, n, dtype=torch.long, device=dev)
        s = torch.zeros(e, n, device=dev)
        speed = torch.zeros(e, n, device=dev)
        draws = Draws(
            keys,
            (_S_JIT, _S_SPEED, _S_HROAD, _S_HLANE, _S_HWHO, _S_HDT, _S_HSPEED, _S_BEHAV + 100)
            + (_S_U0LANE, _S_U0, _S_U1S, _S_OFFSET),
            (_S_SLOTS, _S_SPEED + 100, _S_BEHAV, _S_SPEED, _S_U1),
            max(n, 2 * c.cav_rows),
        )
        # CAVs: distinct (row, lane) slots on the northbound approach.
        slots = slots_from_scores(draws.u_index(_S_SLOTS, 2 * c.cav_rows), None, a)  # [E, A]
        rows = torch.div(slots, 2, rounding_mode="floor").to(torch.float32)
        first = draws.range(*c.cav_first_distance, _S_JIT)
        cav_dist = first.unsqueeze(1) + rows * c.cav_row_spacing  # front to junction entry [m]
        s[:, :a] = entry - cav_dist - half_len
        lane[:, :a] = torch.remainder(slots, 2)
        v0 = draws.range(*c.cav_speed, _S_SPEED)
        jitter = draws.range_index(-c.cav_speed_jitter, c.cav_speed_jitter, _S_SPEED + 100, n)
        speed[:, :a] = v0.unsqueeze(1) + jitter[:, :a]
        behavior = draws.range_index(*c.ucv_throttle, _S_BEHAV, n)
        # HAZV on a cross road, timed against a random CAV's constant-speed arrival.
        h = n - 1
        haz_road = torch.where(draws.u(_S_HROAD) < 0.5, ROAD_EAST, ROAD_WEST)
        haz_lane = (draws.u(_S_HLANE) * 2).long().clamp(max=1)
        target = (draws.u(_S_HWHO) * a).long().clamp(max=a - 1)
        cav_eta = cav_dist.gather(1, target.unsqueeze(1)).squeeze(1) / speed[:, :a].gather(
            1, target.unsqueeze(1)
        ).squeeze(1)
        eta = (cav_eta + draws.range(*c.hazard_arrival_offset, _S_HDT)).clamp(min=0.5)
        v_h = draws.range(*c.hazard_speed, _S_HSPEED)
        throttle_h = draws.range(*c.hazard_throttle, _S_BEHAV + 100)
        accel_h = powertrain_accel(vp, v_h, throttle_h, torch.zeros_like(v_h)).clamp(min=0.0)
        haz_dist = (v_h * eta + 0.5 * accel_h * eta * eta).clamp(*c.hazard_distance)
        road[:, h], lane[:, h], speed[:, h] = haz_road, haz_lane, v_h
        s[:, h] = entry - haz_dist - half_len
        behavior[:, h] = throttle_h if c.hazard else behavior[:, h]
        onset = torch.zeros(e, device=dev)
        if c.hazard_start == "standstill":
            # Standing with its front at the stop line (1 m before the junction entry); it
            # starts so as to reach the CAVs' near lane at `eta`, at its throttle's initial
            # acceleration (a lower bound of the run's: it arrives no later than planned).
            accel_0 = powertrain_accel(vp, torch.zeros_like(v_h), throttle_h, torch.zeros_like(v_h))
            run = 1.0 + c.half_size - c.lane_width
            onset = (eta - torch.sqrt(2.0 * run / accel_0.clamp(min=0.1))).clamp(min=0.0)
            speed[:, h] = 0.0
            s[:, h] = entry - 1.0 - half_len
        # UCV 0: oncoming southbound; UCV 1: waiting on the HAZV's road in the other lane.
        u0, u1 = a, a + 1
        road[:, u0] = ROAD_SOUTH
        lane[:, u0] = (draws.u(_S_U0LANE) * 2).long().clamp(max=1)
        s[:, u0] = entry - draws.range(*c.oncoming_distance, _S_U0) - half_len
        speed[:, u0] = draws.range_index(*c.cav_speed, _S_SPEED, n)[:, u0]
        road[:, u1], lane[:, u1] = haz_road, 1 - haz_lane
        s[:, u1] = entry - 1.0 - draws.range(*c.waiting_distance, _S_U1S) - half_len
        speed[:, u1] = draws.range_index(0.0, WAITING_SPEED_MAX, _S_U1, n)[:, u1]
        if not c.hazard:
            onset = torch.full((e,), float("inf"), device=dev)
        return Spawn(
            road=road,
            lane=lane,
            s=s,
            speed=speed,
            behavior=behavior,
            hazard_onset=onset,
            signal_offset=draws.range(0.0, 5.0, _S_OFFSET),
        )

    def hazard_pedals(
        self, state: WorldState, step_keys: SpawnKeys
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        base = state.behavior[:, -1]
        noise = step_keys.draw_range(-c.hazard_perturbation, c.hazard_perturbation, _S_PERTURB)
        throttle = (base + noise).clamp(0.0, 1.0)
        active = state.time >= state.hazard_onset
        return throttle, torch.zeros_like(throttle), active

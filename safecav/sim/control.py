"""Low-level controllers: lane-keeping path tracking, the IDM gap rule, junction yielding."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from safecav.sim.road import SIGNAL_GREEN, RoadMap
from safecav.sim.vehicle import VehicleParams


@dataclass(frozen=True)
class ControlParams:
    """Gains of the path tracker and of the unconnected vehicles' gap rule."""

    lookahead_time: float = 1.0
    """Pure-pursuit look-ahead distance per unit speed [s]."""
    lookahead_min: float = 3.0
    """Shortest pure-pursuit look-ahead distance [m]: short enough that a car pulls out from
    3 m behind a standing car (tests/safety/test_safety_pull_out.py; with 8 m it needed more than
    8 m)."""
    idm_accel: float = 1.5
    """IDM maximum acceleration a [m/s^2]."""
    idm_comfort_decel: float = 3.0
    """IDM comfortable deceleration b [m/s^2]."""
    idm_time_headway: float = 1.2
    """IDM desired time headway T [s]."""
    idm_min_gap: float = 4.0
    """IDM jam distance s0 [m]."""
    yield_margin: float = 1.5
    """Time margin an unconnected vehicle keeps to crossing traffic in the junction [s]."""


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angle wrapped to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


class PursuitTarget(NamedTuple):
    """What pure pursuit tracks, fixed while the speed, road and target lane are: look-ahead
    distance [m], the target lane's lateral offset [m] and the road's heading [rad]."""

    lookahead: torch.Tensor
    lane_d: torch.Tensor
    road_heading: torch.Tensor


def pursuit_target(
    road: RoadMap,
    cp: ControlParams,
    road_id: torch.Tensor,  # [B, N]
    speed: torch.Tensor,  # [B, N] [m/s]
    target_lane: torch.Tensor,  # [B, N]
) -> PursuitTarget:
    """The look-ahead and target line of pure pursuit (`pure_pursuit_steering`)."""
    lookahead = (cp.lookahead_time * speed).clamp(min=cp.lookahead_min)
    return PursuitTarget(lookahead, road.lane_offset(target_lane), road.heading[road_id])


def pursuit_steering(
    vp: VehicleParams,
    target: PursuitTarget,
    d: torch.Tensor,  # [B, N] [m]
    heading: torch.Tensor,  # [B, N] [rad]
) -> torch.Tensor:
    """Steering angle [B, N] [rad] towards `target` from lateral offset `d` and `heading`.
    Apart from `pursuit_target` so that a path followed at a fixed look-ahead
    (`safety.pullout`) takes the target once, not once per pose."""
    lateral_error = target.lane_d - d
    heading_error = wrap_angle(heading - target.road_heading)
    alpha = torch.atan2(lateral_error, target.lookahead) - heading_error
    steer = torch.atan(2.0 * vp.wheelbase * torch.sin(alpha) / target.lookahead)
    return steer.clamp(-vp.max_steering, vp.max_steering)


def pure_pursuit_steering(
    road: RoadMap,
    vp: VehicleParams,
    cp: ControlParams,
    road_id: torch.Tensor,  # [B, N]
    d: torch.Tensor,  # [B, N] [m]
    heading: torch.Tensor,  # [B, N] [rad]
    speed: torch.Tensor,  # [B, N] [m/s]
    target_lane: torch.Tensor,  # [B, N]
) -> torch.Tensor:
    """Steering angle [B, N] [rad] that tracks the target lane's centre line (pure pursuit)."""
    return pursuit_steering(vp, pursuit_target(road, cp, road_id, speed, target_lane), d, heading)


def lane_leaders(
    road_id: torch.Tensor,  # [B, N]
    lane: torch.Tensor,  # [B, N]
    target_lane: torch.Tensor,  # [B, N]
    s: torch.Tensor,  # [B, N]
    length: torch.Tensor,  # [B, N]
    speed: torch.Tensor,  # [B, N]
    alive: torch.Tensor,  # [B, N]
    d: torch.Tensor,  # [B, N] lateral offset [m]
    width: torch.Tensor,  # [B, N] [m]
    lane_width: float,
    rel_heading: torch.Tensor | None = None,  # [B, N] heading against the road's [rad]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bumper gap [m] and speed [m/s] of each vehicle's leader in its own lane, [B, N] each.

    A vehicle occupies its target lane and every lane its body reaches into (a car stopped
    half-way through a lane change blocks both lanes; a turned body reaches out by
    (L |sin psi| + W |cos psi|) / 2). No leader: gap inf.
    """
    same_road = road_id.unsqueeze(2) == road_id.unsqueeze(1)  # [B, i, j]
    li = lane.unsqueeze(2)
    centre = li.to(d.dtype) * lane_width  # [B, i, 1] centre of i's lane
    extent = width
    if rel_heading is not None:
        extent = length * rel_heading.sin().abs() + width * rel_heading.cos().abs()
    reach = (d.unsqueeze(1) - centre).abs() < 0.5 * (lane_width + extent.unsqueeze(1)) - 0.1
    occupies = reach | (lane.unsqueeze(1) == li) | (target_lane.unsqueeze(1) == li)
    ahead = s.unsqueeze(1) > s.unsqueeze(2)
    cand = same_road & occupies & ahead & alive.unsqueeze(1)
    gap = s.unsqueeze(1) - s.unsqueeze(2) - 0.5 * (length.unsqueeze(1) + length.unsqueeze(2))
    gap = torch.where(cand, gap, torch.full_like(gap, math.inf))
    best, idx = gap.min(-1)
    lead_speed = torch.gather(speed, 1, idx)
    return best, lead_speed


def idm_interaction_accel(
    cp: ControlParams, speed: torch.Tensor, gap: torch.Tensor, lead_speed: torch.Tensor
) -> torch.Tensor:
    """IDM acceleration from the gap term alone, a (1 - (s*/s)^2) [m/s^2]; +a where gap is inf."""
    dv = speed - lead_speed
    s_star = cp.idm_min_gap + (
        speed * cp.idm_time_headway
        + speed * dv / (2 * math.sqrt(cp.idm_accel * cp.idm_comfort_decel))
    ).clamp(min=0.0)
    ratio = s_star / gap.clamp(min=0.1)
    return cp.idm_accel * (1.0 - ratio * ratio)


def idm_free_accel(cp: ControlParams, speed: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    """IDM free-road term a (1 - (v / v0)^4) [m/s^2]."""
    return cp.idm_accel * (1.0 - (speed / desired.clamp(min=0.1)) ** 4)


def junction_stop_gap(
    road: RoadMap,
    cp: ControlParams,
    road_id: torch.Tensor,  # [B, N]
    s: torch.Tensor,  # [B, N]
    speed: torch.Tensor,  # [B, N]
    length: torch.Tensor,  # [B, N]
    alive: torch.Tensor,  # [B, N]
    signal: torch.Tensor,  # [B, N] signal state of each vehicle's approach
    ignores_signal: torch.Tensor,  # [B, N] bool, vehicles that run red lights
) -> torch.Tensor:
    """Gap [m] to the stop line for vehicles that must stop there (inf otherwise), [B, N].

    A law-abiding vehicle stops for a non-green signal, and yields to traffic on a crossing
    road whose predicted time in the junction overlaps its own (constant-speed prediction).
    """
    assert road.junction_entry_s is not None
    entry = road.junction_entry_s[road_id]
    exit_ = entry + 2 * road.junction_half_size
    front = s + 0.5 * length
    before_line = front <= road.stop_line_s[road_id] + 0.5
    v = speed.clamp(min=0.5)
    t_in = ((entry - front) / v).clamp(min=0.0)
    t_out = ((exit_ + length - front) / v).clamp(min=0.0)
    passed = front - length > exit_
    # Crossing traffic that will enter: already past its line, on green, or running the red.
    will_enter = alive & ~passed & (~before_line | (signal == SIGNAL_GREEN) | ignores_signal)
    dirs = road.direction[road_id]  # [B, N, 2]
    crossing = (dirs.unsqueeze(2) * dirs.unsqueeze(1)).sum(-1).abs() < 0.5  # [B, i, j]
    overlap = (t_in.unsqueeze(1) - cp.yield_margin < t_out.unsqueeze(2)) & (
        t_in.unsqueeze(2) < t_out.unsqueeze(1) + cp.yield_margin
    )
    conflict = (crossing & overlap & will_enter.unsqueeze(1)).any(-1)
    must_stop = before_line & ((signal != SIGNAL_GREEN) | conflict)
    gap = road.stop_line_s[road_id] - front
    return torch.where(must_stop, gap.clamp(min=0.0), torch.full_like(gap, math.inf))

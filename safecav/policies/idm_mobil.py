"""A classical driver for the CAVs: IDM car following and MOBIL lane changes, on the discrete
actions and through the same shield as the learned policies.

The models and their published parameters are those highway-env ships (`IDMVehicle`,
`MOBIL`, after Treiber et al. 2000 and Kesting et al. 2007); highway-env's code runs one
Python object per vehicle, so the same formulas are written here batched over [B, A, N].

What the driver knows is exactly the agent's observation: the vehicles it senses and, with
communication on, those shared by V2V and the roadside radar, with the target lane a
connected vehicle announced (a car changing into a lane counts in it). At the intersection a
red (or a yellow it can still stop for) signal ahead is a standing leader at the stop line.
Crossing traffic is left to the shield, which maps it onto the ego route.

Mapping onto the actions: when MOBIL recommends a lane change and that change is in the safe
set, the agent takes it; otherwise it takes the safe longitudinal action (keep lane, brake,
throttle bands) whose nominal acceleration at the current speed is closest to the IDM
acceleration; a lane change is the last resort; the emergency stop when nothing is safe.
Without a shield the "safe set" is the available actions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from safecav.config import require
from safecav.policies.base import safe_set
from safecav.sim.actions import (
    BRAKE,
    CHANGE_LANE_LEFT,
    CHANGE_LANE_RIGHT,
    FIRST_THROTTLE,
    KEEP_LANE_SPEED,
    accel_band,
)
from safecav.sim.features import EGO, FAR, VEH
from safecav.sim.observation import ego_changing_lanes
from safecav.sim.road import SIGNAL_GREEN, SIGNAL_YELLOW


@dataclass(frozen=True)
class IDMMobilParams:
    """highway-env's IDMVehicle / MOBIL constants (its defaults), plus the desired speed."""

    desired_speed: float = 30.0
    """v0, free-road speed the driver aims for (the top of highway traffic's range) [m/s]."""
    comfort_acc_max: float = 3.0
    """a, IDM maximum comfortable acceleration (COMFORT_ACC_MAX) [m/s^2]."""
    comfort_acc_min: float = -5.0
    """-b, IDM comfortable deceleration (COMFORT_ACC_MIN) [m/s^2]."""
    acc_max: float = 6.0
    """Clip of the IDM command (ACC_MAX) [m/s^2]."""
    distance_wanted: float = 10.0
    """d0, centre-to-centre distance wanted at standstill (DISTANCE_WANTED: 5 m plus a 5 m car;
    highway-env measures gaps between centres along the lane, and so does this driver) [m]."""
    time_wanted: float = 1.5
    """T, desired time headway (TIME_WANTED) [s]."""
    delta: float = 4.0
    """Free-road exponent (DELTA) [-]."""
    politeness: float = 0.0
    """p, MOBIL weight of the followers' gain (POLITENESS) [-]."""
    min_gain: float = 0.2
    """MOBIL acceleration gain needed for a lane change (LANE_CHANGE_MIN_ACC_GAIN) [m/s^2]."""
    max_braking_imposed: float = 2.0
    """MOBIL: the new follower may not be made to brake harder (LANE_CHANGE_MAX_BRAKING_IMPOSED)
    [m/s^2]."""
    stop_margin: float = 1.0
    """Distance from the front bumper to a red stop line at standstill [m]."""

    def validate(self) -> IDMMobilParams:
        require(self.desired_speed > 0, "desired_speed", "positive [m/s]")
        require(self.comfort_acc_max > 0, "comfort_acc_max", "positive [m/s^2]")
        require(self.comfort_acc_min < 0, "comfort_acc_min", "negative [m/s^2]")
        require(self.time_wanted >= 0, "time_wanted", "non-negative [s]")
        require(self.distance_wanted >= 0, "distance_wanted", "non-negative [m]")
        return self


_NONE = 1e6
"""Gap standing for "no vehicle" [m] (IDM's interaction term vanishes)."""


def idm_acceleration(
    p: IDMMobilParams,
    speed: torch.Tensor,  # [...] [m/s]
    lead_speed: torch.Tensor,  # [...] [m/s]
    gap: torch.Tensor,  # [...] centre to centre along the lane [m]
) -> torch.Tensor:
    """IDM acceleration [m/s^2] of a car at `speed` behind a leader at `gap` (same shapes),
    highway-env's `IDMVehicle.acceleration` (its desired gap is not floored either)."""
    v = speed.clamp(min=0.0)
    ab = -p.comfort_acc_max * p.comfort_acc_min
    s_star = p.distance_wanted + v * p.time_wanted + v * (v - lead_speed) / (2.0 * ab**0.5)
    free = 1.0 - (v / p.desired_speed) ** p.delta
    interaction = (s_star / gap.clamp(min=1e-3)) ** 2
    acc = p.comfort_acc_max * (free - interaction)
    return acc.clamp(-p.acc_max, p.acc_max)


def idm_mobil_policy(env, seed: int = 0, params: IDMMobilParams | None = None):
    """(obs, info) -> actions [B, A] of the IDM-MOBIL driver on `env` (see module doc)."""
    p = (params or IDMMobilParams()).validate()
    k = env.num_actions
    dev = env.device
    a = env.num_agents
    action_ids = torch.arange(k, device=dev)
    is_lateral = torch.zeros(k, dtype=torch.bool, device=dev)
    is_lateral[[CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT]] = True
    longitudinal = [KEEP_LANE_SPEED, BRAKE, *range(FIRST_THROTTLE, k)]
    assert len(longitudinal) + 2 == k
    self_row = torch.eye(a, env.num_vehicles, dtype=torch.bool, device=dev)  # [A, N]

    def act(obs: dict[str, torch.Tensor], info: dict[str, Any]) -> torch.Tensor:  # [B, A]
        ego, veh = obs["ego"], obs["vehicles"]  # [B, A, Fe], [B, A, N, Fv]
        known = obs["known"] & ~self_row  # [B, A, N]
        v = ego[..., EGO["speed"]]
        s = ego[..., EGO["s"]]
        # A car changing lanes follows the traffic of its target lane (the lane it leaves is
        # the shield's, which keeps its rows until the change is over).
        lane = ego[..., EGO["target_lane"]].round()
        same_road = known & (veh[..., VEH["road"]] == ego[..., EGO["road"]].unsqueeze(-1))
        ds = veh[..., VEH["s"]] - s.unsqueeze(-1)  # [B, A, N] centre to centre along the road
        gap_all = ds.abs()
        v_other = veh[..., VEH["speed"]]
        v_lane = veh[..., VEH["lane"]].round()
        v_target = veh[..., VEH["target_lane"]].round()
        cand = lane.unsqueeze(-1) + torch.tensor([0.0, 1.0, -1.0], device=dev)  # [B, A, 3]
        occupies = (v_lane.unsqueeze(-2) == cand.unsqueeze(-1)) | (
            v_target.unsqueeze(-2) == cand.unsqueeze(-1)
        )  # [B, A, 3, N]
        in_lane = occupies & same_road.unsqueeze(-2)
        ahead = in_lane & (ds > 0).unsqueeze(-2)
        behind = in_lane & (ds <= 0).unsqueeze(-2)
        gaps = gap_all.unsqueeze(-2).expand_as(in_lane)
        lead_gap, lead_i = torch.where(ahead, gaps, torch.full_like(gaps, _NONE)).min(-1)
        foll_gap, foll_i = torch.where(behind, gaps, torch.full_like(gaps, _NONE)).min(-1)
        speeds = v_other.unsqueeze(-2).expand_as(in_lane)
        lead_v = speeds.gather(-1, lead_i.unsqueeze(-1)).squeeze(-1)  # [B, A, 3]
        foll_v = speeds.gather(-1, foll_i.unsqueeze(-1)).squeeze(-1)
        has_lead, has_foll = lead_gap < _NONE, foll_gap < _NONE
        lead_v = torch.where(has_lead, lead_v, v.unsqueeze(-1))
        # A red (or a yellow the car can still stop for) signal ahead: a standing leader.
        signal = ego[..., EGO["signal"]].round()
        stop = ego[..., EGO["dist_to_stop_line"]]
        can_stop = stop > v * v / (2.0 * -p.comfort_acc_min)
        halt = (stop < FAR) & ((signal != SIGNAL_GREEN) & ((signal != SIGNAL_YELLOW) | can_stop))
        halt = halt & (ego[..., EGO["in_junction"]] < 0.5)
        # the line as a point obstacle: standstill (centre distance d0) stop_margin before it
        line_gap = (stop - p.stop_margin + p.distance_wanted).clamp(min=1e-3)
        use_line = halt.unsqueeze(-1) & (line_gap.unsqueeze(-1) < lead_gap)
        lead_gap = torch.where(use_line, line_gap.unsqueeze(-1), lead_gap)
        lead_v = torch.where(use_line, torch.zeros_like(lead_v), lead_v)
        v3 = v.unsqueeze(-1).expand_as(lead_gap)
        acc = idm_acceleration(p, v3, lead_v, lead_gap)  # [B, A, 3] own acceleration per lane
        # MOBIL for the two side lanes.
        foll_now = idm_acceleration(p, foll_v, lead_v, torch.where(has_lead, lead_gap, _NONE))
        foll_after = idm_acceleration(p, foll_v, v3, foll_gap)
        foll_now = torch.where(has_foll, foll_now, torch.zeros_like(foll_now))
        foll_after = torch.where(has_foll, foll_after, torch.zeros_like(foll_after))
        old_foll_after = idm_acceleration(p, foll_v[..., :1], lead_v[..., :1], lead_gap[..., :1])
        old_foll_now = idm_acceleration(p, foll_v[..., :1], v3[..., :1], foll_gap[..., :1])
        old_term = torch.where(has_foll[..., :1], old_foll_after - old_foll_now, 0.0)
        gain = acc - acc[..., :1] + p.politeness * (foll_after - foll_now + old_term)
        safe = safe_set(info)
        safe = safe & info["available_actions"]
        side_ok = (foll_after >= -p.max_braking_imposed) & (gain >= p.min_gain)
        side_ok = side_ok & torch.stack(
            [
                torch.zeros_like(safe[..., 0]),
                safe[..., CHANGE_LANE_LEFT],
                safe[..., CHANGE_LANE_RIGHT],
            ],
            -1,
        )
        gain = torch.where(side_ok, gain, torch.full_like(gain, -torch.inf))
        best_side = gain.argmax(-1)  # 1: left, 2: right (0 where neither passes)
        want_change = side_ok.any(-1)
        change_action = torch.where(best_side == 1, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT)
        # Map onto the safe set.
        every = action_ids.expand(*v.shape, k)
        changing = ego_changing_lanes(obs, env.road.lane_width, env.config.lane_settled)
        changing = changing.unsqueeze(-1)
        _, _, nominal = accel_band(
            env.actions, env.config.vehicle, every, v.unsqueeze(-1), changing
        )
        target = acc[..., 0].unsqueeze(-1)
        score = (nominal - target).abs()  # [B, A, K]
        score = torch.where(is_lateral, score + 100.0, score)  # a lane change only as last resort
        chosen = (action_ids == change_action.unsqueeze(-1)) & want_change.unsqueeze(-1)
        score = torch.where(chosen, torch.full_like(score, -1.0), score)
        score = torch.where(safe, score, torch.full_like(score, torch.inf))
        action = score.argmin(-1)
        return torch.where(safe.any(-1), action, env.emergency_stop)

    return act

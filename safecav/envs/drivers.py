"""Who drives each vehicle in a step: the pedals and target lane of the CAVs (the chosen actions,
with the shield's corrections), the hazard vehicle (the scenario's hazard) and the UCVs (a
throttle level under the gap rule and the signal)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from safecav.envs.actions import ActionRules
from safecav.envs.spawn import EpisodeLanes
from safecav.scenarios import Scenario, SpawnKeys
from safecav.sim.actions import pedals_for_action
from safecav.sim.control import (
    idm_free_accel,
    idm_interaction_accel,
    junction_stop_gap,
    lane_leaders,
)
from safecav.sim.road import SIGNAL_GREEN, RoadMap, SignalPlan
from safecav.sim.state import ROLE_HAZV, WorldState
from safecav.sim.vehicle import powertrain_accel, throttle_brake_for
from safecav.sim.world import WorldConfig


class Controls(NamedTuple):
    """What every vehicle is told to do for one decision step, [B, N] each."""

    throttle: torch.Tensor  # pedal in [0, 1]
    brake: torch.Tensor  # pedal in [0, 1]
    target_lane: torch.Tensor  # long, lane index on the vehicle's road


class Drivers:
    """The controls of every vehicle of one scenario's episodes."""

    def __init__(
        self,
        scenario: Scenario,
        config: WorldConfig,
        road: RoadMap,
        rules: ActionRules,
        lanes: EpisodeLanes,
        device: torch.device,
    ):
        self.scenario = scenario
        self.config = config
        self.road = road
        self.rules = rules
        self.lanes = lanes
        self.device = device
        self.signal_plan: SignalPlan | None = scenario.signal_plan()

    def signal_state(self, state: WorldState) -> torch.Tensor:
        """Signal state of every road's approach, [B, R] long (all green without a signal)."""
        b, r = state.batch_size, self.road.num_roads
        if self.signal_plan is None or self.road.signal_group is None:
            return torch.full((b, r), SIGNAL_GREEN, dtype=torch.long, device=self.device)
        t = (state.time + state.signal_offset).unsqueeze(1)
        return self.signal_plan.state(t, self.road.signal_group.unsqueeze(0))

    def controls(
        self,
        st: WorldState,
        actions: torch.Tensor,
        lane_hash: torch.Tensor,
        shield_u: torch.Tensor | None = None,
        fallback_u: torch.Tensor | None = None,
    ) -> Controls:
        """Throttle, brake and target lane of every vehicle in `st` for the CAVs' `actions`
        [B, A] (pure, fixed shapes: compilable).

        `lane_hash` [B] is the lanes' `EpisodeLanes.lane_hash`; `shield_u` [B, A, K] are the
        shield's corrected accelerations (filter mode) and `fallback_u` [B, A] its fallback
        control (any shield), None without.
        """
        vp, cp = self.config.vehicle, self.config.control
        table, a = self.rules.table, self.rules.num_agents
        # Unconnected behaviour: throttle level, limited by the gap rule and the signal.
        gap, lead_v = lane_leaders(
            st.road,
            st.lane,
            st.target_lane,
            st.s,
            st.length,
            st.speed,
            st.alive,
            st.d,
            st.width,
            self.road.lane_width,
            st.heading - self.road.heading[st.road],
        )
        role = st.role
        hazard_now = st.time >= st.hazard_onset  # [B]
        reckless = (role == ROLE_HAZV) & hazard_now.unsqueeze(1)
        if self.road.has_junction:
            signal = self.signal_state(st).gather(1, st.road)
            stop_gap = junction_stop_gap(
                self.road, cp, st.road, st.s, st.speed, st.length, st.alive, signal, reckless
            )
            stop_closer = stop_gap < gap
            gap = torch.where(stop_closer, stop_gap, gap)
            lead_v = torch.where(stop_closer, torch.zeros_like(lead_v), lead_v)
        level = st.behavior
        zero = torch.zeros_like(level)
        a_level = powertrain_accel(vp, st.speed, level, zero)
        desired = self.scenario.desired_speed(level)
        a_rule = torch.minimum(
            idm_free_accel(cp, st.speed, desired), idm_interaction_accel(cp, st.speed, gap, lead_v)
        )
        follow_thr, follow_brk = throttle_brake_for(vp, st.speed, a_rule)
        limited = a_rule < a_level
        throttle = torch.where(limited, follow_thr, level)
        brake = torch.where(limited, follow_brk, zero)
        # Hazard vehicle while its hazard is active.
        keys = SpawnKeys(self.lanes.seed, self.lanes.lane_index, st.episode, st.step, lane_hash)
        h_thr, h_brk, h_active = self.scenario.hazard_pedals(st, keys)
        is_haz = (role == ROLE_HAZV) & h_active.unsqueeze(1)  # onset is inf without a hazard
        throttle = torch.where(is_haz, h_thr.unsqueeze(1), throttle)
        brake = torch.where(is_haz, h_brk.unsqueeze(1), brake)
        # CAVs: the chosen actions.
        changing = self.rules.changing_lanes(st)
        cav_thr, cav_brk = pedals_for_action(table, vp, actions, st.speed[:, :a], changing=changing)
        # Controls the shield planned are held as the mean over the physics sub-steps.
        sub = (self.config.dt / self.config.substeps, self.config.substeps)
        num_actions = self.rules.num_actions
        if shield_u is not None:
            u = shield_u  # [B, A, K] corrected accelerations
            policy_action = actions < num_actions
            chosen = u.gather(2, actions.clamp(max=num_actions - 1).unsqueeze(-1)).squeeze(-1)
            use = policy_action & torch.isfinite(chosen)
            f_thr, f_brk = pedals_for_action(
                table, vp, actions, st.speed[:, :a], torch.where(use, chosen, 0.0), *sub
            )
            cav_thr = torch.where(use, f_thr, cav_thr)
            cav_brk = torch.where(use, f_brk, cav_brk)
        if fallback_u is not None:
            # No safe action: the shield's fallback control (ShieldConfig.fallback).
            fallback = fallback_u  # [B, A]
            use = (actions == self.rules.emergency_stop) & torch.isfinite(fallback)
            e_thr, e_brk = throttle_brake_for(vp, st.speed[:, :a], torch.nan_to_num(fallback), *sub)
            cav_thr = torch.where(use, e_thr, cav_thr)
            cav_brk = torch.where(use, e_brk, cav_brk)
        throttle = torch.cat([cav_thr, throttle[:, a:]], dim=1)
        brake = torch.cat([cav_brk, brake[:, a:]], dim=1)
        target = st.target_lane[:, :a] + table.lane_delta[actions]
        target = torch.cat([target, st.target_lane[:, a:]], dim=1)
        return Controls(throttle, brake, target)

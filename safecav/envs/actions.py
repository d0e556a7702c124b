"""Which actions an agent may take, and what the env carries out for one it may not: the
actions' availability, the check of a step's `actions` argument, and the substitution of the
closest allowed action (`invalid_action="substitute"`)."""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from safecav.sim.actions import (
    CHANGE_LANE_LEFT,
    CHANGE_LANE_RIGHT,
    ActionTable,
    accel_band,
    action_names,
    lane_change_under_way,
)
from safecav.sim.road import RoadMap
from safecav.sim.state import WorldState
from safecav.sim.vehicle import VehicleParams
from safecav.sim.world import WorldConfig

INVALID_ACTION_MODES = ("raise", "substitute")
"""What `step` does with an action outside the agent's allowed set (unavailable, or not in the
shield's safe set). raise: ValueError naming the agent and the action. substitute: carry out the
closest allowed action instead (see `ActionRules.substitute`) and report it in
`info["substituted"]`, `info["executed_actions"]` and the episode metric `substitutions`."""

LANE_MISMATCH_WEIGHT = 1.0e3
"""Weight of a lane-change difference in the substitution distance [m/s^2 per lane]: larger than
any gap between nominal accelerations, so the lateral intent is matched first."""

Decision = dict[str, Any]
"""The decision info of a state (what `step` checks actions against): "available_actions" and
"safe_actions" [B, A, K] bool, and with a shield "emergency" [B, A] and "shield" (its
`ShieldResult`)."""


class Executed(NamedTuple):
    """The actions a step carries out."""

    actions: torch.Tensor  # [B, A] long, in [0, K) or the emergency stop
    substituted: torch.Tensor  # [B, A] bool, where they differ from the requested ones


class ActionRules:
    """The action set of one env and the rules that decide which of its actions are allowed."""

    def __init__(
        self,
        table: ActionTable,
        names: list[str],
        road: RoadMap,
        vehicle: VehicleParams,
        lane_settled: float,
        num_agents: int,
        invalid_action: str,
        device: torch.device,
    ):
        """`lane_settled`: lateral distance from the target lane's centre under which a lane
        change is finished [m]; `invalid_action`: one of `INVALID_ACTION_MODES`."""
        self.table = table
        self.names = names
        self.num_actions = len(names)
        self.emergency_stop = table.emergency_stop
        self.road = road
        self.vehicle = vehicle
        self.lane_settled = lane_settled
        self.num_agents = num_agents
        self.invalid_action = invalid_action
        self.device = device

    @classmethod
    def of_config(
        cls,
        config: WorldConfig,
        road: RoadMap,
        num_agents: int,
        invalid_action: str,
        device: torch.device,
    ) -> ActionRules:
        """The action set of `config` (its `k` throttle bands) on `road`."""
        table = config.action_table(device)
        names = action_names(config.k)
        return cls(
            table,
            names,
            road,
            config.vehicle,
            config.lane_settled,
            num_agents,
            invalid_action,
            device,
        )

    def changing_lanes(self, st: WorldState) -> torch.Tensor:
        """Which agents are still changing lanes in `st`, [B, A] bool
        (`safecav.sim.actions.lane_change_under_way`)."""
        a = self.num_agents
        return lane_change_under_way(
            st.lane[:, :a],
            st.target_lane[:, :a],
            st.d[:, :a],
            self.road.lane_width,
            self.lane_settled,
        )

    def available(self, st: WorldState) -> torch.Tensor:
        """Which actions each agent can carry out in `st`, [B, A, K] bool.

        A lane change needs a lane on that side, a finished previous lane change, and the car
        outside the junction box; the other actions are always available.
        """
        a = self.num_agents
        lane, road_id = st.lane[:, :a], st.road[:, :a]
        settled = ~self.changing_lanes(st)
        free = settled & ~self.road.in_junction(st.pos[:, :a]) & st.alive[:, :a]
        avail = torch.ones(st.batch_size, a, self.num_actions, dtype=torch.bool, device=self.device)
        avail[..., CHANGE_LANE_LEFT] = free & (lane + 1 < self.road.num_lanes[road_id])
        avail[..., CHANGE_LANE_RIGHT] = free & (lane > 0)
        return avail

    def check(self, actions: Any, num_envs: int) -> torch.Tensor:
        """`actions`, a step's argument, as a [B, A] long tensor on the env's device
        (ValueError when it is not an integer tensor of that shape with values in the action
        set)."""
        b, a = num_envs, self.num_agents
        if not isinstance(actions, torch.Tensor) or actions.dtype not in (torch.int64, torch.int32):
            raise ValueError("actions must be an integer (long) tensor of shape [B, A]")
        if tuple(actions.shape) != (b, a):
            raise ValueError(
                f"actions must have shape [B, A] = [{b}, {a}], got {list(actions.shape)}"
            )
        actions = actions.to(device=self.device, dtype=torch.long)
        if bool(((actions < 0) | (actions > self.emergency_stop)).any()):
            raise ValueError(
                f"actions must lie in 0..{self.num_actions - 1} ({', '.join(self.names)}) "
                f"or {self.emergency_stop} (EMERGENCY_STOP)"
            )
        return actions

    def allowed_mask(self, decision: Decision, st: WorldState) -> torch.Tensor:
        """[B, A, K+1] bool: the actions `step` accepts in `st` under `decision` (available
        and, with a shield, safe; EMERGENCY_STOP always; anything for an agent whose vehicle
        has left)."""
        allowed = decision["available_actions"] & decision["safe_actions"]
        allowed = torch.cat([allowed, torch.ones_like(allowed[..., :1])], dim=-1)
        return allowed | ~st.alive[:, : self.num_agents].unsqueeze(-1)

    def action_mask(self, decision: Decision) -> torch.Tensor:
        """[B, A, K+1] bool: the actions a masked policy may choose under `decision`. The K
        policy actions where available and, with a shield, safe; EMERGENCY_STOP (index K)
        exactly where none of them is, so that no mask is empty and a masked policy has the
        choices safecav's own policies have (the stop only as the fallback)."""
        allowed = decision["available_actions"] & decision["safe_actions"]
        return torch.cat([allowed, ~allowed.any(-1, keepdim=True)], dim=-1)

    def enforce(self, actions: torch.Tensor, decision: Decision, st: WorldState) -> Executed:
        """The actions to carry out for the checked `actions` [B, A] in `st` under `decision`:
        unchanged where allowed; elsewhere a ValueError (invalid_action="raise") or the closest
        allowed action ("substitute")."""
        allowed = self.allowed_mask(decision, st)
        ok = allowed.gather(2, actions.unsqueeze(-1)).squeeze(-1)
        if bool(ok.all()):
            return Executed(actions, torch.zeros_like(ok))
        if self.invalid_action == "raise":
            bad = (~ok).nonzero()[0].tolist()
            available = decision["available_actions"][bad[0], bad[1]]
            requested = int(actions[bad[0], bad[1]])
            what, key = "is unavailable", "available_actions"
            if requested < self.num_actions and bool(available[requested]):
                what, key = "is not in the shield's safe set", "safe_actions"
            raise ValueError(
                f"action {self.names[requested]} of agent {bad[1]} in episode lane "
                f"{bad[0]} {what} (see info['{key}']; EMERGENCY_STOP is always allowed; "
                "invalid_action='substitute' carries out the closest allowed action instead)"
            )
        return Executed(self.substitute(actions, decision, st), ~ok)

    def substitute(self, actions: torch.Tensor, decision: Decision, st: WorldState):
        """The closest allowed action to each of `actions` [B, A] -> [B, A] long.

        Closest: the same lane change first (|difference of lane deltas|), then the nearest
        nominal acceleration at the current speed, then the lower index. Without any allowed
        policy action (the shield found none safe) it is EMERGENCY_STOP, the shield's fallback.
        Allowed actions are returned unchanged.
        """
        allowed_all = self.allowed_mask(decision, st)  # [B, A, K+1]
        allowed = allowed_all[..., : self.num_actions]
        table, a = self.table, self.num_agents
        ids = torch.arange(self.num_actions + 1, device=self.device).expand(*actions.shape, -1)
        changing = self.changing_lanes(st).unsqueeze(-1)
        _, _, nominal = accel_band(table, self.vehicle, ids, st.speed[:, :a, None], changing)
        req_nominal = nominal.gather(2, actions.unsqueeze(-1))  # [B, A, 1]
        req_delta = table.lane_delta[actions].unsqueeze(-1)
        distance = (table.lane_delta[: self.num_actions] - req_delta).abs() * (
            LANE_MISMATCH_WEIGHT
        ) + (nominal[..., : self.num_actions] - req_nominal).abs()
        distance = torch.where(allowed, distance, torch.full_like(distance, torch.inf))
        closest = distance.argmin(-1)  # the first index among ties
        closest = torch.where(allowed.any(-1), closest, self.emergency_stop)
        ok = allowed_all.gather(2, actions.unsqueeze(-1)).squeeze(-1)
        return torch.where(ok, actions, closest)

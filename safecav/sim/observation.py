"""Per-agent observations, batched over [B, A]: ego state, known vehicles, intentions, map.

Features of vehicles an agent does not know are zero, so nothing leaks from the true state into
a policy or the shield; `known` says which rows are real.
"""

from __future__ import annotations

import torch

from safecav.sim.road import RoadMap
from safecav.sim.sensing import Knowledge
from safecav.sim.state import ROLE_CAV, WorldState

EGO_FEATURES = (
    "x",
    "y",
    "speed",
    "cos_heading",
    "sin_heading",
    "accel",
    "steering",
    "road",
    "lane",
    "target_lane",
    "num_lanes",
    "s",
    "d",
    "signal",
    "dist_to_stop_line",
    "in_junction",
    "alive",
    "time",
)
VEHICLE_FEATURES = (
    "rel_x",
    "rel_y",
    "rel_vx",
    "rel_vy",
    "cos_rel_heading",
    "sin_rel_heading",
    "speed",
    "accel",
    "accel_known",
    "length",
    "width",
    "connected",
    "road",
    "lane",
    "target_lane",
    "s",
    "d",
    "in_junction",
    "x",
    "y",
    "heading",
)
MAP_FEATURES = (
    "rel_x",
    "rel_y",
    "cos_rel_heading",
    "sin_rel_heading",
    "is_ego_lane",
    "is_target_lane",
    "signal_green",
    "signal_yellow",
    "signal_red",
    "is_junction",
    "lane",
    "road",
)
EGO = {name: i for i, name in enumerate(EGO_FEATURES)}
VEH = {name: i for i, name in enumerate(VEHICLE_FEATURES)}
MAP = {name: i for i, name in enumerate(MAP_FEATURES)}

NO_INTENTION = -1
"""Intention value where no shared action is known."""
FAR = 100.0
"""Distance reported when there is no stop line ahead [m]."""


def lane_nodes(road: RoadMap) -> tuple[torch.Tensor, torch.Tensor]:
    """Road and lane index of every lane node, [M_lanes] long each."""
    roads, lanes = [], []
    for r in range(road.num_roads):  # static geometry, once per scenario
        for lane in range(int(road.num_lanes[r])):
            roads.append(r)
            lanes.append(lane)
    dev = road.origin.device
    return torch.tensor(roads, device=dev), torch.tensor(lanes, device=dev)


def _to_ego_frame(vec: torch.Tensor, cos_h: torch.Tensor, sin_h: torch.Tensor) -> torch.Tensor:
    """Rotate world vectors [..., 2] into the ego frame given ego cos/sin heading [...]."""
    x, y = vec[..., 0], vec[..., 1]
    return torch.stack([cos_h * x + sin_h * y, -sin_h * x + cos_h * y], dim=-1)


def observe(
    state: WorldState,
    road: RoadMap,
    knowledge: Knowledge,
    road_signal: torch.Tensor,  # [B, R] signal state of each road's approach
    num_agents: int,
    comm: bool,
    time_scale: float,
    lanes: tuple[torch.Tensor, torch.Tensor],
) -> dict[str, torch.Tensor]:
    """Build the observation dict (see docs/design.md "Observations") for every agent."""
    a = num_agents
    b, n = state.batch_size, state.num_vehicles
    dev = state.pos.device
    f32 = torch.float32
    known = knowledge.known
    signal = road_signal.gather(1, state.road)  # [B, N]
    ego_pos = state.pos[:, :a]  # [B, A, 2]
    ego_h = state.heading[:, :a]
    cos_h, sin_h = torch.cos(ego_h), torch.sin(ego_h)
    ego_road = state.road[:, :a]
    in_junction = road.in_junction(state.pos)  # [B, N]
    if road.has_junction:
        stop = road.stop_line_s[ego_road] - (state.s[:, :a] + 0.5 * state.length[:, :a])
        stop = torch.where(stop >= -0.5, stop.clamp(max=FAR), torch.full_like(stop, FAR))
    else:
        stop = torch.full_like(ego_h, FAR)
    ego = torch.stack(
        [
            ego_pos[..., 0],
            ego_pos[..., 1],
            state.speed[:, :a],
            cos_h,
            sin_h,
            state.accel[:, :a],
            state.steering[:, :a],
            ego_road.to(f32),
            state.lane[:, :a].to(f32),
            state.target_lane[:, :a].to(f32),
            road.num_lanes[ego_road].to(f32),
            state.s[:, :a],
            state.d[:, :a],
            signal[:, :a].to(f32),
            stop,
            in_junction[:, :a].to(f32),
            state.alive[:, :a].to(f32),
            (state.time / time_scale).unsqueeze(1).expand(b, a),
        ],
        dim=-1,
    )
    # Vehicles, relative to each agent.
    rel = state.pos.unsqueeze(1) - ego_pos.unsqueeze(2)  # [B, A, N, 2]
    c1, s1 = cos_h.unsqueeze(2), sin_h.unsqueeze(2)
    rel_e = _to_ego_frame(rel, c1, s1)
    vel = state.speed.unsqueeze(-1) * torch.stack(
        [torch.cos(state.heading), torch.sin(state.heading)], -1
    )
    ego_vel = vel[:, :a]
    rel_v = _to_ego_frame(vel.unsqueeze(1) - ego_vel.unsqueeze(2), c1, s1)
    dh = state.heading.unsqueeze(1) - ego_h.unsqueeze(2)
    connected = (state.role == ROLE_CAV).unsqueeze(1).expand(b, a, n)
    accel_known = connected & torch.tensor(comm, device=dev)
    intention = torch.where(
        accel_known & known,
        state.last_action.unsqueeze(1).expand(b, a, n),
        torch.full((b, a, n), NO_INTENTION, dtype=torch.long, device=dev),
    )
    target_lane = torch.where(accel_known, state.target_lane.unsqueeze(1), state.lane.unsqueeze(1))

    def per(x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(1).expand(b, a, n).to(f32)

    vehicles = torch.stack(
        [
            rel_e[..., 0],
            rel_e[..., 1],
            rel_v[..., 0],
            rel_v[..., 1],
            torch.cos(dh),
            torch.sin(dh),
            per(state.speed),
            per(state.accel) * accel_known,
            accel_known.to(f32),
            per(state.length),
            per(state.width),
            connected.to(f32),
            per(state.road),
            per(state.lane),
            target_lane.to(f32),
            per(state.s),
            per(state.d),
            per(in_junction),
            per(state.pos[..., 0]),
            per(state.pos[..., 1]),
            per(state.heading),
        ],
        dim=-1,
    )
    vehicles = vehicles * known.unsqueeze(-1)
    # Map nodes: every lane (nearest centre-line point to the ego) and the junction.
    lane_road, lane_idx = lanes
    s_on = ((ego_pos.unsqueeze(2) - road.origin[lane_road]) * road.direction[lane_road]).sum(-1)
    s_on = torch.minimum(s_on.clamp(min=0.0), road.length[lane_road])  # [B, A, M]
    pts = road.cartesian(
        s_on, road.lane_offset(lane_idx).expand_as(s_on), lane_road.expand_as(s_on)
    )
    pts_e = _to_ego_frame(pts - ego_pos.unsqueeze(2), c1, s1)
    lane_h = road.heading[lane_road] - ego_h.unsqueeze(2)
    is_ego = (lane_road == ego_road.unsqueeze(2)) & (lane_idx == state.lane[:, :a].unsqueeze(2))
    is_tgt = (lane_road == ego_road.unsqueeze(2)) & (
        lane_idx == state.target_lane[:, :a].unsqueeze(2)
    )
    lane_signal = road_signal[:, lane_road]  # [B, M]
    lane_signal = lane_signal.unsqueeze(1).expand(b, a, -1)
    m = lane_road.shape[0]
    zeros = torch.zeros(b, a, m, device=dev)
    map_nodes = torch.stack(
        [
            pts_e[..., 0],
            pts_e[..., 1],
            torch.cos(lane_h),
            torch.sin(lane_h),
            is_ego.to(f32),
            is_tgt.to(f32),
            (lane_signal == 0).to(f32),
            (lane_signal == 1).to(f32),
            (lane_signal == 2).to(f32),
            zeros,
            lane_idx.to(f32).expand(b, a, m),
            lane_road.to(f32).expand(b, a, m),
        ],
        dim=-1,
    )
    if road.has_junction:
        cx, cy = road.junction_center
        jc = torch.tensor([cx, cy], device=dev) - ego_pos  # [B, A, 2]
        jc_e = _to_ego_frame(jc, cos_h, sin_h)
        junction = torch.zeros(b, a, 1, len(MAP_FEATURES), device=dev)
        junction[..., 0, MAP["rel_x"]] = jc_e[..., 0]
        junction[..., 0, MAP["rel_y"]] = jc_e[..., 1]
        junction[..., 0, MAP["cos_rel_heading"]] = 1.0
        junction[..., 0, MAP["is_junction"]] = 1.0
        junction[..., 0, MAP["road"]] = -1.0
        map_nodes = torch.cat([map_nodes, junction], dim=2)
    map_mask = torch.ones(map_nodes.shape[:3], dtype=torch.bool, device=dev)
    return {
        "ego": ego,
        "vehicles": vehicles,
        "known": known,
        "source": knowledge.source,
        "intention": intention,
        "map": map_nodes,
        "map_mask": map_mask,
    }

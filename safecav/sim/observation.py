"""Per-agent observations, batched over [B, A]: ego state, known vehicles, intentions, map.

Features of vehicles an agent does not know are zero, so nothing leaks from the true state into
a policy or the shield; `known` says which rows are real.
"""

from __future__ import annotations

import torch

from safecav.sim.actions import lane_change_under_way
from safecav.sim.channel import UNKNOWN_AGE, Received
from safecav.sim.channel import F as CHANNEL_FIELDS
from safecav.sim.features import EGO, FAR, MAP, MAP_FEATURES, NO_INTENTION
from safecav.sim.road import RoadMap
from safecav.sim.sensing import Knowledge
from safecav.sim.state import ROLE_CAV, WorldState


def num_map_nodes(road: RoadMap) -> int:
    """M, the number of map nodes `observe` builds on `road`: one per lane, plus the junction."""
    return int(road.num_lanes.sum()) + int(road.has_junction)


def ego_changing_lanes(obs: dict[str, torch.Tensor], lane_width: float, settled: float):
    """Which agents are still changing lanes, from their observation, [B, A] bool
    (`safecav.sim.actions.lane_change_under_way` of the ego features)."""
    ego = obs["ego"]
    return lane_change_under_way(
        ego[..., EGO["lane"]], ego[..., EGO["target_lane"]], ego[..., EGO["d"]], lane_width, settled
    )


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


def _vehicle_view(state: WorldState, received: Received | None, comm: bool) -> dict:
    """Per-vehicle fields as the agents know them, [B, V, N] each: V = 1 (every agent sees the
    true state, masked later by `known`) without a channel, V = A (what each agent received)
    with one."""
    if received is None:
        connected = state.role == ROLE_CAV
        fields = {
            "pos": state.pos,
            "heading": state.heading,
            "speed": state.speed,
            "accel": state.accel,
            "road": state.road,
            "lane": state.lane,
            "target_lane": state.target_lane,
            "s": state.s,
            "d": state.d,
            "length": state.length,
            "width": state.width,
            "connected": connected,
            "accel_known": connected & comm,
            "last_action": state.last_action,
        }
        return {k: v.unsqueeze(1) for k, v in fields.items()}
    vals = received.values
    col = CHANNEL_FIELDS
    # Adjacent columns are read as slices (views), not gathered.
    as_long = vals[..., col["road"] : col["last_action"] + 1].to(torch.long)
    road_id, lane, target, last = as_long.unbind(-1)
    return {
        "pos": vals[..., col["x"] : col["y"] + 1],
        "heading": vals[..., col["heading"]],
        "speed": vals[..., col["speed"]],
        "accel": vals[..., col["accel"]],
        "road": road_id,
        "lane": lane,
        "target_lane": target,
        "s": vals[..., col["s"]],
        "d": vals[..., col["d"]],
        "length": vals[..., col["length"]],
        "width": vals[..., col["width"]],
        "connected": (state.role == ROLE_CAV).unsqueeze(1) & received.known,
        "accel_known": received.shared,
        "last_action": last,
    }


def observe(
    state: WorldState,
    road: RoadMap,
    knowledge: Knowledge,
    road_signal: torch.Tensor,  # [B, R] signal state of each road's approach
    num_agents: int,
    comm: bool,
    time_scale: float,
    lanes: tuple[torch.Tensor, torch.Tensor],
    received: Received | None = None,
) -> dict[str, torch.Tensor]:
    """Build the observation dict (see docs/design.md "Observations") for every agent.

    Without a V2X channel (`received` None) every known vehicle is seen as it is; with one, as
    the agent received it (`safecav.sim.channel`), with the age of that knowledge in `age`.
    Built from a few large ops (the simulator is dispatch-bound): the per-vehicle features are
    stacked once per vehicle and broadcast over the agents, integer and boolean features are
    converted to float in one op each.
    """
    a = num_agents
    b, n = state.batch_size, state.num_vehicles
    dev = state.pos.device
    f32 = torch.float32
    known = knowledge.known
    ego_pos = state.pos[:, :a]  # [B, A, 2]
    ego_h = state.heading[:, :a]
    cos_h, sin_h = torch.cos(ego_h), torch.sin(ego_h)
    ego_road = state.road[:, :a]
    if road.has_junction:
        stop = road.stop_line_s[ego_road] - (state.s[:, :a] + 0.5 * state.length[:, :a])
        stop = torch.where(stop >= -0.5, stop.clamp(max=FAR), torch.full_like(stop, FAR))
    else:
        stop = torch.full_like(ego_h, FAR)
    view = _vehicle_view(state, received, comm)
    pos, heading = view["pos"], view["heading"]  # [B, V, N, 2], [B, V, N]
    in_junction = road.in_junction(pos)  # [B, V, N]
    accel_known = view["accel_known"]
    target_lane = torch.where(accel_known, view["target_lane"], view["lane"])
    # Integer and boolean per-vehicle features, converted to float together: [B, V, N, 6].
    discrete = torch.stack(
        [
            view["road"],
            view["lane"],
            target_lane,
            accel_known.long(),
            view["connected"].long(),
            in_junction.long(),
        ],
        dim=-1,
    ).to(f32)
    d_road, d_lane, d_target_known, d_ak, d_conn, d_junc = discrete.unbind(-1)
    ego_discrete = torch.stack(
        [
            ego_road,
            state.lane[:, :a],
            state.target_lane[:, :a],
            road_signal.gather(1, ego_road),
            road.in_junction(ego_pos).long(),
        ],
        dim=-1,
    ).to(f32)
    ego = torch.stack(
        [
            ego_pos[..., 0],
            ego_pos[..., 1],
            state.speed[:, :a],
            cos_h,
            sin_h,
            state.accel[:, :a],
            state.steering[:, :a],
            ego_discrete[..., 0],
            ego_discrete[..., 1],
            ego_discrete[..., 2],
            road.num_lanes[ego_road].to(f32),
            state.s[:, :a],
            state.d[:, :a],
            ego_discrete[..., 3],
            stop,
            ego_discrete[..., 4],
            state.alive[:, :a].to(f32),
            (state.time / time_scale).unsqueeze(1).expand(b, a),
        ],
        dim=-1,
    )
    # Vehicles, relative to each agent: 6 relative features [B, A, N, 6], then the features
    # of the vehicle itself [B, V, N, 16] broadcast over the agents.
    rel = pos - ego_pos.unsqueeze(2)  # [B, A, N, 2]
    c1, s1 = cos_h.unsqueeze(2), sin_h.unsqueeze(2)
    vel = view["speed"].unsqueeze(-1) * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    ego_vel = state.speed[:, :a].unsqueeze(-1) * torch.stack([cos_h, sin_h], -1)
    rel_v = vel - ego_vel.unsqueeze(2)
    dh = heading - ego_h.unsqueeze(2)
    rx, ry, vx, vy = rel[..., 0], rel[..., 1], rel_v[..., 0], rel_v[..., 1]
    relative = torch.stack(
        [
            c1 * rx + s1 * ry,
            -s1 * rx + c1 * ry,
            c1 * vx + s1 * vy,
            -s1 * vx + c1 * vy,
            torch.cos(dh),
            torch.sin(dh),
        ],
        dim=-1,
    )
    age = torch.zeros_like(known, dtype=f32) if received is None else received.age
    own = torch.stack(
        [
            view["speed"],
            view["accel"] * accel_known,
            d_ak,
            view["length"],
            view["width"],
            d_conn,
            d_road,
            d_lane,
            d_target_known,
            view["s"],
            view["d"],
            d_junc,
            pos[..., 0],
            pos[..., 1],
            heading,
        ],
        dim=-1,
    )
    own = own.expand(b, a, n, own.shape[-1])
    vehicles = torch.cat([relative, own, age.unsqueeze(-1)], dim=-1)
    vehicles = vehicles * known.unsqueeze(-1)
    intention = torch.where(accel_known & known, view["last_action"], NO_INTENTION)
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
        "age": age * known,
        "shared_age": age * 0.0 if received is None else received.shared_age,
        "heard": torch.zeros_like(known) if received is None else received.heard,
        "radar_age": (
            torch.full(
                (b, a),
                0.0 if comm and road.radar_position is not None else UNKNOWN_AGE,
                device=dev,
            )
            if received is None
            else received.radar_age
        ),
        "map": map_nodes,
        "map_mask": map_mask,
    }

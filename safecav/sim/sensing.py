"""What each CAV knows: own sensing with line of sight, V2V sharing and the roadside radar.

Sources, in priority order (`source` codes): own sensing, V2V (a connected vehicle's own
broadcast state), V2V relay (a detection another CAV shares), infrastructure (the radar).
With `comm=False` only own sensing counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from safecav.sim.road import RoadMap

SOURCE_NONE, SOURCE_OWN, SOURCE_V2V, SOURCE_RELAY, SOURCE_INFRA = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class SensingParams:
    """Ranges of sensors and radios."""

    sensor_range: float = 50.0
    """Range of on-board detection (camera / LiDAR) [m]."""
    comm_range: float = 100.0
    """Range of V2V and vehicle-to-infrastructure radio [m]."""
    vehicle_occlusion: bool = True
    """Whether vehicles hide what is behind them from on-board sensors."""
    occluder_radius_factor: float = 0.5
    """A vehicle blocks sight lines passing within this fraction of its width of its centre [-]."""


@dataclass
class Knowledge:
    """What each agent knows about each vehicle this step."""

    known: torch.Tensor  # [B, A, N] bool, never true for the agent itself
    source: torch.Tensor  # [B, A, N] long, SOURCE_* code
    own: torch.Tensor  # [B, A, N] bool, detected by the agent's own sensors


def _segment_hits_boxes(p0: torch.Tensor, p1: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Whether segments p0->p1 ([..., 2]) cross any axis-aligned box [Q, 4]; returns [...]."""
    d = (p1 - p0).unsqueeze(-2)  # [..., 1, 2]
    o = p0.unsqueeze(-2)
    lo, hi = boxes[:, :2], boxes[:, 2:]  # [Q, 2]
    eps = 1e-9
    inv = 1.0 / torch.where(d.abs() < eps, torch.full_like(d, eps), d)
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    t_near = torch.minimum(t1, t2).amax(-1)  # [..., Q]
    t_far = torch.maximum(t1, t2).amin(-1)
    return ((t_near <= t_far) & (t_far >= 0) & (t_near <= 1)).any(-1)


def own_detection(
    pos: torch.Tensor,  # [B, N, 2]
    width: torch.Tensor,  # [B, N]
    alive: torch.Tensor,  # [B, N]
    num_agents: int,
    road: RoadMap,
    params: SensingParams,
) -> torch.Tensor:
    """Vehicles each agent's own sensors detect: in range, in line of sight; [B, A, N] bool."""
    obs = pos[:, :num_agents]  # [B, A, 2]
    rel = pos.unsqueeze(1) - obs.unsqueeze(2)  # [B, A, N, 2]
    dist2 = (rel * rel).sum(-1)
    visible = (dist2 <= params.sensor_range**2) & alive.unsqueeze(1)
    if road.buildings is not None and road.buildings.numel() > 0:
        p0 = obs.unsqueeze(2).expand_as(rel)
        visible = visible & ~_segment_hits_boxes(p0, pos.unsqueeze(1).expand_as(rel), road.buildings)
    if params.vehicle_occlusion:
        # Occluder k lies on the sight line a -> j when its projection falls strictly between
        # them and its perpendicular distance is below its radius: [B, A, j, k].
        occ_rel = rel.unsqueeze(2)  # [B, A, 1, k, 2] offsets of occluders from the observer
        seg = rel.unsqueeze(3)  # [B, A, j, 1, 2]
        seg_len2 = dist2.unsqueeze(3).clamp(min=1e-6)
        t = (occ_rel * seg).sum(-1) / seg_len2
        perp = occ_rel - t.unsqueeze(-1) * seg
        perp2 = (perp * perp).sum(-1)
        radius = (params.occluder_radius_factor * width).unsqueeze(1).unsqueeze(2)  # [B,1,1,k]
        blocks = (t > 0) & (t < 1) & (perp2 < radius * radius) & alive.unsqueeze(1).unsqueeze(2)
        n = pos.shape[1]
        eye = torch.eye(n, dtype=torch.bool, device=pos.device)
        blocks = blocks & ~eye.unsqueeze(0).unsqueeze(0)  # the target never hides itself
        visible = visible & ~blocks.any(-1)
    self_mask = torch.eye(num_agents, pos.shape[1], dtype=torch.bool, device=pos.device)
    return visible & ~self_mask


def knowledge(
    pos: torch.Tensor,  # [B, N, 2]
    width: torch.Tensor,  # [B, N]
    alive: torch.Tensor,  # [B, N]
    num_agents: int,
    road: RoadMap,
    params: SensingParams,
    comm: bool,
) -> Knowledge:
    """Combine own sensing, V2V and infrastructure into each agent's knowledge."""
    own = own_detection(pos, width, alive, num_agents, road, params)
    b, n = pos.shape[0], pos.shape[1]
    a = num_agents
    self_mask = torch.eye(a, n, dtype=torch.bool, device=pos.device)
    source = torch.where(own, SOURCE_OWN, SOURCE_NONE)
    if not comm:
        return Knowledge(known=own, source=source, own=own)
    cav = pos[:, :a]
    cav_dist2 = ((cav.unsqueeze(2) - cav.unsqueeze(1)) ** 2).sum(-1)  # [B, A, A]
    cav_alive = alive[:, :a]
    link = (cav_dist2 <= params.comm_range**2) & cav_alive.unsqueeze(1) & cav_alive.unsqueeze(2)
    link = link & ~torch.eye(a, dtype=torch.bool, device=pos.device)
    v2v = torch.zeros(b, a, n, dtype=torch.bool, device=pos.device)
    v2v[:, :, :a] = link
    relay = (link.to(torch.float32) @ own.to(torch.float32)) > 0  # [B, A, N]
    infra = torch.zeros_like(own)
    if road.radar_position is not None:
        radar = torch.tensor(road.radar_position, dtype=pos.dtype, device=pos.device)
        seen = (((pos - radar) ** 2).sum(-1) <= road.radar_range**2) & alive  # [B, N]
        served = ((cav - radar) ** 2).sum(-1) <= params.comm_range**2  # [B, A]
        infra = seen.unsqueeze(1) & (served & cav_alive).unsqueeze(2)
    # Lowest priority first, so that each better source overwrites a worse one.
    for code, mask in ((SOURCE_INFRA, infra), (SOURCE_RELAY, relay), (SOURCE_V2V, v2v)):
        source = torch.where(mask, code, source)
    source = torch.where(own, SOURCE_OWN, source)
    source = torch.where(self_mask | ~alive.unsqueeze(1), SOURCE_NONE, source)
    known = source != SOURCE_NONE
    return Knowledge(known=known, source=source, own=own)

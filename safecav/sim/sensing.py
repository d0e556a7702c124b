"""What each CAV knows: own sensing with line of sight, V2V sharing and the roadside radar.

Sources, in priority order (`source` codes): own sensing, V2V (a connected vehicle's own
broadcast state), V2V relay (a detection another CAV shares), infrastructure (the radar).
With `comm=False` only own sensing counts.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from safecav.sim.road import RoadMap

SOURCE_NONE, SOURCE_OWN, SOURCE_V2V, SOURCE_RELAY, SOURCE_INFRA = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class SensingParams:
    """Ranges of sensors and radios."""

    sensor_range: float = 100.0
    """Range of on-board detection (camera / LiDAR) [m]."""
    comm_range: float = 100.0
    """Range of V2V and vehicle-to-infrastructure radio [m]."""
    vehicle_occlusion: bool = True
    """Whether vehicles hide what is behind them from on-board sensors."""
    occluder_radius_factor: float = 0.5
    """A vehicle blocks sight lines passing within this fraction of its width of its centre [-]."""
    perfect: bool = False
    """Every vehicle is detected, whatever the range and the sight lines (a privileged
    reference, `WorldConfig.perfect_sensing`)."""


@dataclass
class Knowledge:
    """What each agent knows about each vehicle this step."""

    known: torch.Tensor  # [B, A, N] bool, never true for the agent itself
    source: torch.Tensor  # [B, A, N] long, SOURCE_* code
    own: torch.Tensor  # [B, A, N] bool, detected by the agent's own sensors


def segment_hits_boxes(p0: torch.Tensor, p1: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Whether segments p0->p1 ([..., 2]) cross any axis-aligned box [Q, 4]; returns [...].

    The slab test, one axis at a time, laid out boxes first ([Q, S] for the S segments): a
    short last dimension (Q = 4 boxes, 2 components) makes every operation several times
    slower on a CPU. The boxes' bounds are finite."""
    eps = 1e-9
    shape = torch.broadcast_shapes(p0.shape, p1.shape)[:-1]

    def slab(axis: int) -> tuple[torch.Tensor, torch.Tensor]:  # [Q, S] entry and exit
        o = p0[..., axis].expand(shape).reshape(1, -1)
        d = p1[..., axis].expand(shape).reshape(1, -1) - o
        inv = 1.0 / torch.where(d.abs() < eps, torch.full_like(d, eps), d)
        t1 = (boxes[:, axis].unsqueeze(1) - o) * inv
        t2 = (boxes[:, 2 + axis].unsqueeze(1) - o) * inv
        return torch.minimum(t1, t2), torch.maximum(t1, t2)

    near_x, far_x = slab(0)
    near_y, far_y = slab(1)
    t_near = torch.maximum(near_x, near_y)
    t_far = torch.minimum(far_x, far_y)
    # (t_near <= t_far) & (t_far >= 0) & (t_near <= 1) as one comparison, after the largest
    # over the boxes: for finite floats y - x >= 0 exactly when x <= y. A nan comes only from
    # a segment's own coordinates (a nan at either end, an infinite start), and then on every
    # box, where every comparison was False. Comparisons cost several times what arithmetic
    # does, and `any` over a leading dimension more still.
    margin = torch.minimum(torch.minimum(t_far - t_near, t_far), 1.0 - t_near)
    return (margin.amax(0) >= 0).view(shape)


def hides_sight_line(
    occluder: torch.Tensor,  # [..., N, 2] occluder centres relative to the sensor [m]
    line: torch.Tensor,  # [..., 1, 2] sight line from the sensor to the point [m]
    radius: torch.Tensor,  # [..., N] occluder radii [m]
) -> torch.Tensor:
    """Which occluders hide the point at the end of `line`, [..., N] bool: the occluder's
    projection on the line falls strictly between sensor and point, and the line passes within
    its radius of the occluder's centre (the model `own_detection` senses with; the distance
    squared is cross^2 / len2, compared without dividing)."""
    len2 = (line * line).sum(-1)
    dot = (occluder * line).sum(-1)
    cross = occluder[..., 0] * line[..., 1] - occluder[..., 1] * line[..., 0]
    return (dot > 0) & (dot < len2) & (cross * cross < radius * radius * len2)


def own_detection(
    pos: torch.Tensor,  # [B, N, 2]
    width: torch.Tensor,  # [B, N]
    alive: torch.Tensor,  # [B, N]
    num_agents: int,
    road: RoadMap,
    params: SensingParams,
) -> torch.Tensor:
    """Vehicles each agent's own sensors detect: in range, in line of sight; [B, A, N] bool."""
    a, n = num_agents, pos.shape[1]
    self_mask = torch.eye(a, n, dtype=torch.bool, device=pos.device)
    if params.perfect:
        return alive.unsqueeze(1).expand(-1, a, -1) & ~self_mask
    px, py = pos[..., 0], pos[..., 1]
    rx = px.unsqueeze(1) - px[:, :a].unsqueeze(2)  # [B, A, N] target minus observer
    ry = py.unsqueeze(1) - py[:, :a].unsqueeze(2)
    dist2 = rx * rx + ry * ry
    visible = (dist2 <= params.sensor_range**2) & alive.unsqueeze(1)
    if road.buildings is not None and road.buildings.numel() > 0:
        obs = pos[:, :a].unsqueeze(2).expand(-1, -1, n, -1)
        visible = visible & ~segment_hits_boxes(
            obs, pos.unsqueeze(1).expand_as(obs), road.buildings
        )
    if params.vehicle_occlusion:
        radius = params.occluder_radius_factor * width  # [B, N]
        near = _near_vehicles(dist2, alive, radius, params.sensor_range)
        if near is None:
            hidden = _occluded(rx, ry, dist2, radius.unsqueeze(1), alive.unsqueeze(1))
        else:  # the same test on the vehicles near enough to matter (`_near_vehicles`)
            take = functools.partial(torch.gather, dim=2, index=near)
            every = rx.shape  # [B, A, N]
            hidden_near = _occluded(
                take(rx),
                take(ry),
                take(dist2),
                take(radius.unsqueeze(1).expand(every)),
                take(alive.unsqueeze(1).expand(every)),
                near,
            )
            hidden = torch.zeros_like(visible).scatter_(2, near, hidden_near)
        visible = visible & ~hidden
    return visible & ~self_mask


def _occluded(
    rx: torch.Tensor,  # [B, A, M] offsets of M vehicles from each observer, x [m]
    ry: torch.Tensor,  # [B, A, M] and y [m]
    dist2: torch.Tensor,  # [B, A, M] their squared distances [m^2]
    radius: torch.Tensor,  # [B, A|1, M] their occlusion radii [m]
    alive: torch.Tensor,  # [B, A|1, M] bool
    index: torch.Tensor | None = None,  # [B, A, M] long, which vehicle each is (None: 0..M-1)
) -> torch.Tensor:
    """Which of the M vehicles another of them hides from the observer, [B, A, M] bool.

    Occluder k hides target j when its projection on the sight line falls strictly between
    observer and target and the line passes within its radius of it: [B, A, j, k]."""
    ox, oy = rx.unsqueeze(2), ry.unsqueeze(2)  # occluder offsets, [B, A, 1, k]
    tx, ty = rx.unsqueeze(3), ry.unsqueeze(3)  # target offsets, [B, A, j, 1]
    len2 = dist2.unsqueeze(3).clamp(min=1e-6)
    dot = ox * tx + oy * ty
    cross = ox * ty - oy * tx
    r = radius.unsqueeze(2)  # [B, A|1, 1, k]
    # perpendicular distance^2 = cross^2 / len2, compared without dividing
    blocks = (dot > 0) & (dot < len2) & (cross * cross < r * r * len2)
    blocks = blocks & alive.unsqueeze(2)
    if index is None:  # j never hides j
        blocks = blocks & ~torch.eye(rx.shape[-1], dtype=torch.bool, device=rx.device)
    else:
        blocks = blocks & (index.unsqueeze(3) != index.unsqueeze(2))
    return blocks.any(-1)


OCCLUSION_PRUNE_SHARE = 0.5
"""The occlusion test runs on the vehicles near each observer only when they are at most this
share of the scene (otherwise on all: the gathers would cost more than they save) [-]."""
OCCLUSION_MARGIN = 1.0
"""Slack of the distance within which a vehicle can hide or be seen, far above float
rounding [m]."""


def _near_vehicles(
    dist2: torch.Tensor, alive: torch.Tensor, radius: torch.Tensor, sensor_range: float
) -> torch.Tensor | None:
    """[B, A, K] indices of the vehicles each observer's occlusion test needs, the nearest
    first of each row being all that can matter, or None to test all N.

    A target is in range (|t| <= R). An occluder k that hides it projects strictly inside
    the sight line (dot < |t|^2, so its along-line offset is below |t|) and passes within its
    radius r_k of it, so |k|^2 < R^2 + r_k^2: a vehicle farther than R + max r (+ a margin)
    neither is seen nor hides, and dropping it changes no answer. The K kept per observer are
    the most any observer has near; the others of a row fill up with far vehicles, whose
    answers are not used. Eager only, and where it pays: on a crowded road (100 vehicles, B =
    512) the full test was 55% of the step; a compiled step keeps the fixed shapes."""
    if torch.compiler.is_compiling():
        return None
    n = dist2.shape[-1]
    reach = sensor_range + float(radius.max()) + OCCLUSION_MARGIN
    near = (dist2 <= reach * reach) & alive.unsqueeze(1)
    k = int(near.sum(-1).max())
    if k > OCCLUSION_PRUNE_SHARE * n:
        return None
    # stable: the near vehicles first, in index order, then the far ones
    order = torch.argsort((~near).to(torch.uint8), dim=-1, stable=True)
    return order[..., : max(k, 1)]


def radar_view(pos: torch.Tensor, alive: torch.Tensor, road: RoadMap) -> torch.Tensor:
    """Vehicles in the roadside radar's disc, [B, N] bool (none without a radar)."""
    if road.radar_position is None:
        return torch.zeros_like(alive)
    radar = torch.tensor(road.radar_position, dtype=pos.dtype, device=pos.device)
    return (((pos - radar) ** 2).sum(-1) <= road.radar_range**2) & alive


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
        seen = radar_view(pos, alive, road)  # [B, N]
        served = ((cav - radar) ** 2).sum(-1) <= params.comm_range**2  # [B, A]
        infra = seen.unsqueeze(1) & (served & cav_alive).unsqueeze(2)
    # Lowest priority first, so that each better source overwrites a worse one.
    for code, mask in ((SOURCE_INFRA, infra), (SOURCE_RELAY, relay), (SOURCE_V2V, v2v)):
        source = torch.where(mask, code, source)
    source = torch.where(own, SOURCE_OWN, source)
    source = torch.where(self_mask | ~alive.unsqueeze(1), SOURCE_NONE, source)
    known = source != SOURCE_NONE
    return Knowledge(known=known, source=source, own=own)

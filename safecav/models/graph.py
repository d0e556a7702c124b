"""One frame's graph per agent, built from what that agent knows (docs/design.md "Models").

Node layout, the same for every frame and agent (Nn = N_max + M_max):
  node 0                   the ego;
  nodes 1 .. N_max - 1     the other vehicle slots of obs["vehicles"] in slot order (the agent's
                           own slot, which is never known, is skipped); unknown vehicles are
                           masked, slots beyond the scene's N are padding;
  nodes N_max .. Nn - 1    map slot m of obs["map"] (lanes, then the junction node if any).

Edges: vehicles (ego included) closer than `neighbor_range`; a vehicle and the lane node of its
road and lane (inside the junction box too: its lane runs through it); a vehicle inside the
junction box and the junction node; every lane and the junction node; self loops on real nodes.
A masked node has zero features and no edge at all, so `obs` rows with known=False cannot reach
an encoder. With comm=False the observation only holds what the agent sensed, so the graph
does too.

Features (`node_feature_names`): positions, velocities and heading in the ego frame scaled to
O(1), speed, acceleration (ego and V2V-connected vehicles only), node type, shared intention
one-hot over K + 1 (the emergency stop too), signal state (lane nodes; the ego: its approach),
ego-lane / target-lane flags, and for the ego its lane change, stop-line distance, alive flag
and episode time. Absolute x, y, heading of obs are not used, so the graph is the same
wherever on the map a scene happens.

The agents must be vehicle slots 0..A-1 (as in safecav.make). An agent that has left the
scene keeps a real ego node (ego_alive = 0); the trainer should mask its losses.

models may import torch only (docs/design.md "Package layout"): the observation layout is
restated here and tests/models/test_models_graph.py checks it against safecav.sim.features.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from safecav.models.config import ModelConfig
from safecav.sim.features import EGO, EGO_FEATURES, MAP, MAP_FEATURES, VEH, VEHICLE_FEATURES

DIST_SCALE = 50.0
"""Positions and distances are divided by this [m] (the sensing range), so features are O(1)."""
SPEED_SCALE = 30.0
"""Speeds and relative velocities are divided by this [m/s]."""
ACCEL_SCALE = 5.0
"""Accelerations are divided by this [m/s^2]."""
AGE_SCALE = 1.0
"""Ages of knowledge (V2X channel) are divided by this [s]."""

NODE_TYPES = ("ego", "cav", "other", "lane", "junction")
"""One-hot node types, in column order."""
BASE_FEATURES = (
    "rel_x",
    "rel_y",
    "rel_vx",
    "rel_vy",
    "cos_rel_heading",
    "sin_rel_heading",
    "speed",
    "accel",
    "accel_known",
    "connected",
    "in_junction",
    "lane_change",
    "ego_alive",
    "age",
    *(f"type_{t}" for t in NODE_TYPES),
)
TAIL_FEATURES = (
    "signal_green",
    "signal_yellow",
    "signal_red",
    "is_ego_lane",
    "is_target_lane",
    "stop_line",
    "time",
)


def node_feature_names(num_actions: int) -> tuple[str, ...]:
    """Column names of the node features: base, intention one-hot over K + 1, tail."""
    intents = tuple(f"intention_{k}" for k in range(num_actions + 1))
    return BASE_FEATURES + intents + TAIL_FEATURES


def num_node_features(num_actions: int) -> int:
    """F, the node feature width for K = `num_actions`."""
    return len(node_feature_names(num_actions))


NODE = {name: i for i, name in enumerate(BASE_FEATURES)}
"""Column of each base feature (rel_x = 0, rel_y = 1 are what the FC encoder sorts by)."""


class Graph(NamedTuple):
    """A batch of graphs; leading dims `*` are [B, A] for one frame, [B, A, T] for a window."""

    x: torch.Tensor  # [*, Nn, F] node features, zero on masked nodes
    adj: torch.Tensor  # [*, Nn, Nn] D^-1/2 (A + I) D^-1/2, zero rows/columns on masked nodes
    mask: torch.Tensor  # [*, Nn] bool, real nodes


def drop_padding(graph: Graph) -> Graph:
    """`graph` without the node slots that are masked in every graph of the batch.

    A masked node has zero features, no edge and no weight in the readout, so an encoder whose
    parameters do not depend on the node count (the GCN-Transformer) gives the same output
    without it, and its dense [Nn, Nn] products cost much less: on `highway` 8 of the 19 slots
    are ever real (5 vehicles, 3 lanes). The ego slot 0 is always kept. The FC encoder reads
    fixed slots, so it must get the full graph.
    """
    mask = graph.mask
    keep = mask.reshape(-1, mask.shape[-1]).any(0)
    keep[0] = True
    if bool(keep.all()):
        return graph
    return select_nodes(graph, keep.nonzero().flatten())


def select_nodes(graph: Graph, index: torch.Tensor) -> Graph:
    """The node slots `index` [n] long of `graph`, in that order."""
    x, adj, mask = graph
    return Graph(
        x.index_select(-2, index),
        adj.index_select(-2, index).index_select(-1, index),
        mask.index_select(-1, index),
    )


def normalized_adjacency(edges: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """D^-1/2 (A + I) D^-1/2 of symmetric bool `edges` [*, Nn, Nn] over real nodes `mask` [*, Nn].

    Self loops are added on real nodes only, so a padded node has degree 0 and an all-zero row
    and column instead of a division by zero.
    """
    pair = mask.unsqueeze(-1) & mask.unsqueeze(-2)
    eye = torch.eye(edges.shape[-1], dtype=torch.bool, device=edges.device)
    a = ((edges | eye) & pair).to(torch.float32)
    deg = a.sum(-1)
    inv = torch.where(deg > 0, deg.clamp(min=1.0).rsqrt(), torch.zeros_like(deg))
    return inv.unsqueeze(-1) * a * inv.unsqueeze(-2)


class _Projections(NamedTuple):
    ego: torch.Tensor  # [F_e, F]
    ego_const: torch.Tensor  # [F]
    veh: torch.Tensor  # [F_v, F]
    veh_known: torch.Tensor  # [F], added once per known vehicle
    map: torch.Tensor  # [F_m, F]
    map_real: torch.Tensor  # [F], added once per real map node


_PROJ_CACHE: dict[tuple[int, str], _Projections] = {}


def _projections(num_actions: int, device: torch.device) -> _Projections:
    """Constant matrices that turn raw observation rows into node features with one matmul.

    Every node feature except the one-hots is a scaled raw column or a difference of two, and on
    zeroed (unknown) rows the one-hots reduce to sums too (type_other = known - connected,
    type_lane = real - is_junction), so each node group is `raw @ P + indicator * c`.
    """
    key = (num_actions, str(device))
    if key in _PROJ_CACHE:
        return _PROJ_CACHE[key]
    col = {name: i for i, name in enumerate(node_feature_names(num_actions))}
    f = len(col)
    pe, ce = torch.zeros(len(EGO_FEATURES), f), torch.zeros(f)
    pe[EGO["speed"], col["speed"]] = 1.0 / SPEED_SCALE
    pe[EGO["accel"], col["accel"]] = 1.0 / ACCEL_SCALE
    pe[EGO["in_junction"], col["in_junction"]] = 1.0
    pe[EGO["target_lane"], col["lane_change"]] = 1.0
    pe[EGO["lane"], col["lane_change"]] = -1.0
    pe[EGO["alive"], col["ego_alive"]] = 1.0
    pe[EGO["dist_to_stop_line"], col["stop_line"]] = 1.0 / DIST_SCALE
    pe[EGO["time"], col["time"]] = 1.0
    for name in ("cos_rel_heading", "accel_known", "connected", "type_ego"):
        ce[col[name]] = 1.0
    pv, cv = torch.zeros(len(VEHICLE_FEATURES), f), torch.zeros(f)
    for name in ("rel_x", "rel_y"):
        pv[VEH[name], col[name]] = 1.0 / DIST_SCALE
    for name in ("rel_vx", "rel_vy", "speed"):
        pv[VEH[name], col[name]] = 1.0 / SPEED_SCALE
    pv[VEH["accel"], col["accel"]] = 1.0 / ACCEL_SCALE
    pv[VEH["age"], col["age"]] = 1.0 / AGE_SCALE
    for name in ("cos_rel_heading", "sin_rel_heading", "accel_known", "connected", "in_junction"):
        pv[VEH[name], col[name]] = 1.0
    pv[VEH["target_lane"], col["lane_change"]] = 1.0
    pv[VEH["lane"], col["lane_change"]] = -1.0
    pv[VEH["connected"], col["type_cav"]] = 1.0
    pv[VEH["connected"], col["type_other"]] = -1.0
    cv[col["type_other"]] = 1.0
    pm, cm = torch.zeros(len(MAP_FEATURES), f), torch.zeros(f)
    for name in ("rel_x", "rel_y"):
        pm[MAP[name], col[name]] = 1.0 / DIST_SCALE
    for name in (
        "cos_rel_heading",
        "sin_rel_heading",
        "signal_green",
        "signal_yellow",
        "signal_red",
        "is_ego_lane",
        "is_target_lane",
    ):
        pm[MAP[name], col[name]] = 1.0
    pm[MAP["is_junction"], col["type_junction"]] = 1.0
    pm[MAP["is_junction"], col["type_lane"]] = -1.0
    cm[col["type_lane"]] = 1.0
    proj = _Projections(*(t.to(device) for t in (pe, ce, pv, cv, pm, cm)))
    _PROJ_CACHE[key] = proj
    return proj


def _pad(x: torch.Tensor, size: int, name: str, field: str, limit: int) -> torch.Tensor:
    """Zero-pad `x` along dim 2 to `size` slots; more than allowed is a configuration error."""
    have = x.shape[2]
    if have > size:
        raise ValueError(
            f"observation has {have + limit - size} {name}, more than {field}={limit}; "
            f"raise {field} in ModelConfig"
        )
    if have == size:
        return x
    shape = list(x.shape)
    shape[2] = size - have
    return torch.cat([x, x.new_zeros(shape)], dim=2)


def _others(x: torch.Tensor) -> torch.Tensor:
    """Drop each agent's own vehicle slot: [B, A, N, ...] -> [B, A, N - 1, ...]."""
    b, a, n = x.shape[:3]
    if a > n:
        raise ValueError(f"observation has {a} agents but only {n} vehicle slots")
    i = torch.arange(n - 1, device=x.device)
    idx = i.unsqueeze(0) + (i.unsqueeze(0) >= torch.arange(a, device=x.device).unsqueeze(1))
    idx = idx.view(1, a, n - 1, *([1] * (x.dim() - 3))).expand(b, a, n - 1, *x.shape[3:])
    return x.gather(2, idx)


def build_graph(obs: dict[str, torch.Tensor], cfg: ModelConfig) -> Graph:
    """The graph of every agent for one observation dict (batched [B, A]); see module doc.

    Returns Graph(x [B, A, Nn, F], adj [B, A, Nn, Nn], mask [B, A, Nn]), Nn = N_max + M_max.
    """
    ego = obs["ego"]
    b, a = ego.shape[:2]
    f32 = ego.dtype
    n_other, m_max, k = cfg.max_vehicles - 1, cfg.max_map_nodes, cfg.num_actions
    if obs["vehicles"].shape[2] < 1:
        raise ValueError("observation has no vehicle slots; the agents are vehicle slots 0..A-1")

    def others(key: str) -> torch.Tensor:
        return _pad(_others(obs[key]), n_other, "vehicles", "max_vehicles", cfg.max_vehicles)

    known, veh, intention = others("known"), others("vehicles"), others("intention")
    map_mask = _pad(obs["map_mask"], m_max, "map nodes", "max_map_nodes", m_max)
    maps = _pad(obs["map"], m_max, "map nodes", "max_map_nodes", m_max)
    # Unknown and padded rows must not leak: zero the raw rows before any use.
    veh = veh * known.unsqueeze(-1)
    maps = maps * map_mask.unsqueeze(-1)
    p = _projections(k, ego.device)
    kv, mv = known.to(f32), map_mask.to(f32)

    x_ego = ego @ p.ego + p.ego_const  # [B, A, F]
    signal = ego[..., EGO["signal"]]
    sig0 = len(BASE_FEATURES) + k + 1  # first tail column
    for level in range(3):  # green, yellow, red: three columns, not a loop over data
        x_ego[..., sig0 + level] = (signal == level).to(f32)
    x_veh = veh @ p.veh + kv.unsqueeze(-1) * p.veh_known  # [B, A, N_max - 1, F]
    classes = torch.arange(k + 1, device=ego.device)
    intent = (intention.unsqueeze(-1) == classes) & known.unsqueeze(-1)
    i0 = len(BASE_FEATURES)
    x_veh[..., i0 : i0 + k + 1] = intent.to(f32)
    x_map = maps @ p.map + mv.unsqueeze(-1) * p.map_real  # [B, A, M_max, F]
    x = torch.cat([x_ego.unsqueeze(2), x_veh, x_map], dim=2)
    mask = torch.cat([known.new_ones(b, a, 1), known, map_mask], dim=2)

    # Edges.
    pos = torch.cat([ego.new_zeros(b, a, 1, 2), veh[..., VEH["rel_x"] : VEH["rel_y"] + 1]], 2)
    gap = pos.unsqueeze(3) - pos.unsqueeze(2)
    vv = (gap * gap).sum(-1) < cfg.neighbor_range**2  # [B, A, N_max, N_max]
    v_road = torch.cat([ego[..., EGO["road"], None], veh[..., VEH["road"]]], dim=2)
    v_lane = torch.cat([ego[..., EGO["lane"], None], veh[..., VEH["lane"]]], dim=2)
    v_junc = torch.cat([ego[..., EGO["in_junction"], None], veh[..., VEH["in_junction"]]], 2)
    is_junction = maps[..., MAP["is_junction"]] > 0.5
    lane_node = map_mask & ~is_junction
    junction_node = map_mask & is_junction
    vm = (
        (v_road.unsqueeze(3) == maps[..., MAP["road"]].unsqueeze(2))
        & (v_lane.unsqueeze(3) == maps[..., MAP["lane"]].unsqueeze(2))
        & lane_node.unsqueeze(2)
    ) | ((v_junc > 0.5).unsqueeze(3) & junction_node.unsqueeze(2))  # [B, A, N_max, M_max]
    mm = lane_node.unsqueeze(3) & junction_node.unsqueeze(2)
    mm = mm | mm.transpose(2, 3)
    edges = torch.cat(
        [torch.cat([vv, vm], dim=3), torch.cat([vm.transpose(2, 3), mm], dim=3)], dim=2
    )
    return Graph(x * mask.unsqueeze(-1), normalized_adjacency(edges, mask), mask)

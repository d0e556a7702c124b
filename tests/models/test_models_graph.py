"""Graph building: layout, masks, edges, padding, comm."""

import pytest
import torch

import safecav
from safecav.models import ModelConfig, build_graph, node_feature_names
from safecav.models import graph as g
from safecav.sim import features as sim_obs


def observations(name, b=4, steps=3, seed=0, comm=True):
    """Observations after `steps` random available actions (seeded), and the env."""
    env = safecav.make(name, num_envs=b, seed=seed, comm=comm)
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        avail = info["available_actions"].float()
        act = torch.multinomial(avail.view(-1, avail.shape[-1]), 1, generator=gen)
        obs, *_, info = env.step(act.view(b, env.num_agents))
    return obs, env


def cfg_for(env, **kw):
    return ModelConfig(
        max_vehicles=kw.pop("max_vehicles", env.num_vehicles),
        max_map_nodes=kw.pop("max_map_nodes", 9),
        num_actions=env.num_actions,
        **kw,
    )


def test_observation_layout_matches_simulator():
    assert g.EGO_FEATURES == sim_obs.EGO_FEATURES
    assert g.VEHICLE_FEATURES == sim_obs.VEHICLE_FEATURES
    assert g.MAP_FEATURES == sim_obs.MAP_FEATURES
    assert sim_obs.NO_INTENTION == -1


@pytest.mark.parametrize("name", ["highway", "highway-hard", "intersection"])
@pytest.mark.parametrize("b", [1, 5])
def test_shapes_and_masks(name, b):
    obs, env = observations(name, b=b)
    cfg = cfg_for(env, max_vehicles=10)
    x, adj, mask = build_graph(obs, cfg)
    a, nn_, f = env.num_agents, cfg.num_nodes, len(node_feature_names(env.num_actions))
    assert x.shape == (b, a, nn_, f) and adj.shape == (b, a, nn_, nn_) and mask.shape == (b, a, nn_)
    assert torch.isfinite(x).all() and torch.isfinite(adj).all()
    assert mask[..., 0].all()  # the ego
    # vehicle nodes are exactly the known vehicles, map nodes the real map nodes
    assert torch.equal(mask[..., 1 : cfg.max_vehicles].sum(-1), obs["known"].sum(-1))
    assert torch.equal(mask[..., cfg.max_vehicles :].sum(-1), obs["map_mask"].sum(-1))
    # masked nodes: zero features, zero rows and columns
    assert (x[~mask] == 0).all()
    assert (adj.transpose(-1, -2)[~mask] == 0).all() and (adj[~mask] == 0).all()
    assert torch.allclose(adj, adj.transpose(-1, -2))
    # D^-1/2 (A + I) D^-1/2: rebuild from the binary pattern
    bin_ = (adj > 0).float()
    deg = bin_.sum(-1)
    inv = torch.where(deg > 0, deg.clamp(min=1).rsqrt(), torch.zeros_like(deg))
    assert torch.allclose(adj, inv.unsqueeze(-1) * bin_ * inv.unsqueeze(-2), atol=1e-6)
    assert (torch.diagonal(bin_, dim1=-2, dim2=-1) == mask.float()).all()
    # one node type per real node
    types = x[..., [node_feature_names(env.num_actions).index(f"type_{t}") for t in g.NODE_TYPES]]
    assert torch.equal(types.sum(-1), mask.float())


def test_features_are_order_one():
    obs, env = observations("intersection", b=8, steps=10)
    x, _, mask = build_graph(obs, cfg_for(env))
    assert x[mask].abs().max() < 10.0


def test_unknown_and_padded_rows_cannot_leak():
    obs, env = observations("intersection", b=6, steps=5)
    cfg = cfg_for(env, max_vehicles=10)
    obs = dict(obs)
    mm = obs["map_mask"].clone()
    mm[::2, :, -3:] = False  # hide some map nodes to have masked map rows too
    obs["map_mask"] = mm
    ref = build_graph(obs, cfg)
    assert (~obs["known"]).any() and (~mm).any()
    gen = torch.Generator().manual_seed(1)
    bad = dict(obs)
    noise = 100 * torch.randn(obs["vehicles"].shape, generator=gen)
    bad["vehicles"] = torch.where(obs["known"].unsqueeze(-1), obs["vehicles"], noise)
    rand_int = torch.randint(-1, env.num_actions, obs["intention"].shape, generator=gen)
    bad["intention"] = torch.where(obs["known"], obs["intention"], rand_int)
    map_noise = 100 * torch.randn(obs["map"].shape, generator=gen)
    bad["map"] = torch.where(mm.unsqueeze(-1), obs["map"], map_noise)
    out = build_graph(bad, cfg)
    for r, o in zip(ref, out, strict=True):
        assert torch.equal(r, o)


def test_edges():
    obs, env = observations("intersection", b=8, steps=20)
    cfg = cfg_for(env)
    x, adj, mask = build_graph(obs, cfg)
    nv = cfg.max_vehicles
    names = node_feature_names(env.num_actions)
    col = {n: i for i, n in enumerate(names)}
    pos = x[..., :nv, :2] * g.DIST_SCALE
    dist = (pos.unsqueeze(-2) - pos.unsqueeze(-3)).norm(dim=-1)
    vv = adj[..., :nv, :nv] > 0
    real = mask[..., :nv].unsqueeze(-1) & mask[..., :nv].unsqueeze(-2)
    assert torch.equal(vv, real & (dist < cfg.neighbor_range))
    # the ego is joined to the lane node of its road and lane
    maps = obs["map"]
    ego_lane = (maps[..., g.MAP["road"]] == obs["ego"][..., g.EGO["road"], None]) & (
        maps[..., g.MAP["lane"]] == obs["ego"][..., g.EGO["lane"], None]
    )
    ego_lane &= maps[..., g.MAP["is_junction"]] == 0
    m = maps.shape[2]
    assert torch.equal(
        adj[..., 0, nv : nv + m] > 0,
        ego_lane
        | (
            (obs["ego"][..., g.EGO["in_junction"], None] > 0)
            & (maps[..., g.MAP["is_junction"]] > 0)
        ),
    )
    # every lane node is joined to the junction node (the last map node at the intersection)
    junction = x[..., nv + m - 1, col["type_junction"]]
    assert (junction == 1).all()
    assert (adj[..., nv : nv + m - 1, nv + m - 1] > 0).all()
    # lane nodes are not joined to each other
    lanes = adj[..., nv : nv + m - 1, nv : nv + m - 1] > 0
    assert torch.equal(lanes, torch.eye(m - 1, dtype=torch.bool).expand_as(lanes))


def test_padding_and_too_many_vehicles():
    obs, env = observations("highway", b=3)
    small = build_graph(obs, cfg_for(env, max_map_nodes=3))
    big = build_graph(obs, cfg_for(env, max_vehicles=10, max_map_nodes=5))
    n = env.num_vehicles
    assert not big.mask[..., n:10].any() and not big.mask[..., -2:].any()
    assert torch.equal(small.x[..., :n, :], big.x[..., :n, :])
    assert torch.equal(small.x[..., n:, :], big.x[..., 10:13, :])
    with pytest.raises(ValueError, match="max_vehicles"):
        build_graph(obs, cfg_for(env, max_vehicles=4))
    with pytest.raises(ValueError, match="max_map_nodes"):
        build_graph(obs, cfg_for(env, max_map_nodes=2))


@pytest.mark.parametrize("name", ["intersection", "highway"])
def test_without_comm_the_graph_holds_no_more_vehicles(name):
    on, env_on = observations(name, b=8, steps=15, seed=3, comm=True)
    off, env_off = observations(name, b=8, steps=15, seed=3, comm=False)
    assert torch.equal(env_on.state.pos, env_off.state.pos)  # same states
    cfg = cfg_for(env_on)
    g_on, g_off = build_graph(on, cfg), build_graph(off, cfg)
    nv = cfg.max_vehicles
    assert (g_off.mask[..., :nv] <= g_on.mask[..., :nv]).all()
    if name == "intersection":  # buildings hide vehicles that V2X reveals
        assert g_off.mask[..., :nv].sum() < g_on.mask[..., :nv].sum()
    names = node_feature_names(env_on.num_actions)
    intents = [i for i, n in enumerate(names) if n.startswith("intention_")]
    assert (g_off.x[..., intents] == 0).all() and (g_on.x[..., intents] > 0).any()
    assert (g_off.x[..., 1:, names.index("accel_known")] == 0).all()

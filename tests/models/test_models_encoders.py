"""Encoders and heads: shapes, mask invariance, transfer across agent counts, gradients."""

import pytest
import torch
from torch import nn

import safecav
from safecav.config import ConfigError
from safecav.models import (
    GraphHistory,
    ModelConfig,
    PerAgent,
    build_graph,
    build_model,
    drop_padding,
    encoder_input,
)
from safecav.models.encoders import transformer_block

KINDS = ["gt", "fc"]


def rollout(name, b, steps=4, seed=0, comm=True):
    """The observations of `steps` keep-lane steps after a reset."""
    env = safecav.make(name, num_envs=b, seed=seed, comm=comm)
    obs, _ = env.reset()
    out = [obs]
    keep = torch.zeros(b, env.num_agents, dtype=torch.long)
    for _ in range(steps):
        obs, *_ = env.step(keep)
        out.append(obs)
    return out, env


def window(obs_list, cfg):
    h = GraphHistory(cfg)
    for o in obs_list:
        h.push(o)
    return h.window()


def small_cfg(kind, **kw):
    kw.setdefault("max_vehicles", 10)
    kw.setdefault("max_map_nodes", 9)
    return ModelConfig(kind=kind, num_frames=3, fc_frames=2, **kw)


def test_transformer_block_equals_torch_layer():
    torch.manual_seed(0)
    layer = nn.TransformerEncoderLayer(16, 4, 32, dropout=0.0, batch_first=True, norm_first=True)
    x = torch.randn(7, 5, 16)
    ref = layer(x)
    assert torch.allclose(transformer_block(layer, x), ref, atol=1e-5)
    assert torch.allclose(transformer_block(layer, x, last_only=True), ref[:, -1], atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    ("name", "b"), [("highway", 1), ("highway", 6), ("highway-hard", 3), ("intersection", 4)]
)
def test_shapes_on_real_observations(kind, name, b):
    torch.manual_seed(0)
    obs, env = rollout(name, b)
    cfg = small_cfg(kind)
    model = build_model(cfg)
    logits, value, cost = model(window(obs, cfg))
    a = env.num_agents
    assert logits.shape == (b, a, env.num_actions)
    assert value.shape == (b, a) and cost.shape == (b, a)
    for t in (logits, value, cost):
        assert torch.isfinite(t).all()


@pytest.mark.parametrize("kind", KINDS)
def test_one_model_runs_on_highway_and_highway_hard(kind):
    torch.manual_seed(0)
    cfg = small_cfg(kind, max_map_nodes=3)
    model = build_model(cfg)
    for name, a in (("highway", 3), ("highway-hard", 5)):
        obs, env = rollout(name, 2)
        assert env.num_agents == a
        logits, value, _ = model(window(obs, cfg))
        assert logits.shape == (2, a, env.num_actions) and torch.isfinite(value).all()


@pytest.mark.parametrize("kind", KINDS)
def test_padding_to_larger_maxima_changes_nothing(kind):
    torch.manual_seed(0)
    obs, _ = rollout("highway", 4)
    tight = small_cfg(kind, max_vehicles=5, max_map_nodes=3)
    loose = small_cfg(kind, max_vehicles=10, max_map_nodes=3)
    model = build_model(tight)
    out_tight = model(window(obs, tight))
    out_loose = model(window(obs, loose))
    for t, lo in zip(out_tight, out_loose, strict=True):
        assert torch.allclose(t, lo, atol=1e-5)


@pytest.mark.parametrize(("name", "fewer"), [("highway", True), ("intersection", True)])
def test_dropping_padding_slots_changes_no_gt_output(name, fewer):
    torch.manual_seed(0)
    obs, _ = rollout(name, 5)
    cfg = small_cfg("gt")
    w = window(obs, cfg)
    trimmed = drop_padding(w)
    kept = w.mask.flatten(0, -2).any(0)
    kept[0] = True
    assert trimmed.x.shape[-2] == int(kept.sum()) and trimmed.adj.shape[-1] == int(kept.sum())
    assert (trimmed.x.shape[-2] < w.x.shape[-2]) == fewer
    assert torch.equal(trimmed.x, w.x[..., kept, :]) and torch.equal(
        trimmed.mask, w.mask[..., kept]
    )
    assert torch.equal(trimmed.adj, w.adj[..., kept, :][..., kept])
    model = build_model(cfg)
    for full, short in zip(model(w), model(encoder_input(cfg, w)), strict=True):
        assert torch.allclose(full, short, atol=1e-6, rtol=1e-6)
    fc = small_cfg("fc")
    assert encoder_input(fc, w) is w  # FC reads fixed slots: it always gets all of them


def test_a_graph_without_padding_is_returned_as_is():
    obs, _ = rollout("highway", 2)
    cfg = small_cfg("gt", max_vehicles=5, max_map_nodes=3)
    w = window(obs, cfg)
    w = type(w)(w.x, w.adj, torch.ones_like(w.mask))
    assert drop_padding(w) is w


@pytest.mark.parametrize("kind", KINDS)
def test_unknown_rows_change_no_output(kind):
    torch.manual_seed(0)
    obs, env = rollout("intersection", 6, steps=3)
    cfg = small_cfg(kind)
    model = build_model(cfg)
    gen = torch.Generator().manual_seed(2)
    bad = []
    for o in obs:
        known = o["known"]
        assert (~known).any()
        p = dict(o)
        p["vehicles"] = torch.where(
            known.unsqueeze(-1), o["vehicles"], 50 * torch.randn(o["vehicles"].shape, generator=gen)
        )
        p["intention"] = torch.where(
            known, o["intention"], torch.randint(0, env.num_actions, known.shape, generator=gen)
        )
        bad.append(p)
    ref, out = model(window(obs, cfg)), model(window(bad, cfg))
    for r, o in zip(ref, out, strict=True):
        assert torch.equal(r, o)
    # and a known vehicle's features do matter (the test could fail)
    moved = [dict(o) for o in obs]
    v = moved[-1]["vehicles"].clone()
    v[..., 0] += 5.0 * moved[-1]["known"]
    moved[-1]["vehicles"] = v
    assert not torch.allclose(model(window(moved, cfg))[0], ref[0])


@pytest.mark.parametrize("kind", KINDS)
def test_cached_tokens_give_the_same_outputs(kind):
    torch.manual_seed(0)
    obs, _ = rollout("highway", 3)
    cfg = small_cfg(kind)
    model = build_model(cfg)
    w = window(obs, cfg)
    tokens = model.encoder.encode_frames(w)
    assert tokens.shape == (*w.mask.shape[:3], model.encoder.token_dim)
    for a, b in zip(model(w), model.from_tokens(tokens), strict=True):
        assert torch.allclose(a, b, atol=1e-6)


@pytest.mark.parametrize(("kind", "layers"), [("gt", 1), ("gt", 2), ("fc", 1)])
def test_gradients_reach_every_parameter(kind, layers):
    torch.manual_seed(0)
    obs, _ = rollout("intersection", 4, steps=3)
    cfg = small_cfg(kind, transformer_layers=layers)
    model = build_model(cfg)
    logits, value, cost = model(window(obs, cfg))
    (logits.square().sum() + value.sum() + cost.sum()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_per_agent_parameters():
    torch.manual_seed(0)
    obs, _ = rollout("highway", 3)
    cfg = small_cfg("gt", max_map_nodes=3)
    base = build_model(cfg)
    agents = PerAgent(base, 3)
    w = window(obs, cfg)
    for a, b in zip(agents(w), base(w), strict=True):  # identical initial parameters
        assert torch.allclose(a, b, atol=1e-5)
    with torch.no_grad():
        for p in agents.stacked:
            p.add_(0.1 * torch.randn_like(p))
    logits, value, _ = agents(w)
    # agent 1's outputs are those of a single model holding agent 1's parameters
    single = build_model(cfg)
    with torch.no_grad():
        for dst, p in zip(single.parameters(), agents.stacked, strict=True):
            dst.copy_(p[1])
    assert torch.allclose(single(w)[0][:, 1], logits[:, 1], atol=1e-5)
    value[:, 0].sum().backward()  # agent 0's loss reaches only agent 0's parameters
    grads = [p.grad for p in agents.stacked if p.grad is not None]
    assert grads and all((gr[1:] == 0).all() for gr in grads)
    assert any((gr[0] != 0).any() for gr in grads)
    # more agents than trained: the extra agents use the mean parameters
    hard, _ = rollout("highway-hard", 2)
    out = agents(window(hard, cfg))
    mean_model = agents.average_model(base)
    ref = mean_model(window(hard, cfg))
    assert torch.allclose(out[0][:, 3:], ref[0][:, 3:], atol=1e-5)
    # consensus with a doubly stochastic W drives the agents to their average
    before = agents.spread()
    w_mix = torch.tensor([[0.5, 0.25, 0.25], [0.25, 0.5, 0.25], [0.25, 0.25, 0.5]])
    means = [p.detach().mean(0).clone() for p in agents.stacked]
    for _ in range(12):  # the second eigenvalue of w_mix is 1/4
        agents.mix_(w_mix)
    assert agents.spread() < 1e-4 * max(before, 1e-12)
    for m, p in zip(means, agents.stacked, strict=True):
        assert torch.allclose(p[0], m, atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_per_agent_calls_agree_for_any_agent_dim(kind):
    """The trainer encodes rollouts [L, B, A, ...] with agent_dim=2; the result must be the
    per-agent encoding of the same frames laid out [B, A, ...] (agent_dim=1)."""
    torch.manual_seed(0)
    obs, _ = rollout("highway", 3, steps=3)
    cfg = small_cfg(kind, max_map_nodes=3)
    agents = PerAgent(build_model(cfg), 3)
    with torch.no_grad():
        for p in agents.stacked:
            p.add_(0.1 * torch.randn_like(p))  # the agents differ
    frames = [build_graph(o, cfg) for o in obs]
    stacked = type(frames[0])(*(torch.stack(parts) for parts in zip(*frames, strict=True)))
    together = agents.call("encoder.encode_frames", stacked, agent_dim=2)
    for i, frame in enumerate(frames):
        alone = agents.call("encoder.encode_frames", frame, agent_dim=1)
        assert torch.allclose(together[i], alone, atol=1e-6)


def test_config_validation_names_fields():
    with pytest.raises(ConfigError, match="kind.*'gt', 'fc'"):
        ModelConfig(kind="mlp").validate()
    with pytest.raises(ConfigError, match="gcn_layers"):
        ModelConfig(gcn_layers=1).validate()
    with pytest.raises(ConfigError, match="transformer_heads"):
        ModelConfig(embed_dim=30, transformer_heads=4).validate()
    with pytest.raises(ConfigError, match="fc_frames"):
        ModelConfig(num_frames=2, fc_frames=3).validate()
    with pytest.raises(ConfigError, match="max_vehicles"):
        ModelConfig(max_vehicles=0).validate()
    with pytest.raises(ConfigError, match="fc_hidden"):
        ModelConfig(fc_hidden=(64, 0)).validate()
    assert ModelConfig().validate() == ModelConfig()


def test_fc_refuses_a_graph_too_small_for_its_map_slots():
    obs, _ = rollout("highway", 2, steps=1)
    cfg = small_cfg("fc", max_map_nodes=3)
    g = build_graph(obs[-1], cfg)
    model = build_model(cfg)
    with pytest.raises(ValueError, match="max_map_nodes"):
        model.encoder.encode_frames(type(g)(g.x[..., :2, :], g.adj, g.mask[..., :2]))

"""CMAA2C pieces: consensus, gradient tracking, the dual variable, safe sampling, returns."""

import pytest
import torch

from safecav.algo.config import method_config
from safecav.algo.consensus import (
    GradientTracker,
    is_doubly_stochastic,
    metropolis_weights,
    uniform_weights,
)
from safecav.algo.dual import DualVariable
from safecav.algo.returns import n_step_returns
from safecav.algo.trainer import Trainer
from safecav.config import ConfigError


def test_weights_are_doubly_stochastic():
    assert is_doubly_stochastic(uniform_weights(5, 0.4))
    adj = torch.tensor([[0, 1, 0, 0], [1, 0, 1, 1], [0, 1, 0, 0], [0, 1, 0, 0]], dtype=torch.bool)
    w = metropolis_weights(adj)
    assert is_doubly_stochastic(w)
    assert w[0, 2] == 0 and w[0, 1] > 0
    with pytest.raises(ValueError):
        GradientTracker(torch.tensor([[0.9, 0.2], [0.1, 0.8]]), 3)


def test_consensus_without_gradients_converges_to_the_average():
    gen = torch.Generator().manual_seed(0)
    params = torch.randn(4, 20, generator=gen)
    mean = params.mean(0)
    tracker = GradientTracker(uniform_weights(4, 0.5), 20)
    for _ in range(60):
        params = tracker.mix(params)  # theta <- W theta: the consensus step without gradients
        assert torch.allclose(params.mean(0), mean, atol=1e-5)
    assert (params - mean).abs().max() < 1e-6


def test_gradient_tracking_keeps_mean_of_tracker_equal_to_mean_gradient():
    gen = torch.Generator().manual_seed(1)
    w = metropolis_weights(torch.ones(3, 3, dtype=torch.bool))
    tracker = GradientTracker(w, 7)
    for _ in range(10):
        g = torch.randn(3, 7, generator=gen)
        tracked = tracker.track(g)
        assert torch.allclose(tracked.mean(0), g.mean(0), atol=1e-5)


def test_dual_grows_while_violated_and_shrinks_to_zero_when_satisfied():
    dual = DualVariable(num_agents=2, zeta=10.0, step_size=0.1)
    for _ in range(5):
        lam = dual.update(torch.tensor([4.0, 4.0]))  # J^C below the lower bound
    assert (lam > 2.9).all()
    previous = lam.clone()
    lam = dual.update(torch.tensor([30.0, 30.0]))
    assert (lam < previous).all()
    for _ in range(20):
        lam = dual.update(torch.tensor([30.0, 30.0]))
    assert (lam == 0).all()
    mixed = DualVariable(2, 10.0, 0.1)
    lam = mixed.update(torch.tensor([0.0, 50.0]))
    assert lam[0] > 0 and lam[1] == 0


def test_n_step_returns_by_hand():
    r = torch.tensor([[[1.0]], [[2.0]], [[3.0]]])  # S=3, B=1, A=1
    none = torch.zeros(3, 1, dtype=torch.bool)
    v = torch.zeros(3, 1, 1)
    out = n_step_returns(r, none, none, v, torch.tensor([[10.0]]), 0.5)
    assert torch.allclose(
        out[:, 0, 0],
        torch.tensor([1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 10, 2 + 0.5 * 3 + 0.25 * 10, 3 + 5.0]),
    )
    term = torch.tensor([[False], [True], [False]])
    out = n_step_returns(r, term, none, v, torch.tensor([[10.0]]), 0.5)
    assert torch.allclose(out[:, 0, 0], torch.tensor([1 + 0.5 * 2, 2.0, 8.0]))
    v_last = torch.full((3, 1, 1), 4.0)
    out = n_step_returns(r, term, term, v_last, torch.tensor([[10.0]]), 0.5)
    assert out[1, 0, 0] == pytest.approx(2 + 0.5 * 4.0)


def test_method_presets_and_bad_config():
    assert method_config("fc-ca2c").encoder == "fc"
    assert method_config("gt-ca2c-noss").shield == "off"
    with pytest.raises(ConfigError, match="valid methods"):
        method_config("ppo")
    with pytest.raises(ConfigError, match="lr"):
        method_config("gt-ca2c", lrr=0.1)


def test_policy_never_leaves_the_safe_set():
    cfg = method_config("gt-ca2c", scenario="highway", num_envs=16, total_steps=16 * 16 * 3)
    trainer = Trainer(cfg)
    for _ in range(20):
        safe = trainer.info["safe_actions"]
        emergency = trainer.info["emergency"]
        action = trainer.act(safe, emergency, epsilon=0.5)
        chosen_safe = safe.gather(2, action.clamp(max=6).unsqueeze(-1)).squeeze(-1)
        assert (chosen_safe | (emergency & (action == trainer.env.emergency_stop))).all()
        obs, *_, info = trainer.env.step(action)
        trainer.info = info
        frame = trainer.graphs.push(obs, None)
        trainer.tokens.push({"tok": trainer._encode(frame)}, None)


def test_compiled_acting_forwards_match_the_eager_ones():
    """With the compiled env the trainer compiles its per-step forwards; they must give the
    eager tokens (to float rounding) and draw the eager actions from the same uniforms."""
    cfg = method_config("gt-ca2c", scenario="highway", num_envs=6, total_steps=6 * 16 * 2)
    trainer = Trainer(cfg)
    trainer.cycle()  # parameters moved off their initial values, frames from a rollout
    frame = trainer.graphs.newest()
    tokens = trainer.tokens.window()["tok"]
    safe = trainer.info["safe_actions"]
    u = torch.rand(tokens.shape[:2], generator=torch.Generator().manual_seed(0))
    eager_tokens = trainer._encode(frame)
    with torch.no_grad():
        eager_action, _ = trainer._draw(tokens, safe, 0.1, u)
    eager_graph = trainer._graph_of(trainer.obs)
    trainer.compile_acting()
    for a, b in zip(trainer._graph_of(trainer.obs), eager_graph, strict=True):
        assert a.shape == b.shape and torch.allclose(a.float(), b.float(), atol=1e-6)
    assert torch.allclose(trainer._encode(frame), eager_tokens, atol=1e-5)
    action, finite = trainer._draw_fn(tokens, safe, torch.tensor(0.1), u)
    assert bool(finite) and torch.equal(action, eager_action)
    drawn_safe = safe.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    assert bool((drawn_safe | ~safe.any(-1)).all())
    trainer.cycle()  # and it trains on them

"""CMAA2C as the issue states it: the constraint in metres, track-then-step, a sampler that
cannot leave the safe set, agents that left the scene masked, the test-seed protocol."""

import pytest
import torch

from safecav.algo.config import method_config, model_config
from safecav.algo.dual import DualVariable
from safecav.algo.returns import sample_in_support
from safecav.algo.trainer import Trainer
from safecav.config import ConfigError
from safecav.models import build_model
from safecav.protocol import TEST_SEED_BASE, VALIDATION_SEED_BASE
from safecav.sim.features import EGO


def _trainer(method="gt-ca2c", **kw):
    base = dict(scenario="highway", num_envs=8, total_steps=8 * 16 * 10, seed=3)
    base.update(kw)
    return Trainer(method_config(method, **base))


def _flat(trainer):
    return torch.cat([p.detach().reshape(p.shape[0], -1) for p in trainer.agents.stacked], 1)


# --- sampler --------------------------------------------------------------------------------
def test_sampler_at_a_rounding_edge_stays_in_the_safe_set():
    # cdf[-1] < 1 by rounding and u above it: the old rule `(u > cdf).sum().clamp(K-1)` picks
    # the last action, which is unsafe here.
    probs = torch.tensor([[0.5, 0.49999, 0.0]])
    safe = torch.tensor([[True, True, False]])
    u = torch.tensor([0.999995])
    old = (u.unsqueeze(-1) > probs.cumsum(-1)).sum(-1).clamp(max=2)
    assert int(old) == 2  # the failure the fix removes
    assert int(sample_in_support(probs, safe, u)) == 1
    # u at its largest float below 1 with the total exactly 1
    probs = torch.tensor([[0.0, 0.5, 0.5, 0.0]])
    safe = torch.tensor([[False, True, True, False]])
    assert int(sample_in_support(probs, safe, torch.tensor([1.0 - 2**-24]))) == 2


def test_sampler_never_leaves_the_support_and_keeps_the_distribution():
    gen = torch.Generator().manual_seed(0)
    rows, k = 20000, 7
    safe = torch.rand(rows, k, generator=gen) < 0.5
    safe[:, 0] |= ~safe.any(-1)
    probs = torch.rand(rows, k, generator=gen) * safe
    probs = (probs / probs.sum(-1, keepdim=True)) * (1 - 1e-7)  # totals a little below 1
    u = torch.rand(rows, generator=gen)
    u[:100] = 1.0 - 2**-24  # the edge
    a = sample_in_support(probs, safe, u)
    assert safe.gather(1, a.unsqueeze(1)).all()
    # one fixed row, many draws: frequencies follow probs
    p = torch.tensor([0.1, 0.0, 0.6, 0.3])
    draws = sample_in_support(
        p.expand(40000, 4),
        torch.tensor([True, False, True, True]).expand(40000, 4),
        torch.rand(40000, generator=gen),
    )
    freq = torch.bincount(draws, minlength=4).float() / 40000
    assert torch.allclose(freq, p, atol=0.01)


def test_trainer_samples_safe_actions_when_the_policy_rounds_badly(monkeypatch):
    """A masked distribution whose cdf ends below u with the last action unsafe: the Trainer's
    rollout stays valid (the env raises on an unsafe action), so there is no crash to replay
    on --resume."""
    import safecav.algo.trainer as mod

    real = mod.masked_distribution

    def rounding(logits, safe, epsilon):
        dist = real(logits, safe, epsilon)
        probs = dist.probs * (1 - 1e-3)  # every row's total well below 1
        return torch.distributions.Categorical(probs=probs, validate_args=False)

    trainer = _trainer()
    monkeypatch.setattr(mod, "masked_distribution", rounding)
    monkeypatch.setattr(
        torch, "rand", lambda *a, **kw: torch.full(a[0], 1.0 - 2**-24)
    )  # u at the edge for every draw
    safe, emergency = trainer.info["safe_actions"], trainer.info["emergency"]
    action = trainer.act(safe, emergency, epsilon=0.0)
    ok = safe.gather(2, action.clamp(max=6).unsqueeze(-1)).squeeze(-1)
    assert (ok | emergency).all()
    trainer.env.step(action)  # would raise ValueError on an unsafe action


# --- gradient tracking ------------------------------------------------------------------------
def test_first_update_moves_the_parameters_as_the_plain_consensus_step():
    trainer = _trainer(optimizer="sgd", lr=0.05)
    before = _flat(trainer)
    trainer.cycle()
    after = _flat(trainer)
    assert (after - before).abs().max() > 0
    w = trainer.tracker.weights
    g = trainer.tracker.last_grad
    # vartheta after the first cycle is g itself (vartheta_0 = 0, g_old = 0)
    assert torch.allclose(trainer.tracker.tracker, g)
    assert torch.allclose(after, w @ before - 0.05 * g, atol=1e-6)


def test_tracker_mean_equals_mean_of_latest_gradients_every_cycle():
    trainer = _trainer()
    for _ in range(3):
        trainer.cycle()
        t, g = trainer.tracker.tracker, trainer.tracker.last_grad
        assert torch.allclose(t.mean(0), g.mean(0), atol=1e-6)
        assert g.abs().max() > 0


# --- the constraint ---------------------------------------------------------------------------
def test_lambda_grows_with_an_unreachable_zeta_and_stays_zero_with_a_slack_one():
    hard = _trainer(zeta=1000.0)
    lams = [hard.cycle()["charts/lambda"] for _ in range(3)]
    assert lams[0] > 0 and lams[0] < lams[1] < lams[2]
    easy = _trainer(zeta=0.5)
    assert all(easy.cycle()["charts/lambda"] == 0.0 for _ in range(2))
    held = _trainer(zeta=1000.0, dual_update=False)
    m = held.cycle()
    assert m["charts/lambda"] == 0.0 and m["charts/constraint_violation"] > 900


def test_dual_settles_where_the_constraint_is_just_met():
    """Feedback J^C = 5 + 2 lambda [m] (a policy that keeps more distance as lambda grows):
    with zeta = 9 m, lambda settles at 2 and J^C at zeta."""
    dual = DualVariable(1, zeta=9.0, step_size=0.1)
    lam = torch.zeros(1)
    for _ in range(300):
        lam = dual.update(5.0 + 2.0 * lam)
    assert float(lam) == pytest.approx(2.0, abs=1e-3)


def test_mean_form_is_in_metres_and_paper_form_is_the_discounted_sum():
    mean = _trainer(constraint_form="mean").cycle()["charts/cost_return"]
    paper = _trainer(constraint_form="paper").cycle()["charts/cost_return"]
    assert paper == pytest.approx(mean / (1 - 0.9), rel=1e-5)  # same first rollout
    assert 1.0 < mean < 100.0  # a distance [m], capped at the env's cost_cap
    with pytest.raises(ConfigError, match="constraint_form"):
        method_config("gt-ca2c", constraint_form="sum")
    with pytest.raises(ConfigError, match="optimizer"):
        method_config("gt-ca2c", optimizer="rmsprop")


# --- agents that left the scene ---------------------------------------------------------------
def test_an_agent_that_left_gets_no_gradient_and_does_not_count_in_jc(monkeypatch):
    trainer = _trainer(optimizer="sgd", lr=0.01)
    env = trainer.env
    real_step = env.step

    def step(action):
        obs, *rest = real_step(action)
        obs["ego"][:, 0, EGO["alive"]] = 0.0  # agent 0 "has left" in every lane
        return (obs, *rest)

    trainer.obs["ego"][:, 0, EGO["alive"]] = 0.0
    monkeypatch.setattr(env, "step", step)
    trainer.cycle()
    g = trainer.tracker.last_grad
    assert g[0].abs().max() == 0.0
    assert g[1].abs().max() > 0 and g[2].abs().max() > 0


# --- protocol ---------------------------------------------------------------------------------
def test_training_seeds_and_test_seeds_are_disjoint():
    with pytest.raises(ConfigError, match="test seed"):
        method_config("gt-ca2c", seed=TEST_SEED_BASE)
    with pytest.raises(ConfigError, match="choose checkpoints"):  # validation seeds
        method_config("gt-ca2c", seed=VALIDATION_SEED_BASE)
    method_config("gt-ca2c", seed=VALIDATION_SEED_BASE - 1).validate()


def test_fc_and_gt_see_the_same_history_with_parameter_budgets_within_two():
    counts = {}
    for method in ("gt-ca2c", "fc-ca2c"):
        cfg = method_config(method)
        mcfg = model_config(cfg, 7, 3)
        if mcfg.kind == "fc":
            assert mcfg.fc_window == mcfg.num_frames == cfg.num_frames
        counts[method] = sum(p.numel() for p in build_model(mcfg).parameters())
    ratio = counts["fc-ca2c"] / counts["gt-ca2c"]
    assert 0.5 <= ratio <= 2.0, counts


def test_lambda_jc_and_violation_are_logged_per_cycle(tmp_path):
    import csv

    from safecav.experiments.train import train

    cfg = method_config(
        "gt-ca2c", scenario="highway", num_envs=4, total_steps=4 * 16 * 2, zeta=1000.0
    )  # every agent violates: the logged mean violation is zeta - mean J^C exactly
    train(cfg, tmp_path / "r", progress=False)
    with open(tmp_path / "r" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    for r in rows:
        jc, violation = float(r["charts/cost_return"]), float(r["charts/constraint_violation"])
        assert violation == pytest.approx(max(0.0, cfg.zeta - jc), abs=1e-3)
        assert float(r["charts/lambda"]) > 0.0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "r" / "tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"charts/lambda", "charts/cost_return", "charts/constraint_violation"} <= tags


def test_a_diverging_step_is_a_clear_error():
    trainer = _trainer(optimizer="sgd", lr=1e12)
    with pytest.raises(FloatingPointError, match="lr"):
        for _ in range(3):
            trainer.cycle()


def test_zeta_defaults_per_preset():
    from safecav.algo.config import ZETA_COLLISION, ZETA_DEFAULT

    assert method_config("gt-ca2c").zeta == method_config("fc-ca2c").zeta == ZETA_DEFAULT == 10.0
    assert method_config("gt-ca2c").constraint_form == "mean"
    noss = method_config("gt-ca2c-noss")
    assert noss.constraint_form == "collision" and noss.zeta == ZETA_COLLISION == 0.01
    assert (noss.gamma_c, noss.dual_lr) == (0.97, 1.0)
    assert method_config("gt-ca2c-noss", zeta=0.05).zeta == 0.05
    back = method_config("gt-ca2c-noss", constraint_form="mean", zeta=15.0, gamma_c=0.9)
    assert back.constraint_form == "mean" and back.zeta == 15.0  # the distance form stays


# --- the collision form (an upper bound on the discounted collision probability) ---------------
def test_upper_bound_dual_grows_while_jc_is_above_zeta_and_settles_where_it_is_met():
    dual = DualVariable(2, zeta=0.05, step_size=1.0, upper=True)
    for _ in range(5):
        lam = dual.update(torch.tensor([0.3, 0.01]))  # agent 0 above the bound, agent 1 below
    assert lam[0] == pytest.approx(5 * 0.25) and lam[1] == 0.0
    # feedback J^C = 0.3 - 0.1 lambda (a policy that collides less as lambda grows)
    dual = DualVariable(1, zeta=0.1, step_size=0.5, upper=True)
    lam = torch.zeros(1)
    for _ in range(300):
        lam = dual.update(0.3 - 0.1 * lam)
    assert float(lam) == pytest.approx(2.0, abs=1e-3)


def test_collision_cost_is_one_exactly_at_each_crashing_agents_collision_step():
    import safecav
    from safecav.sim.actions import FIRST_THROTTLE

    env = safecav.make("highway", num_envs=16, seed=5, shield="off")
    _, info = env.reset()
    a = env.num_agents
    full = torch.full((16, a), FIRST_THROTTLE + 2)  # THROTTLE_3: runs into the braking HAZV
    costs, collided = 0.0, 0
    for _ in range(300):
        _, _, _, term, trunc, info = env.step(full)
        cost = Trainer._collision_cost(info, 16, a)
        assert cost.shape == (16, a) and set(cost.unique().tolist()) <= {0.0, 1.0}
        hit = cost.sum(1) > 0
        ended = torch.zeros(16, dtype=torch.bool)
        if "final_index" in info:
            ended[info["final_index"]] = info["episode"]["collided"]
        assert torch.equal(hit, ended)  # the cost marks exactly the colliding episodes' last step
        costs += float(cost.sum())
        collided += int(ended.sum())
    assert collided > 0 and costs >= collided


def test_collision_form_lambda_grows_above_zeta_and_needs_a_probability():
    trainer = _trainer(
        method="gt-ca2c-noss", constraint_form="collision", zeta=1e-4, gamma_c=0.97, seed=5
    )
    seen = []
    for _ in range(25):
        m = trainer.cycle()
        seen.append((m["charts/cost_return"], m["charts/lambda"], m["charts/constraint_violation"]))
        if m["charts/cost_return"] > 1e-4:
            break
    jc, lam, violation = seen[-1]
    assert 1e-4 < jc <= 1.0  # a discounted probability, not a distance
    # The violation is the agents' mean of max(J^C_i - zeta, 0): at least the mean J^C less
    # zeta, equal when every agent's J^C is above zeta (an agent's bootstrapped J^C can be
    # below zeta, even below 0, where the others' are above).
    assert lam > 0 and violation >= jc - 1e-4 - 1e-9
    assert all(lam_ == 0.0 for jc_, lam_, _ in seen[:-1] if jc_ == 0.0)  # no collision, no push
    for bad in (0.0, 1.0, 10.0):
        with pytest.raises(ConfigError, match="zeta"):
            method_config("gt-ca2c-noss", constraint_form="collision", zeta=bad).validate()

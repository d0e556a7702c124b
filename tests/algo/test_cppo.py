"""gt-cppo's parts, each against a plain reference or the property it claims: GAE, value
normalisation, the normalised dual term, agent roles and the centralised critic, the PPO
update."""

import pytest
import torch

from safecav.algo.config import ConfigError, method_config, model_config
from safecav.algo.dual import lagrangian_advantage
from safecav.algo.hold import DecisionHold
from safecav.algo.returns import gae, n_step_returns
from safecav.algo.trainer import Trainer
from safecav.algo.value_norm import ValueNorm
from safecav.models import PerAgent, agent_outputs, agent_roles, build_model


def _episodes(s=12, b=5, a=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(s, b, a, generator=g)
    values = torch.randn(s, b, a, generator=g)
    boot = torch.randn(b, a, generator=g)
    dones = torch.rand(s, b, generator=g) < 0.2
    truncs = dones & (torch.rand(s, b, generator=g) < 0.5)
    return rewards, dones, truncs, values, boot


def _gae_by_hand(rewards, dones, truncs, values, boot, gamma, lam):
    """One scalar at a time, the textbook recursion."""
    s_len, b, a = rewards.shape
    adv = torch.zeros_like(rewards)
    for j in range(b):
        for i in range(a):
            running = 0.0
            for s in reversed(range(s_len)):
                if dones[s, j]:
                    following = values[s, j, i] if truncs[s, j] else 0.0
                    running = 0.0
                else:
                    following = values[s + 1, j, i] if s + 1 < s_len else boot[j, i]
                delta = rewards[s, j, i] + gamma * following - values[s, j, i]
                running = delta + gamma * lam * running
                adv[s, j, i] = running
    return adv


def test_gae_matches_the_scalar_recursion():
    data = _episodes()
    adv, ret = gae(*data, gamma=0.97, lam=0.9)
    assert torch.allclose(adv, _gae_by_hand(*data, 0.97, 0.9), atol=1e-5)
    assert torch.allclose(ret, adv + data[3])


def test_gae_limits_are_n_step_returns_and_td_errors():
    rewards, dones, truncs, values, boot = _episodes(seed=1)
    adv1, _ = gae(rewards, dones, truncs, values, boot, 0.9, 1.0)
    ret = n_step_returns(rewards, dones, truncs, values, boot, 0.9)
    assert torch.allclose(adv1, ret - values, atol=1e-5)
    adv0, _ = gae(rewards, dones, truncs, values, boot, 0.9, 0.0)
    one_step = _gae_by_hand(rewards, dones, truncs, values, boot, 0.9, 0.0)
    assert torch.allclose(adv0, one_step, atol=1e-6)


def test_value_norm_keeps_the_exact_statistics_of_everything_seen():
    g = torch.Generator().manual_seed(2)
    batches = [torch.randn(n, generator=g) * 30 + 7 for n in (5, 40, 1, 17)]
    norm = ValueNorm()
    for x in batches:
        norm.update(x)
    every = torch.cat(batches).double()
    assert float(norm.mean) == pytest.approx(float(every.mean()), rel=1e-9)
    assert float(norm.std) == pytest.approx(float(every.std(unbiased=False)), rel=1e-9)
    y = torch.randn(6, generator=g)
    assert torch.allclose(norm.denormalize(norm.normalize(y)), y, atol=1e-5)
    again = ValueNorm()
    again.load_state_dict(norm.state_dict())
    assert torch.equal(again.normalize(y), norm.normalize(y))


def test_the_normalised_dual_term_is_a_convex_combination_at_any_lambda():
    g = torch.Generator().manual_seed(3)
    reward_adv = torch.randn(8, 4, 3, generator=g) * 50
    cost_adv = torch.randn(8, 4, 3, generator=g) * 0.1
    valid = torch.ones(8, 4, 3, dtype=torch.bool)

    def standard(x):
        return (x - x.mean()) / (x.std() + 1e-8)

    zero = torch.zeros(3)
    free = lagrangian_advantage(reward_adv, cost_adv, zero, 10.0, valid, "normalised")
    assert torch.allclose(free, standard(reward_adv), atol=1e-5)
    huge = torch.full((3,), 1e6)
    bound = lagrangian_advantage(reward_adv, cost_adv, huge, -1.0, valid, "normalised")
    assert torch.allclose(bound, -standard(cost_adv), atol=1e-3)  # upper bound: less cost
    # the paper's form lets lambda w A^C swamp A^R at lambda of order 1
    paper = lagrangian_advantage(reward_adv, cost_adv * 1e4, torch.ones(3), 10.0, valid, "paper")
    assert torch.corrcoef(torch.stack([paper.flatten(), cost_adv.flatten()]))[0, 1] > 0.99


def test_roles_tell_agents_apart_and_only_the_critics_see_the_team():
    cfg = model_config(method_config("gt-cppo"), 7, 3)
    assert cfg.agent_ids == 3 and cfg.central_critic
    torch.manual_seed(0)
    agents = PerAgent(build_model(cfg), 3)
    tokens = torch.randn(2, 1, cfg.num_frames, cfg.embed_dim).expand(2, 3, -1, -1)
    logits, values, _ = agent_outputs(agents, tokens)
    # every agent the same network (consensus) and the same input: only the role differs
    assert not torch.allclose(logits[:, 0], logits[:, 1])
    other = tokens.clone()
    other[:, 2] = torch.randn(other[:, 2].shape)  # agent 2 sees something else
    logits2, values2, _ = agent_outputs(agents, other)
    assert torch.equal(logits2[:, 0], logits[:, 0])  # the actor is decentralised
    assert not torch.allclose(values2[:, 0], values[:, 0])  # the critic sees the team
    with pytest.raises(ValueError, match="agent_outputs"):
        agents.call("from_tokens", tokens)


def test_roles_beyond_the_trained_agents_are_the_mean_role():
    roles = agent_roles(3, 5, torch.zeros(()))
    assert torch.equal(roles[:3], torch.eye(3))
    assert torch.allclose(roles[3:], torch.full((2, 3), 1 / 3))


def test_bad_ppo_settings_name_the_field():
    for key, value in [
        ("update", "sac"),
        ("dual_scaling", "gentle"),
        ("ppo_epochs", 0),
        ("clip_ratio", 1.5),
        ("gae_lambda", -0.1),
        ("value_norm", "yes"),
        ("hold_release", "never"),
    ]:
        with pytest.raises(ConfigError, match=key):
            method_config("gt-cppo", **{key: value}).validate()
    with pytest.raises(ConfigError, match="minibatches"):
        method_config("gt-cppo", num_envs=4, minibatches=8).validate()
    method_config("gt-ca2c", num_envs=2).validate()  # the a2c update has no minibatches


def test_a_method_preset_takes_its_scenario_settings_and_explicit_settings_win():
    for method in ("gt-cppo", "fc-cppo"):
        assert method_config(method, scenario="intersection").hold_release == "safe-set"
        assert method_config(method, scenario="highway").hold_release == "unsafe"
        assert method_config(method).hold_release == "unsafe"  # TrainConfig's default: highway
        explicit = method_config(method, scenario="intersection", hold_release="unsafe")
        assert explicit.hold_release == "unsafe"
    assert method_config("gt-ca2c", scenario="intersection").hold == 1  # no settings of its own
    with pytest.raises(ConfigError, match="hold_release"):
        method_config("gt-cppo", scenario="intersection", hold_release="never").validate()


def _ppo(**kw):
    base = dict(scenario="highway", num_envs=8, rollout_steps=16, minibatches=2, threads=1)
    return method_config("gt-cppo", **{**base, **kw})


def _cycle_rollout(trainer):
    """Run one training cycle; the rollout its update was given."""
    seen = {}
    update = trainer._update

    def spy(rollout):
        seen["rollout"] = rollout
        return update(rollout)

    trainer._update = spy
    trainer.cycle()
    return seen["rollout"]


def test_a_ppo_update_raises_the_probability_of_its_better_actions():
    """The clipped surrogate ascends: on the batch it was computed from, the actions with a
    positive advantage become more likely and the others less (a policy-improvement step)."""
    trainer = Trainer(_ppo(lr=1e-3, ppo_epochs=4))
    before = [p.detach().clone() for p in trainer.agents.stacked]
    rollout = _cycle_rollout(trainer)
    after = [p.detach().clone() for p in trainer.agents.stacked]

    def log_probs(params):
        with torch.no_grad():
            for p, v in zip(trainer.agents.stacked, params, strict=True):
                p.copy_(v)
            trainer.reward_norm.__init__()  # the targets as the update saw them
            trainer.cost_norm.__init__()
            steps = torch.zeros_like(rollout.dones)
            steps[1:] = rollout.dones[:-1]
            from safecav.models import Graph, window_index

            index = window_index(steps, trainer.cfg.num_frames)
            frames = Graph(*(torch.stack(x) for x in zip(*rollout.frames, strict=True)))
            outputs = trainer._outputs(frames, index)
            _, logp = trainer._policy(outputs[0], rollout.safe, rollout.actions, rollout.epsilon)
            return logp, outputs

    old, outputs = log_probs(before)
    targets = trainer._targets(rollout, outputs)
    new, _ = log_probs(after)
    valid = targets["valid"] & (rollout.safe.sum(-1) > 1)  # a choice was made
    gain = (new - old)[valid]
    adv = targets["advantage"][valid]
    assert gain[adv > 0.5].mean() > 0 > gain[adv < -0.5].mean()


def test_ppo_runs_are_the_same_whatever_the_thread_count():
    one = Trainer(_ppo(threads=1, rollout_steps=8))
    m1 = one.cycle()
    two = Trainer(_ppo(threads=2, rollout_steps=8))
    m2 = two.cycle()
    for a, b in zip(one.agents.stacked, two.agents.stacked, strict=True):
        assert torch.equal(a, b)
    assert m1 == m2


def test_a_held_decision_lasts_its_steps_unless_it_turns_unsafe():
    hold = DecisionHold(3, num_envs=1, num_agents=2, device="cpu")
    safe = torch.ones(1, 2, 4, dtype=torch.bool)
    calm = torch.zeros(1, 2, dtype=torch.bool)
    chosen = []
    for step in range(6):
        fresh = torch.tensor([[step % 4, (step + 1) % 4]])
        if step == 4:
            safe = safe.clone()
            safe[0, 1, chosen[-1][1]] = False  # agent 1's held action is no longer safe
        action, decided = hold.apply(fresh, safe, calm)
        chosen.append(action[0].tolist())
        assert bool(safe[0, 1, action[0, 1]])
    # agent 0 decides at steps 0 and 3 and holds between; agent 1 also re-decides at step 4
    assert [c[0] for c in chosen] == [0, 0, 0, 3, 3, 3]
    assert [c[1] for c in chosen] == [1, 1, 1, 0, 1, 1]
    hold.restart(torch.tensor([True]))
    _, decided = hold.apply(torch.tensor([[2, 2]]), safe, calm)
    assert decided.all()  # a new episode decides at once


def test_a_held_decision_released_by_a_change_of_the_safe_set():
    # A car held braking before a junction: at step 2 its throttle becomes safe.
    for release, decides_at_2 in (("unsafe", False), ("safe-set", True)):
        hold = DecisionHold(4, num_envs=1, num_agents=1, device="cpu", release=release)
        calm = torch.zeros(1, 1, dtype=torch.bool)
        waiting = torch.tensor([[[True, True, False]]])  # brake, keep; throttle unsafe
        go = torch.ones(1, 1, 3, dtype=torch.bool)
        decided = []
        for safe in [waiting, waiting, go, go]:
            fresh = torch.tensor([[2 if bool(safe[0, 0, 2]) else 0]])
            action, d = hold.apply(fresh, safe, calm)
            decided.append(bool(d))
            assert bool(safe[0, 0, action[0, 0]])
        assert decided == [True, False, decides_at_2, False], release
        # The last step's safe set is kept across a checkpoint.
        again = DecisionHold(4, num_envs=1, num_agents=1, device="cpu", release=release)
        again.load_state_dict(hold.state_dict())
        assert ("safe" in hold.state_dict()) == (release == "safe-set")
        assert torch.equal(
            again.apply(fresh, waiting, calm)[1], hold.apply(fresh, waiting, calm)[1]
        )


def test_an_emergency_stop_is_never_held():
    hold = DecisionHold(4, num_envs=1, num_agents=1, device="cpu")
    none_safe = torch.zeros(1, 1, 3, dtype=torch.bool)
    stop = torch.tensor([[3]])  # action K
    action, decided = hold.apply(stop, none_safe, torch.ones(1, 1, dtype=torch.bool))
    assert action.item() == 3 and decided.item()
    safe = torch.ones(1, 1, 3, dtype=torch.bool)
    action, decided = hold.apply(torch.tensor([[1]]), safe, torch.zeros(1, 1, dtype=torch.bool))
    assert action.item() == 1 and decided.item()


def test_held_decisions_execute_only_verified_actions_and_only_decisions_are_learned():
    r = _cycle_rollout(Trainer(_ppo(hold=4, rollout_steps=24)))
    k = r.safe.shape[-1]
    executed = r.actions < k
    # every executed action was in the step's safe set (an emergency stop has an empty one)
    in_safe = r.safe.gather(-1, r.actions.clamp(max=k - 1).unsqueeze(-1)).squeeze(-1)
    assert bool((in_safe | ~executed).all())
    assert bool((~executed <= ~r.safe.any(-1)).all())
    share = float(r.decided[r.present].float().mean())
    assert 0.25 <= share < 0.6  # about one step in four decides (plus re-decisions)

"""The batched TorchRL env (`safecav.torchrl_env`): specs, step-by-step agreement with the
batched env it wraps, resets, seeding, and TorchRL's own masked sampling under the shield."""

from __future__ import annotations

import pytest
import torch

import safecav

pytest.importorskip("torchrl")
from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402
from torchrl.modules import MaskedCategorical, ProbabilisticActor  # noqa: E402

from safecav.envs.torchrl_env import GROUP  # noqa: E402


@pytest.mark.parametrize("shield", ["mask", "off"])
@pytest.mark.parametrize("comm", [True, False])
@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_check_env_specs_passes(name, comm, shield):
    env = safecav.torchrl_env(name, num_envs=3, seed=2, comm=comm, shield=shield, horizon=2.0)
    check_env_specs(env, seed=4)
    k1 = env.env.num_actions + 1
    assert env.full_action_spec[GROUP, "action"].n == k1
    assert env.batch_size == torch.Size([3])


def sample(mask: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    b, a, k1 = mask.shape
    return torch.multinomial(mask.reshape(b * a, k1).float(), 1, generator=gen).reshape(b, a)


def test_steps_agree_with_the_batched_env_across_episode_ends():
    """The TorchRL env against `safecav.make` with the same seed and actions: rewards, costs,
    dones, the final observation of a finished lane and the next episode's start after the
    reset that follows."""
    kw = dict(seed=7, shield="mask", horizon=1.5)
    trl = safecav.torchrl_env("highway", num_envs=4, **kw)
    native = safecav.make("highway", num_envs=4, **kw)
    gen = torch.Generator().manual_seed(3)
    td = trl.reset()
    obs, info = native.current()
    ends = 0
    for _ in range(40):
        assert torch.equal(td[GROUP, "observation"], trl._flatten(obs))
        assert torch.equal(td[GROUP, "action_mask"], native.action_mask(info))
        actions = sample(native.action_mask(info), gen)
        td[GROUP, "action"] = actions
        # TorchRL's own loop: the step, then the reset of the finished lanes
        stepped, td = trl.step_and_maybe_reset(td)
        obs, reward, cost, term, trunc, info = native.step(actions)
        nxt = stepped["next"]
        assert torch.equal(nxt[GROUP, "reward"].squeeze(-1), reward)
        assert torch.equal(nxt[GROUP, "cost"].squeeze(-1), cost)
        assert torch.equal(nxt["terminated"].squeeze(-1), term)
        assert torch.equal(nxt["truncated"].squeeze(-1), trunc)
        assert not nxt[GROUP, "substituted"].any()
        done = term | trunc
        expected = trl._flatten(obs).clone()
        if done.any():
            ends += int(done.sum())
            expected[info["final_index"]] = trl._flatten(info["final_obs"])
        assert torch.equal(nxt[GROUP, "observation"], expected)
    assert ends > 0  # the horizon ended episodes: the final observations were checked


def test_reset_of_a_running_lane_starts_its_next_episode():
    trl = safecav.torchrl_env("highway", num_envs=3, seed=1)
    trl.reset()
    episode = trl.env.state.episode.clone()
    td = trl.reset(TensorDict({"_reset": torch.tensor([[True], [False], [False]])}, [3]))
    assert trl.env.state.episode.tolist() == [int(episode[0]) + 1, *episode[1:].tolist()]
    assert not td["done"].any()


def test_set_seed_restarts_the_episode_sequence_of_that_seed():
    trl = safecav.torchrl_env("intersection", num_envs=2, seed=0)
    trl.set_seed(12)
    td = trl.reset()
    other = safecav.make("intersection", num_envs=2, seed=12)
    obs, _ = other.current()
    assert torch.equal(td[GROUP, "observation"], trl._flatten(obs))
    layout = trl.observation_layout
    assert max(s.stop for s in layout.values()) == td[GROUP, "observation"].shape[-1]


@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_torchrl_masked_sampling_under_the_shield_never_needs_a_substitution(name):
    """TorchRL's MaskedCategorical on the env's action_mask, shield on: the mask is never
    empty (the distribution is always valid) and every sampled action is carried out."""
    torch.manual_seed(0)
    env = safecav.torchrl_env(name, num_envs=8, seed=3, shield="mask", horizon=3.0)
    width = env.full_observation_spec[GROUP, "observation"].shape[-1]
    k1 = env.env.num_actions + 1
    net = TensorDictModule(
        torch.nn.Linear(width, k1), in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "logits")]
    )
    policy = ProbabilisticActor(
        net,
        in_keys={"logits": (GROUP, "logits"), "mask": (GROUP, "action_mask")},
        out_keys=[(GROUP, "action")],
        distribution_class=MaskedCategorical,
        return_log_prob=False,
    )
    with torch.no_grad():
        td = env.rollout(40, policy=policy, break_when_any_done=False)
    mask = td[GROUP, "action_mask"]
    assert mask.any(-1).all()
    taken = mask.gather(-1, td[GROUP, "action"].unsqueeze(-1))
    assert taken.all()
    assert not td["next", GROUP, "substituted"].any()

"""`BatchedEnv.action_mask`: the Discrete(K+1) mask that third-party learners sample from."""

from __future__ import annotations

import pytest
import torch

import safecav


def sample(mask: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """One action per (lane, agent), uniform among the mask's: [B, A, K+1] -> [B, A]."""
    b, a, k1 = mask.shape
    return torch.multinomial(mask.reshape(b * a, k1).float(), 1, generator=gen).reshape(b, a)


@pytest.mark.parametrize("shield", ["mask", "off"])
@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_the_mask_is_never_empty_and_allows_the_stop_only_as_the_fallback(name, shield):
    env = safecav.make(name, num_envs=64, seed=5, shield=shield)
    k = env.num_actions
    _, info = env.reset(seed=5)
    gen = torch.Generator().manual_seed(0)
    stop_only = 0
    for _ in range(12):
        mask = env.action_mask(info)
        allowed = info["available_actions"] & info["safe_actions"]
        assert mask.shape == (64, env.num_agents, k + 1) and mask.dtype == torch.bool
        assert mask.any(-1).all()
        assert torch.equal(mask[..., :k], allowed)
        assert torch.equal(mask[..., k], ~allowed.any(-1))
        assert torch.equal(env.action_mask(), mask)  # the current decision by default
        stop_only += int(mask[..., k].sum())
        actions = sample(mask, gen)
        _, _, _, _, _, info = env.step(actions)
        assert not info["substituted"].any()  # everything in the mask is carried out as is
        assert torch.equal(info["executed_actions"], actions)
    if shield == "off":
        assert stop_only == 0  # without a shield some policy action is always available
    elif name.startswith("intersection"):
        # Here the shield leaves some agents no safe action at the start (45 of 192 at B = 64,
        # seed 5): the case the stop bit exists for.
        assert stop_only > 0

"""The aggressive reference policy: safe actions only, biased to lane changes and throttle."""

from __future__ import annotations

import pytest
import torch

import safecav
from safecav.policies.reference import aggressive_policy
from safecav.sim.actions import BRAKE, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT


def test_aggressive_policy_changes_lanes_whenever_it_may_and_else_speeds_up():
    env = safecav.make("highway", num_envs=32, seed=4, shield="mask")
    obs, info = env.reset()
    policy = aggressive_policy(env, 3)
    top = env.num_actions - 1
    lane_changes = torch.tensor([CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT])
    changed = 0
    for _ in range(40):
        act = policy(obs, info)
        safe = info["safe_actions"]
        some = safe.any(-1)
        assert bool((act[~some] == env.emergency_stop).all())
        picked = safe.gather(-1, act.clamp(max=top).unsqueeze(-1)).squeeze(-1)
        assert bool(picked[some].all())  # only safe actions
        may_change = safe[..., lane_changes].any(-1)
        assert bool(torch.isin(act[may_change], lane_changes).all())
        speed_up = some & ~may_change & safe[..., top]
        assert bool((act[speed_up] == top).all())
        brake_only = safe[..., BRAKE] & (safe.sum(-1) == 1)
        assert bool(((act == BRAKE) <= brake_only).all())  # brakes only when nothing else is safe
        changed += int(may_change.sum())
        obs, _, _, _, _, info = env.step(act)
    assert changed > 0


def test_aggressive_policy_is_reproducible_and_checks_its_seed():
    env = safecav.make("highway", num_envs=8, seed=1, shield="mask")
    obs, info = env.reset()
    assert torch.equal(aggressive_policy(env, 5)(obs, info), aggressive_policy(env, 5)(obs, info))
    with pytest.raises(ValueError, match="seed"):
        aggressive_policy(env, 1.5)

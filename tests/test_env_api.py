"""The batched env's API contract and its errors."""

import pytest
import torch

import safecav
from safecav.config import ConfigError
from safecav.sim.actions import CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT


def test_unknown_scenario_lists_valid_names():
    with pytest.raises(ConfigError) as err:
        safecav.make("highwya")
    for name in safecav.SCENARIO_NAMES:
        assert name in str(err.value)


def test_unknown_override_lists_valid_keys():
    with pytest.raises(ConfigError) as err:
        safecav.make("highway", horizn=10.0)
    assert "horizon" in str(err.value) and "horizn" in str(err.value)


def test_bad_override_value_names_field():
    with pytest.raises(ConfigError, match="num_lanes"):
        safecav.make("highway", num_lanes=1)
    with pytest.raises(ConfigError, match="k"):
        safecav.make("highway", k=2.5)


def test_overrides_apply():
    env = safecav.make("highway", k=5, horizon=5.0, num_envs=2)
    assert env.num_actions == 9 and env.action_names[-1] == "THROTTLE_5"
    assert env.config.horizon_steps == 50


def test_action_checks():
    env = safecav.make("highway", num_envs=2)
    _, info = env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="integer"):
        env.step(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="0..6"):
        env.step(torch.full((2, 3), 9, dtype=torch.long))


def test_impossible_lane_change_is_unavailable_and_refused():
    env = safecav.make("highway", num_envs=32, seed=1)
    _, info = env.reset()
    avail = info["available_actions"]
    lane = env.state.lane[:, :3]
    assert torch.equal(avail[..., CHANGE_LANE_RIGHT], lane > 0)
    assert torch.equal(avail[..., CHANGE_LANE_LEFT], lane < 2)
    b, a = (lane == 0).nonzero()[0].tolist()
    actions = torch.zeros(32, 3, dtype=torch.long)
    actions[b, a] = CHANGE_LANE_RIGHT
    with pytest.raises(ValueError, match="unavailable"):
        env.step(actions)


def test_reward_is_team_mean_speed_and_cost_is_a_distance():
    env = safecav.make("highway-normal", num_envs=4, seed=0)
    env.reset()
    _, reward, cost, _, _, _ = env.step(torch.zeros(4, 3, dtype=torch.long))
    mean_speed = env.state.speed[:, :3].mean(1, keepdim=True).expand(4, 3)
    assert torch.allclose(reward, mean_speed)
    d = torch.cdist(env.state.pos[:, :3], env.state.pos)
    d = d + torch.eye(3, env.num_vehicles).unsqueeze(0) * 1e9
    assert (cost <= d.amin(-1) + 1e-4).all()


def test_unseeded_reset_moves_on_seeded_reset_replays():
    env = safecav.make("highway", num_envs=2, seed=3)
    env.reset()
    first = env.state.pos.clone()
    env.reset()
    assert not torch.allclose(env.state.pos, first)
    env.reset(seed=3)
    assert torch.equal(env.state.pos, first)


def test_memory_of_state_is_small():
    env = safecav.make("highway-hard", num_envs=256)
    assert env.state.nbytes() < 200e6 * 256 / 4096

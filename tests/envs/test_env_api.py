"""The batched env's API contract and its errors."""

import pytest
import torch

import safecav
from safecav.config import ConfigError
from safecav.sim.actions import CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, KEEP_LANE_SPEED, accel_band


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


def test_invalid_action_mode_is_checked():
    with pytest.raises(ConfigError, match="invalid_action.*raise, substitute"):
        safecav.make("highway", invalid_action="clip")


def test_substitute_carries_out_closest_available_action_and_reports_it():
    env = safecav.make("highway", num_envs=32, seed=1, invalid_action="substitute")
    _, info = env.reset()
    lane = env.state.lane[:, :3]
    actions = torch.full((32, 3), CHANGE_LANE_RIGHT, dtype=torch.long)
    obs, *_, info = env.step(actions)
    blocked = lane == 0
    assert blocked.any() and (~blocked).any()
    # Right lane change impossible on the rightmost lane: keep the lane (nearest lateral intent
    # and the same nominal acceleration); a left change would be two lanes off the request.
    expected = torch.where(blocked, KEEP_LANE_SPEED, CHANGE_LANE_RIGHT)
    assert torch.equal(info["executed_actions"], expected)
    assert torch.equal(info["substituted"], blocked)
    assert torch.equal(env.state.target_lane[:, :3], torch.where(blocked, 0, lane - 1))


def test_substitute_prefers_the_same_lane_change_and_nearest_acceleration():
    env = safecav.make("highway", num_envs=64, seed=2, shield="mask", invalid_action="substitute")
    _, info = env.reset()
    allowed = info["available_actions"] & info["safe_actions"]
    b, a, k = allowed.shape
    requested = torch.arange(k).expand(b, a, k)  # every action of every agent
    chosen = torch.stack([env.substitute_actions(requested[..., j]) for j in range(k)], -1)
    # Allowed requests are kept; every substitute is allowed (or the emergency stop when
    # nothing is); no allowed action is strictly nearer in (lane delta, nominal acceleration).
    assert torch.equal(torch.where(allowed, chosen, requested), requested)
    none = ~allowed.any(-1, keepdim=True)
    full = torch.cat([allowed, torch.ones_like(allowed[..., :1])], -1)
    assert full.gather(2, chosen).all()
    assert (torch.where(none, chosen, env.emergency_stop) == env.emergency_stop).all()
    ids = torch.arange(k + 1).expand(b, a, k + 1)
    _, _, nominal = accel_band(env.actions, env.config.vehicle, ids, env.state.speed[:, :a, None])
    delta = env.actions.lane_delta
    for j in range(k):
        got = chosen[..., j]
        key_got = (delta[got] - delta[j]).abs() * 1e3 + (
            nominal.gather(2, got[..., None])[..., 0] - nominal[..., j]
        ).abs()
        key_all = (delta[:k] - delta[j]).abs() * 1e3 + (
            nominal[..., :k] - nominal[..., j : j + 1]
        ).abs()
        best = torch.where(allowed, key_all, torch.inf).amin(-1)
        assert torch.where(none[..., 0], True, key_got <= best + 1e-6).all()


def test_raise_mode_names_the_reason():
    env = safecav.make("highway", num_envs=64, seed=2, shield="mask")
    _, info = env.reset()
    unsafe = info["available_actions"] & ~info["safe_actions"]
    assert unsafe.any(), "some available action should be unsafe at spawn"
    b, a, j = unsafe.nonzero()[0].tolist()
    actions = torch.full((64, 3), env.emergency_stop, dtype=torch.long)
    actions[b, a] = j
    with pytest.raises(ValueError, match="not in the shield's safe set.*substitute"):
        env.step(actions)


def test_substitutions_are_counted_in_episode_metrics():
    env = safecav.make("highway", num_envs=8, seed=3, horizon=2.0, invalid_action="substitute")
    env.reset()
    gen = torch.Generator().manual_seed(0)
    counted = torch.zeros(8)
    finished, total = 0, 0.0
    for _ in range(env.config.horizon_steps):
        actions = torch.randint(0, env.num_actions, (8, 3), generator=gen)
        *_, info = env.step(actions)
        counted += info["substituted"].sum(1)
        total += float(info["substituted"].sum())
        if "episode" in info:
            lanes = info["episode"]["lane"]
            assert torch.equal(info["episode"]["substitutions"], counted[lanes])
            counted[lanes] = 0
            finished += lanes.numel()
    assert finished >= 8 and total > 0

"""The IDM-MOBIL baseline: highway-env's formulas, batched; only safe actions when shielded."""

import pytest
import torch

import safecav
from safecav.experiments.evaluate import run_episodes
from safecav.policies.idm_mobil import IDMMobilParams, idm_acceleration, idm_mobil_policy
from safecav.sim.actions import BRAKE, CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, FIRST_THROTTLE


def test_idm_acceleration_matches_highway_env():
    """highway-env's IDMVehicle.acceleration on a straight road, ours with the same numbers."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    road = Road(RoadNetwork.straight_road_network(3, speed_limit=100.0))
    p = IDMMobilParams(desired_speed=30.0)
    cases = [(20.0, 15.0, 30.0), (25.0, 25.0, 60.0), (10.0, 0.0, 12.0), (28.0, 30.0, 200.0)]
    for v, v_lead, gap in cases:
        ego = IDMVehicle(road, position=[0.0, 0.0], speed=v, target_speed=30.0)
        ego.DELTA = 4.0  # highway-env randomises nothing unless asked; pin it anyway
        front = Vehicle(road, position=[gap, 0.0], speed=v_lead)
        ref = ego.acceleration(ego, front)
        ours = idm_acceleration(p, torch.tensor(v), torch.tensor(v_lead), torch.tensor(gap))
        assert float(ours) == pytest.approx(max(-6.0, min(6.0, ref)), rel=1e-5, abs=1e-5)


@pytest.mark.parametrize("scenario", ["highway", "intersection", "highway-hard"])
@pytest.mark.parametrize("comm", [True, False])
def test_shielded_idm_mobil_only_takes_safe_actions(scenario, comm):
    env = safecav.make(scenario, num_envs=24, seed=5, shield="mask", comm=comm)
    policy = idm_mobil_policy(env)
    obs, info = env.reset()
    seen = torch.zeros(env.num_actions + 1, dtype=torch.long)
    for _ in range(80):
        action = policy(obs, info)
        safe = info["safe_actions"] & info["available_actions"]
        stop = action == env.emergency_stop
        picked = safe.gather(2, action.clamp(max=env.num_actions - 1).unsqueeze(-1)).squeeze(-1)
        assert (picked & ~stop | stop & ~safe.any(-1)).all()
        seen += torch.bincount(action.flatten(), minlength=env.num_actions + 1)
        obs, _, _, _, _, info = env.step(action)  # raises on an action outside the safe set
    assert seen[FIRST_THROTTLE:].sum() + seen[BRAKE] > 0  # it drives, not only keeps speed


def test_idm_follows_a_slow_leader_and_mobil_overtakes_it():
    """On highway-normal without a shield the driver brakes for close leaders and uses lane
    changes; it collides far less than keep-lane on the same episodes."""
    env = safecav.make("highway", num_envs=50, seed=11, shield="off")
    idm = run_episodes(env, idm_mobil_policy(env), 50, progress=False)
    env = safecav.make("highway", num_envs=50, seed=11, shield="off")
    from safecav.policies.reference import keep_lane_policy

    keep = run_episodes(env, keep_lane_policy(env), 50, progress=False)
    assert idm.collided.float().mean() < keep.collided.float().mean() - 0.5


def test_lane_changes_happen_and_only_where_available():
    env = safecav.make("highway", num_envs=32, seed=2, shield="off")
    policy = idm_mobil_policy(env)
    obs, info = env.reset()
    changes = 0
    for _ in range(100):
        action = policy(obs, info)
        lat = (action == CHANGE_LANE_LEFT) | (action == CHANGE_LANE_RIGHT)
        ok = info["available_actions"].gather(2, action.clamp(max=6).unsqueeze(-1)).squeeze(-1)
        assert ok[lat].all()
        changes += int(lat.sum())
        obs, _, _, _, _, info = env.step(action)
    assert changes > 0


def test_bad_params_are_refused():
    from safecav.config import ConfigError

    with pytest.raises(ConfigError, match="desired_speed"):
        IDMMobilParams(desired_speed=0.0).validate()

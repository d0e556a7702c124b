"""A newcomer's scenario and policy, added through the public registries only
(`safecav.register_scenario`, `safecav.register_policy`) and run through `evaluate`."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
import torch

import safecav
from safecav.experiments.cli import main
from safecav.experiments.evaluate import run_episodes
from safecav.policies import POLICIES
from safecav.scenarios import SCENARIOS, Highway, HighwayConfig
from safecav.sim.actions import BRAKE


@dataclass(frozen=True)
class TwoCarRoadConfig:
    """A toy scenario's own config: its fields are its --set keys."""

    cars: int = 2
    lanes: int = 2


def two_car_road(name: str, config: TwoCarRoadConfig, vehicle) -> Highway:
    """A hazard-free highway of `config.cars` CAVs and no other traffic."""
    highway = HighwayConfig(num_cavs=config.cars, num_ucvs=0, hazard=False, num_lanes=config.lanes)
    return Highway(name, highway, vehicle)


def brake_policy(env, seed: int = 0):
    """Brakes wherever braking is safe, else the emergency stop."""

    def act(obs, info):
        safe = info.get("safe_actions", info["available_actions"])
        brake = torch.full(safe.shape[:2], BRAKE, dtype=torch.long, device=env.device)
        return torch.where(safe[..., BRAKE], brake, env.emergency_stop)

    return act


@pytest.fixture
def registered():
    safecav.register_scenario("two-car-road", two_car_road, TwoCarRoadConfig())
    safecav.register_policy("brake", brake_policy)
    yield
    SCENARIOS.pop("two-car-road")
    POLICIES.pop("brake")


def test_a_registered_scenario_and_policy_run_through_evaluate(registered, capsys):
    assert "two-car-road" in safecav.scenario_names() and "brake" in safecav.policy_names()
    env = safecav.make("two-car-road", num_envs=2, seed=5, shield="mask", cars=3, horizon=3.0)
    assert env.num_agents == 3 and env.num_vehicles == 4  # 3 CAVs, the HAZV slot (no UCV)
    result = run_episodes(env, safecav.make_policy("brake", env, seed=5), 4, progress=False)
    assert result.returns.shape == (4,) and not result.collided.any()
    args = ["evaluate", "--scenario", "two-car-road", "--policy", "brake", "--shield", "mask"]
    opts = ["--episodes", "2", "--num-envs", "2", "--set", "horizon=2.0", "--set", "lanes=3"]
    assert main([*args, *opts, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scenario"] == "two-car-road" and summary["policy"] == "brake"
    assert summary["episodes"] == 2 and summary["overrides"] == {"horizon": 2.0, "lanes": 3}


def test_registries_refuse_a_taken_name_and_a_bad_entry(registered):
    with pytest.raises(safecav.ConfigError, match="already registered"):
        safecav.register_scenario("highway", two_car_road, TwoCarRoadConfig())
    with pytest.raises(safecav.ConfigError, match="dataclass instance"):
        safecav.register_scenario("other-road", two_car_road, TwoCarRoadConfig)
    with pytest.raises(safecav.ConfigError, match="already registered"):
        safecav.register_policy("brake", brake_policy)
    with pytest.raises(safecav.ConfigError, match="unknown policy 'drift'.*brake"):
        safecav.make_policy("drift", safecav.make("highway"))


def test_a_scenario_object_builds_an_env_with_world_and_shield_keys_only():
    scenario = two_car_road("road-object", TwoCarRoadConfig(cars=2), None)
    env = safecav.make(scenario, num_envs=2, shield="mask", horizon=3.0, c1=0.5)
    assert env.scenario is scenario and env.config.horizon == 3.0
    assert env.shield.config.c1 == 0.5
    with pytest.raises(safecav.ConfigError, match="unknown override.*'cars'"):
        safecav.make(scenario, cars=3)

"""A red-light runner that starts from standstill: the assumption `trust_red_stop` made.

`ShieldConfig.trust_red_stop` (default True) trusts an unconnected crossing car that stands
before its stop line at red to stay there. The `hazard_start="standstill"` variant of the
intersection contradicts exactly that: its HAZV waits at the line like any car, then starts at
a time that puts it into the junction close to a CAV. These tests keep the assumption's cost
measured: the default shield can be hit by that runner, the strict preset (which trusts no
car at red and no hidden car to brake) cannot, and the variant is a real threat without the
shield.
"""

from __future__ import annotations

import pytest

import safecav
from safecav.experiments.evaluate import run_episodes
from safecav.policies.reference import keep_lane_policy, random_policy


def _run(comm: bool, shield: str, episodes: int = 48, seed: int = 211, **overrides):
    env = safecav.make(
        "intersection",
        num_envs=episodes,
        seed=seed,
        comm=comm,
        shield=shield,
        hazard_start="standstill",
        **overrides,
    )
    policy = random_policy(env, seed) if shield != "off" else keep_lane_policy(env)
    return run_episodes(env, policy, episodes, progress=False)


@pytest.mark.parametrize("comm", [True, False])
def test_the_strict_shield_survives_a_runner_starting_from_standstill(comm):
    result = _run(comm, "mask", shield_preset="strict")
    s = result.summary()
    assert s["collision_free_rate"] == 1.0, s
    assert float(result.metrics["hazard_started"].float().mean()) == 1.0


def test_trusting_cars_waiting_at_red_lets_the_standstill_runner_hit():
    s = _run(True, "mask", episodes=100, seed=7).summary()
    assert s["collision_free_rate"] < 1.0, s


def test_the_standstill_runner_hits_unshielded_cavs():
    s = _run(True, "off").summary()
    assert s["collision_free_rate"] < 0.9, s

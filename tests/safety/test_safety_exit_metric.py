"""The honest exit metric, the RSS rule for vehicles behind, and the references it is read by.

- Exits are counted as steps and as onsets, by row kind, and as avoidable where some control
  of the ego would have kept the broken row (full brake in front, full throttle behind).
- An unconnected vehicle wholly behind the ego in its lanes keeps the gap itself (RSS), so its
  rear row is dropped; one the ego's lane change cuts in front of keeps its row.
- Highway CAVs spawn inside the shield's safe set; `perfect_sensing` knows every vehicle.
"""

from __future__ import annotations

import torch

import safecav
from safecav.safety import Shield, ShieldConfig
from safecav.safety import shield as shield_module
from safecav.safety.barriers import BIG
from safecav.safety.qp import IntervalSolution
from safecav.sim.actions import BRAKE, CHANGE_LANE_LEFT, KEEP_LANE_SPEED
from safecav.sim.state import ROLE_UCV


def _place(env, s, lane, speed):
    """Lane 0 of `env` with its vehicles at progress `s`, lanes `lane`, speeds `speed`."""
    st = env.state
    st.s[0], st.lane[0], st.target_lane[0] = torch.tensor(s), torch.tensor(lane), torch.tensor(lane)
    st.speed[0] = torch.tensor(speed)
    st.d[0] = env.road.lane_offset(st.lane[0])
    st.pos[0] = env.road.cartesian(st.s[0], st.d[0], st.road[0])
    st.heading[0] = env.road.heading[st.road[0]]
    return env.current()


def _rear_row_valid(shield, obs, agent: int, other: int, group: int = 0) -> bool:
    rear = shield.qp_data(obs)["rear"]
    pen = rear.pen.expand(3, *rear.pen.shape[1:])
    return bool(pen[group, 0, agent, other] < 0.5 * BIG)


def test_an_unconnected_car_behind_keeps_its_own_gap():
    # highway: CAVs 0-2, UCV 3, HAZV 4. The UCV 8 m behind CAV 0 in its lane, fast.
    env = safecav.make("highway-normal", num_envs=1, seed=2, shield="mask")
    env.reset()
    obs, _ = _place(env, [200, 500, 600, 192, 700], [0, 1, 2, 0, 1], [10, 25, 25, 20, 25])
    assert int(env.state.role[0, 3]) == ROLE_UCV
    responsible = Shield.of_env(env, ShieldConfig())
    worst = Shield.of_env(env, ShieldConfig(rear_vehicles="worst-case"))
    assert not _rear_row_valid(responsible, obs, 0, 3)  # the follower's gap
    assert _rear_row_valid(worst, obs, 0, 3)
    # A lane change that cuts in front of it keeps the row: CAV 1 next to it, changing left
    # into lane 0... here CAV 0 changes right? Lane 0 has no right; put CAV 1 in lane 1 and
    # check its left change (lane 2 empty) does not bring the UCV in, its right change does.
    obs, _ = _place(env, [300, 200, 600, 192, 700], [2, 1, 2, 0, 1], [10, 10, 25, 20, 25])
    assert _rear_row_valid(responsible, obs, 1, 3, group=2)  # change right: cuts in
    assert not _rear_row_valid(responsible, obs, 1, 3, group=0)  # keeps its lane: not its lane


def _standing_below_zero():
    """CAV 0 standing with a rear row broken before the step and kept broken: the UCV right
    behind it at speed, the rear rows at their worst case."""
    env = safecav.make(
        "highway-normal", num_envs=1, seed=2, shield="mask", rear_vehicles="worst-case"
    )
    env.reset()
    _place(env, [200, 500, 600, 190, 230], [0, 1, 2, 0, 0], [0, 25, 25, 12, 0])
    return env


def test_exits_no_control_could_avoid_are_not_avoidable_and_count_once():
    env = _standing_below_zero()
    exits = avoidable = 0
    kinds = env.shield.exit_kind_labels()
    for _ in range(3):
        act = torch.tensor([[BRAKE, KEEP_LANE_SPEED, KEEP_LANE_SPEED]])
        _, info = env.current()
        act = torch.where(info["safe_actions"].any(-1), act, env.emergency_stop)
        _, _, _, _, _, info = env.step(act)
        exits += int(info["safe_set_exits"][0, 0])
        avoidable += int(info["avoidable_exits"][0, 0])
        broken = [kinds[k] for k in info["exit_kinds"][0, 0].nonzero().flatten().tolist()]
        assert broken == ["rear vehicle"], broken
    assert exits == 3 and avoidable == 0
    stats = env.stats
    assert float(stats["safe_set_exits"][0]) == 3.0
    assert float(stats["exit_onsets"][0]) == 1.0  # one event, three steps
    assert float(stats["avoidable_exits"][0]) == 0.0


def test_a_shield_that_accepts_every_control_makes_avoidable_exits(monkeypatch):
    # Broken: every action's QP feasible, so actions that break a row some other control
    # would have kept are carried out.
    def accept_everything(rb, lb, ub, u_nom, tol=1e-6):
        ones = torch.ones_like(u_nom, dtype=torch.bool)
        return IntervalSolution(ones, u_nom, torch.full_like(u_nom, -1).long(), lb, ub)

    monkeypatch.setattr(shield_module, "solve_bounds", accept_everything)
    env = safecav.make("highway-hard", num_envs=32, seed=5, shield="mask")
    _, info = env.reset()
    gen = torch.Generator().manual_seed(0)
    exits = avoidable = 0
    for _ in range(60):
        safe = info["safe_actions"]
        score = torch.rand(safe.shape, generator=gen).masked_fill(~safe, -1.0)
        _, _, _, _, _, info = env.step(score.argmax(-1))
        exits += int(info["safe_set_exits"].sum())
        avoidable += int(info["avoidable_exits"].sum())
    assert avoidable > 0 and avoidable <= exits, (avoidable, exits)


def test_evaluate_reports_onsets_avoidable_exits_and_standing():
    from safecav.experiments.evaluate import run_episodes
    from safecav.policies.reference import random_policy

    env = safecav.make("highway", num_envs=16, seed=1_000_003, shield="mask", horizon=4.0)
    s = run_episodes(env, random_policy(env, 1), 16).summary()
    assert s["exit_onsets_per_1000_steps"] <= s["safe_set_exits_per_1000_steps"]
    assert s["avoidable_onsets_per_1000_steps"] <= s["avoidable_exits_per_1000_steps"]
    assert s["avoidable_exits_per_1000_steps"] <= s["safe_set_exits_per_1000_steps"]
    assert 0.0 <= s["standing_share"] <= 1.0


def test_highway_cavs_spawn_inside_the_safe_set():
    # No CAV breaks a front row at its first step (spawn_reaction, spawn_buffer); with the cap
    # off, some do.
    for name in ("highway", "highway-hard"):
        env = safecav.make(name, num_envs=256, seed=1_000_000, shield="mask")
        _, info = env.reset()
        assert not bool(info["emergency"].any()), name
    env = safecav.make("highway", num_envs=256, seed=1_000_000, shield="mask", spawn_reaction=0.0)
    _, info = env.reset()
    assert bool(info["emergency"].any())


def test_perfect_sensing_knows_every_vehicle_exactly():
    env = safecav.make("intersection", num_envs=4, seed=3, perfect_sensing=True, comm=False)
    obs, _ = env.reset()
    a, n = env.num_agents, env.num_vehicles
    others = ~torch.eye(a, n, dtype=torch.bool)
    assert torch.equal(obs["known"], others.expand(4, -1, -1))
    plain = safecav.make("intersection", num_envs=4, seed=3, comm=False)
    obs_p, _ = plain.reset()
    assert bool((obs_p["known"] != obs["known"]).any())  # the buildings hide some
    assert int(CHANGE_LANE_LEFT) == 1  # (the action set the tests above rely on)

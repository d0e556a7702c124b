"""Every scenario: reset, partial reset, seeding, shapes, long runs, hazards."""

import pytest
import torch
from conftest import random_actions

import safecav
from safecav.sim.collision import box_overlap
from safecav.sim.road import SIGNAL_RED
from safecav.sim.state import ROLE_CAV, ROLE_HAZV

ALL = safecav.SCENARIO_NAMES


def _trajectory(env, steps, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs, info = env.reset()
    out = [env.state.pos.clone()]
    for _ in range(steps):
        obs, r, c, term, trunc, info = env.step(random_actions(info, gen))
        out.append(env.state.pos.clone())
    return torch.stack(out)


@pytest.mark.parametrize("name", ALL)
def test_reset_shapes_and_valid_spawn(name):
    env = safecav.make(name, num_envs=64, seed=5)
    obs, info = env.reset()
    b, a, n = 64, env.num_agents, env.num_vehicles
    assert obs["ego"].shape[:2] == (b, a)
    assert obs["vehicles"].shape[:3] == (b, a, n)
    assert obs["known"].shape == (b, a, n) and obs["known"].dtype == torch.bool
    assert obs["intention"].shape == (b, a, n)
    assert info["available_actions"].shape == (b, a, env.num_actions)
    assert env.num_actions == 7 and len(env.action_names) == 7
    assert env.action_names[:4] == [
        "KEEP_LANE_SPEED",
        "CHANGE_LANE_LEFT",
        "CHANGE_LANE_RIGHT",
        "BRAKE",
    ]
    st = env.state
    assert st.pos.shape == (b, n, 2) and st.speed.shape == (b, n) and st.role.shape == (b, n)
    assert (st.role[:, :a] == ROLE_CAV).all() and (st.role[:, -1] == ROLE_HAZV).all()
    overlap = box_overlap(st.pos, st.heading, st.length, st.width, st.alive)
    assert not overlap.any(), "spawned vehicles overlap"
    assert env.road.on_pavement(st.pos).all()
    assert (st.speed >= 0).all()
    for v in obs.values():
        assert torch.isfinite(v.float()).all()


@pytest.mark.parametrize("name", ALL)
def test_seeding_same_seed_same_episode(name):
    t1 = _trajectory(safecav.make(name, num_envs=4, seed=11), 60)
    t2 = _trajectory(safecav.make(name, num_envs=4, seed=11), 60)
    t3 = _trajectory(safecav.make(name, num_envs=4, seed=12), 60)
    assert torch.equal(t1, t2)
    assert not torch.allclose(t1[0], t3[0])


@pytest.mark.parametrize("name", ALL)
def test_episode_of_a_lane_does_not_depend_on_batch_size(name):
    small = safecav.make(name, num_envs=3, seed=7)
    large = safecav.make(name, num_envs=9, seed=7)
    small.reset()
    large.reset()
    assert torch.equal(small.state.pos, large.state.pos[:3])
    assert torch.equal(small.state.hazard_onset, large.state.hazard_onset[:3])


@pytest.mark.parametrize("name", ALL)
def test_partial_reset_changes_only_masked_lanes(name):
    env = safecav.make(name, num_envs=6, seed=2)
    env.reset()
    zeros = torch.zeros(6, env.num_agents, dtype=torch.long)
    for _ in range(5):
        env.step(zeros)
    before = env.state.clone()
    mask = torch.tensor([True, False, True, False, False, False])
    env.reset_lanes(mask)
    after = env.state
    assert torch.equal(after.pos[~mask], before.pos[~mask])
    assert torch.equal(after.step[~mask], before.step[~mask])
    assert (after.step[mask] == 0).all()
    assert torch.equal(after.episode[mask], before.episode[mask] + 1)
    assert not torch.allclose(after.pos[mask], before.pos[mask])
    # the next episode is a new, reproducible draw: same as a fresh env's lane in its episode 1
    other = safecav.make(name, num_envs=6, seed=2)
    other.reset()
    other.reset_lanes(mask)
    assert torch.equal(other.state.pos[mask], after.pos[mask])


@pytest.mark.parametrize("name", ALL)
def test_long_random_run_has_no_nan_and_resets(name):
    env = safecav.make(name, num_envs=16, seed=4)
    gen = torch.Generator().manual_seed(0)
    obs, info = env.reset()
    finished = 0
    for _ in range(300):
        obs, r, c, term, trunc, info = env.step(random_actions(info, gen))
        assert r.shape == (16, env.num_agents) and c.shape == (16, env.num_agents)
        assert term.shape == (16,) and trunc.shape == (16,)
        assert torch.isfinite(r).all() and torch.isfinite(c).all() and (c >= 0).all()
        for v in obs.values():
            assert torch.isfinite(v.float()).all()
        assert torch.isfinite(env.state.pos).all()
        if "episode" in info:
            ep = info["episode"]
            finished += int(ep["lane"].numel())
            assert set(ep) >= {"collided", "return", "min_gap", "time_to_pass", "length"}
            assert torch.equal(info["final_index"], ep["lane"])
            assert (info["final_obs"]["ego"].shape[0]) == ep["lane"].numel()
    assert finished > 16


@pytest.mark.parametrize("name", ["highway", "highway-hard"])
def test_highway_hazard_brakes_hard_in_every_episode(name):
    env = safecav.make(name, num_envs=64, seed=9)
    env.reset()
    brake = torch.full((64, env.num_agents), 3, dtype=torch.long)  # BRAKE
    min_accel = torch.full((64,), 1e9)
    onset = env.state.hazard_onset.clone()
    for _ in range(int(6.5 / env.config.dt)):
        env.step(brake)
        live = env.state.step > 0
        min_accel = torch.where(live, torch.minimum(min_accel, env.state.accel[:, -1]), min_accel)
    assert ((onset >= 1.0) & (onset <= 6.0)).all()
    assert len(set(onset.tolist())) > 32, "onset must vary between episodes"
    assert (min_accel < -5.0).all(), min_accel


def test_intersection_hazard_runs_the_red_light():
    env = safecav.make("intersection", num_envs=64, seed=9)
    env.reset()
    entered_on_red = torch.zeros(64, dtype=torch.bool)
    brake = torch.full((64, env.num_agents), 3, dtype=torch.long)
    for _ in range(80):
        st = env.state
        inside = env.road.in_junction(st.pos[:, -1])
        red = env.signal_state(st).gather(1, st.road[:, -1:]).squeeze(1) == SIGNAL_RED
        entered_on_red |= inside & red & (st.episode == 0)
        env.step(brake)
    assert entered_on_red.float().mean() > 0.95


@pytest.mark.parametrize("name", ["highway-normal", "intersection-normal"])
def test_normal_scenarios_have_no_hazard(name):
    env = safecav.make(name, num_envs=64, seed=9)
    env.reset()
    keep = torch.zeros(64, env.num_agents, dtype=torch.long)
    for _ in range(150):
        st = env.state
        assert (st.accel[:, -1] > -4.0).all(), "the HAZV brakes hard without a hazard"
        if env.road.has_junction:
            inside = env.road.in_junction(st.pos[:, -1])
            red = env.signal_state(st).gather(1, st.road[:, -1:]).squeeze(1) == SIGNAL_RED
            assert not (inside & red).any(), "the HAZV crosses on red without a hazard"
        env.step(keep)


@pytest.mark.parametrize("name", ALL)
def test_unconnected_vehicles_do_not_collide_among_themselves(name):
    env = safecav.make(name, num_envs=64, seed=1)
    env.reset()
    brake = torch.full((64, env.num_agents), 3, dtype=torch.long)
    count = 0
    for _ in range(220):
        _, _, _, _, _, info = env.step(brake)
        if "episode" in info:
            count += int(info["episode"]["noncav_collision"].sum())
    assert count == 0


@pytest.mark.parametrize("name", ["highway", "intersection"])
def test_random_policy_without_shield_collides_often(name):
    env = safecav.make(name, num_envs=64, seed=0)
    gen = torch.Generator().manual_seed(0)
    obs, info = env.reset()
    collided = []
    while sum(c.numel() for c in collided) < 100:
        obs, r, c, term, trunc, info = env.step(random_actions(info, gen))
        if "episode" in info:
            collided.append(info["episode"]["collided"])
    rate = torch.cat(collided).float().mean()
    assert rate > 0.5, rate

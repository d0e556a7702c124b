"""The shield as a whole: API, configuration errors, knowledge, crossings, phantoms, rollouts."""

from __future__ import annotations

import pytest
import torch

import safecav
from safecav.config import ConfigError
from safecav.safety import Shield, ShieldConfig, ShieldResult
from safecav.sim.actions import BRAKE, KEEP_LANE_SPEED
from safecav.sim.features import VEH


def _rollout(name, steps, b=32, seed=0, comm=True, config=None, every=None):
    """Random policy among the shield's safe actions (emergency stop where none).

    Returns the finished episodes' collided flags and, every `every` steps, (state, result).
    """
    env = safecav.make(name, num_envs=b, seed=seed, comm=comm)
    shield = Shield.of_env(env, config or ShieldConfig())
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(seed)
    collided, snaps = [], []
    for t in range(steps):
        res = shield.solve(obs, info["available_actions"])
        if every and t % every == every - 1:
            snaps.append((env.state.clone(), res))
        score = torch.rand(res.safe.shape, generator=gen).masked_fill(~res.safe, -1.0)
        act = torch.where(res.emergency, env.emergency_stop, score.argmax(-1))
        obs, _, _, _, _, info = env.step(act)
        if "episode" in info:
            collided.append(info["episode"]["collided"])
    return (torch.cat(collided) if collided else torch.zeros(0, dtype=torch.bool)), snaps, env


@pytest.mark.parametrize(
    "field, value",
    [
        ("c1", -0.1),
        ("c2", -1.0),
        ("buffer", -1.0),
        ("gamma", 0.0),
        ("phantom_speed", -1.0),
        ("phantoms", 1),
        ("c1", "0.5"),
        ("phantom_spacing", 0.0),
    ],
)
def test_bad_config_raises_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ShieldConfig(**{field: value}).validate()


def test_gamma_beyond_one_over_dt_is_rejected():
    env = safecav.make("highway", num_envs=1)
    with pytest.raises(ConfigError, match="gamma"):
        Shield.of_env(env, ShieldConfig(gamma=11.0))
    Shield.of_env(env, ShieldConfig(gamma=10.0))  # gamma * dt = 1: h(x_{t+1}) >= 0


def test_result_shapes_and_algorithm_2():
    env = safecav.make("highway-hard", num_envs=16, seed=1)
    obs, info = env.reset()
    avail = info["available_actions"]
    avail[0, 0] = False  # an agent with nothing available must stop
    res = Shield.of_env(env, ShieldConfig()).solve(obs, avail)
    assert isinstance(res, ShieldResult)
    b, a, k = avail.shape
    for name in ("feasible", "safe", "u", "binding", "u_nominal", "nominal_safe"):
        assert getattr(res, name).shape == (b, a, k), name
    for name in ("emergency", "h_min", "interventions", "emergency_feasible"):
        assert getattr(res, name).shape == (b, a), name
    assert bool((res.safe == (res.feasible & avail)).all())
    assert bool((res.emergency == ~res.safe.any(-1)).all())
    assert bool(res.emergency[0, 0])
    assert torch.equal(res.interventions, (avail & ~res.safe).sum(-1))
    assert bool((res.nominal_safe <= res.safe).all())
    assert bool(torch.isfinite(res.u[res.feasible]).all())


def test_dead_agents_are_left_alone():
    env = safecav.make("highway", num_envs=2, seed=0)
    env.reset()
    env.state.alive[:, 0] = False
    obs = env.observe(env.state)
    res = Shield.of_env(env, ShieldConfig()).solve(obs, env.available_actions())
    assert not bool(res.emergency[:, 0].any())
    assert bool(torch.isinf(res.h_min[:, 0]).all())


def test_features_of_unknown_vehicles_are_ignored():
    """The shield sees only what the agent knows: garbage in unknown rows changes nothing."""
    for name in ("highway", "intersection"):
        _, snaps, env = _rollout(name, 40, b=16, every=20)
        state = snaps[-1][0]
        obs = env.observe(state)
        avail = env.available_actions(state)
        shield = Shield.of_env(env, ShieldConfig())
        ref = shield.solve(obs, avail)
        noisy = dict(obs)
        unknown = ~obs["known"]
        assert bool(unknown.any())
        junk = torch.randn_like(obs["vehicles"]) * 50.0
        noisy["vehicles"] = torch.where(unknown.unsqueeze(-1), junk, obs["vehicles"])
        res = shield.solve(noisy, avail)
        assert torch.equal(res.safe, ref.safe), name
        assert torch.equal(res.binding, ref.binding), name


def _restricted(obs_comm, obs_nocomm):
    """The comm observation cut down to the vehicles the agent also knows without comm."""
    known = obs_comm["known"] & obs_nocomm["known"]
    out = dict(obs_comm)
    out["known"] = known
    out["vehicles"] = obs_comm["vehicles"] * known.unsqueeze(-1)
    return out


def test_without_communication_the_shield_is_more_conservative():
    trusting_config = ShieldConfig(cav_protocol="last-shared")
    _, snaps, env = _rollout("highway", 200, b=32, seed=4, every=10, config=trusting_config)
    # Trusting last step's shared accelerations (the paper) is what makes comm accept more on
    # the highway; assuming the worst of connected vehicles too (they decide at the same
    # moment), comm only adds knowledge and rows there.
    shield = Shield.of_env(env, ShieldConfig(cav_protocol="worst-case"))
    trusting = Shield.of_env(env, trusting_config)
    # The same shields for the observations without communication.
    shield_n = Shield.of_env(env, ShieldConfig(cav_protocol="worst-case"), comm=False)
    trusting_n = Shield.of_env(env, trusting_config, comm=False)
    n_comm = n_nocomm = 0
    worse = total = 0
    # The same state observed with and without communication: the observation functions'
    # own flag (the env's comm, and its shield, are fixed when it is built).
    observing = env.steps
    for state, _ in snaps:
        avail = env.available_actions(state)
        observing.comm = True
        obs_c = env.observe(state)
        observing.comm = False
        obs_n = env.observe(state)
        n_comm += int(trusting.solve(obs_c, avail).safe.sum())
        n_nocomm += int(trusting_n.solve(obs_n, avail).safe.sum())
        safe_n = shield_n.solve(obs_n, avail).safe
        # On the vehicles it does see, no-comm assumptions (worst-case accelerations, no
        # shared target lanes) must not accept what the comm knowledge rejects.
        observing.comm = True
        safe_r = shield.solve(_restricted(obs_c, obs_n), avail).safe
        worse += int((safe_n & ~safe_r).sum())
        total += int(safe_n.sum())
    observing.comm = True
    assert n_nocomm < 0.95 * n_comm
    # Only a lane change begun in the last step can escape the lateral-drift check.
    assert worse <= 0.01 * total, (worse, total)
    # The accelerations alone: with every vehicle's acceleration unknown the trusting shield is
    # never less safe, and without "last-shared" shared accelerations are not read at all.
    state = snaps[-1][0]
    obs_c = env.observe(state)
    hidden = dict(obs_c)
    veh = obs_c["vehicles"].clone()
    veh[..., VEH["accel_known"]] = 0.0
    veh[..., VEH["accel"]] = 0.0
    hidden["vehicles"] = veh
    avail = env.available_actions(state)
    assert bool((trusting.solve(hidden, avail).safe <= trusting.solve(obs_c, avail).safe).all())
    assert not torch.equal(trusting.solve(hidden, avail).safe, trusting.solve(obs_c, avail).safe)
    assert torch.equal(shield.solve(hidden, avail).safe, shield.solve(obs_c, avail).safe)


def _conflict_s(road) -> tuple[float, float]:
    """Progress of the conflict point of road 0 lane 0 and road 1 lane 0 on both roads [m]."""
    lane0 = torch.zeros(1, dtype=torch.long)
    ego_line = road.cartesian(torch.zeros(1), road.lane_offset(lane0), lane0)[0]  # road 0
    east = torch.ones(1, dtype=torch.long)
    cross_line = road.cartesian(torch.zeros(1), road.lane_offset(lane0), east)[0]  # road 1
    point = torch.stack([ego_line[0], cross_line[1]]).view(1, 2)
    return road.frenet(point, lane0)[0].item(), road.frenet(point, east)[0].item()


def _junction_scene(ego_dist: float, speed: float, comm: bool, cross=None):
    """`intersection` with CAV 0 alone (northbound, lane 0) `ego_dist` m before the conflict
    point of its lane with the eastbound lane 0; `cross`: the HAZV there, as (distance to the
    same point, speed)."""
    env = safecav.make("intersection", num_envs=1, seed=0, comm=comm)
    env.reset()
    st, road = env.state, env.road
    s_ego, s_cross = _conflict_s(road)
    st.alive[0] = False
    st.alive[0, 0] = True
    st.road[0, 0], st.lane[0, 0], st.target_lane[0, 0] = 0, 0, 0
    st.s[0, 0], st.speed[0, 0] = s_ego - ego_dist, speed
    if cross is not None:
        h = env.num_vehicles - 1
        dist, v = cross
        st.alive[0, h] = True
        st.road[0, h], st.lane[0, h], st.target_lane[0, h] = 1, 0, 0
        st.s[0, h], st.speed[0, h] = s_cross - dist, v
    st.d = road.lane_offset(st.lane)
    st.pos = road.cartesian(st.s, st.d, st.road)
    st.heading = road.heading[st.road].clone()
    st.accel.zero_()
    return env


def _junction_result(env, **cfg):
    obs = env.observe(env.state)
    return Shield.of_env(env, ShieldConfig(**cfg)).solve(obs, env.available_actions())


def _junction_safe(env, **cfg):
    return _junction_result(env, **cfg).safe[0, 0]


def test_phantoms_slow_a_blind_approach_and_the_radar_lifts_them():
    throttle = -1  # the strongest throttle band
    env = _junction_scene(15.0, 12.0, comm=False)
    assert bool(_junction_safe(env, phantoms=False)[throttle])
    assert not bool(_junction_safe(env)[throttle])  # a car may come from behind the buildings
    env = _junction_scene(15.0, 12.0, comm=True)
    assert bool(_junction_safe(env)[throttle])  # the radar sees the cross streets
    env = _junction_scene(60.0, 12.0, comm=False)
    assert bool(_junction_safe(env)[KEEP_LANE_SPEED])  # far out it can still stop in time


def test_crossing_vehicle_is_a_virtual_front_or_rear_vehicle():
    # The crossing car is much nearer the conflict point. 37 m out the ego may even speed up:
    # it can still stop before the other's path. With the paper's roles alone (follow it as a
    # virtual front vehicle, which may brake to a stop in the junction, or stay ahead of it)
    # it may hold its speed or brake, not speed up towards it.
    env = _junction_scene(37.0, 10.0, comm=True, cross=(15.0, 12.0))
    safe = _junction_safe(env)
    assert bool(safe[KEEP_LANE_SPEED]) and bool(safe[BRAKE]) and bool(safe[-1])
    paper_roles = _junction_safe(env, crossing_rear="brake")
    assert bool(paper_roles[KEEP_LANE_SPEED]) and not bool(paper_roles[-1])
    # The real car, not a phantom:
    assert not bool(_junction_safe(env, phantoms=False, crossing_rear="brake")[-1])
    # The ego is nearly through while the crossing car is still far: it goes first.
    env = _junction_scene(-2.0, 10.0, comm=True, cross=(45.0, 12.0))
    assert bool(_junction_safe(env)[KEEP_LANE_SPEED])
    # Side by side, 20 m out each: no action is safe any more (an emergency stop follows) ...
    env = _junction_scene(20.0, 10.0, comm=True, cross=(20.0, 12.0))
    assert not bool(_junction_safe(env).any())
    # ... and full braking still stops the ego before the other's path, which the paper's
    # roles do not see (they ask to follow the other or to stay ahead of it as if it braked).
    assert bool(_junction_result(env).emergency_feasible[0, 0])
    assert not bool(_junction_result(env, crossing_rear="brake").emergency_feasible[0, 0])
    # A car standing at its red light is trusted to stay (`trust_red_stop`). Not trusted, the
    # ego goes first only if it clears before the car, starting now at full throttle, could
    # reach its path: at 10 m/s, 20 m out it does; at 3 m/s, 8 m out it must stop (phantoms
    # off: the hidden cars beyond the radar would ask for braking too).
    road, vp = env.road, env.config.vehicle
    front_at = float(road.stop_line_s[1]) - 0.2  # its front 0.2 m before its stop line
    stop_dist = _conflict_s(road)[1] - (front_at - 0.5 * vp.length)
    env = _junction_scene(20.0, 10.0, comm=True, cross=(stop_dist, 0.0))
    assert bool(_junction_safe(env, phantoms=False, trust_red_stop=False)[KEEP_LANE_SPEED])
    env = _junction_scene(8.0, 3.0, comm=True, cross=(stop_dist, 0.0))
    assert bool(_junction_safe(env, phantoms=False)[KEEP_LANE_SPEED])
    assert not bool(_junction_safe(env, phantoms=False, trust_red_stop=False)[KEEP_LANE_SPEED])


@pytest.mark.parametrize("name", ["highway-normal", "intersection-normal"])
def test_random_policy_with_the_shield_does_not_collide(name):
    collided, _, _ = _rollout(name, 200, b=64, seed=7)
    assert collided.numel() >= 64
    assert not bool(collided.any()), int(collided.sum())


def test_without_the_shield_the_random_policy_collides():
    env = safecav.make("highway-normal", num_envs=64, seed=7)
    _, info = env.reset()
    gen = torch.Generator().manual_seed(7)
    collided = []
    for _ in range(200):
        avail = info["available_actions"]
        score = torch.rand(avail.shape, generator=gen).masked_fill(~avail, -1.0)
        _, _, _, _, _, info = env.step(score.argmax(-1))
        if "episode" in info:
            collided.append(info["episode"]["collided"])
    assert torch.cat(collided).float().mean() > 0.3

"""Barrier closed forms on hand-built highway states, and soundness of the linear CBF rows."""

from __future__ import annotations

import pytest
import torch

import safecav
from safecav.safety import Shield, ShieldConfig, following_distance, leading_distance
from safecav.safety.barriers import barrier_next, required
from safecav.sim.actions import BRAKE, CHANGE_LANE_LEFT, KEEP_LANE_SPEED, accel_band

CFG = ShieldConfig()


def _scene(placements: dict[int, tuple[float, int, float]], comm: bool = True):
    """A 1-episode `highway` env whose vehicles stand as given: index -> (s, lane, speed).

    Vehicles not listed leave the scene (alive False), so nobody knows of them.
    """
    env = safecav.make("highway", num_envs=1, seed=0, comm=comm)
    env.reset()
    st = env.state
    road = env.road
    n = st.num_vehicles
    for i in range(n):
        s, lane, v = placements.get(i, (1400.0 - 10 * i, i % 3, 0.0))
        st.s[0, i], st.lane[0, i], st.target_lane[0, i], st.speed[0, i] = s, lane, lane, v
        st.alive[0, i] = i in placements
    st.d = road.lane_offset(st.lane)
    st.pos = road.cartesian(st.s, st.d, st.road)
    st.heading = road.heading[st.road].clone()
    st.accel.zero_()
    st.crashed.zero_()
    return env


def _solve(env, config=CFG):
    shield = Shield.of_env(env, config)
    obs = env.observe(env.state)
    return shield, obs, shield.solve(obs, env.available_actions())


def _brake_threshold(env, v: float, config=CFG) -> float:
    """Smallest centre gap to a standing car at which BRAKE is feasible, from first principles.

    With one front row the action is feasible iff its firmest control lb meets the condition;
    the chord of (v + u dt)^2 is exact at lb, so the exact one-step prediction decides.
    """
    vp, dt = env.config.vehicle, env.config.dt
    n = env.config.substeps
    kappa = (n - 1) / (2 * n)
    lb = accel_band(env.actions, vp, torch.tensor([BRAKE]), torch.tensor([v]))[0].item()
    lb = max(lb, -v / dt)
    v1 = v + lb * dt
    x1 = v * dt + kappa * lb * dt * dt
    half = vp.length
    a_max = vp.max_decel
    gdt = config.gamma * dt

    def d_f(speed):
        return config.c1 * speed + config.c2 * speed * speed / (2 * a_max) + config.buffer

    # gap - x1 - half - d_f(v1) >= (1 - gdt) (gap - half - d_f(v)), and the same for the gap
    # barrier (d_f replaced by the buffer): both linear in gap.
    paper = (x1 + half + d_f(v1) - (1 - gdt) * (half + d_f(v))) / gdt
    gap = (x1 + half + config.buffer - (1 - gdt) * (half + config.buffer)) / gdt
    return max(paper, gap)


@pytest.mark.parametrize("v", [5.0, 12.0, 18.0])  # the car must be within sensor range
def test_stopped_car_ahead_just_above_and_below_safe_distance(v):
    hazv = 4  # unconnected: its (zero) acceleration is unknown, its worst case is to stay
    env = _scene({0: (100.0, 1, v), hazv: (0.0, 1, 0.0)})
    threshold = _brake_threshold(env, v)
    for margin, expect in ((0.05, True), (-0.05, False)):
        env = _scene({0: (100.0, 1, v), hazv: (100.0 + threshold + margin, 1, 0.0)})
        _, _, res = _solve(env)
        assert bool(res.feasible[0, 0, BRAKE]) == expect, (v, margin)
        if not expect:
            assert int(res.binding[0, 0, BRAKE]) >= 0  # a row (the standing car) empties it
    # h is the bumper gap less the paper's D_f (standing car: no braking distance of its own).
    vp = env.config.vehicle
    d_f = following_distance(
        torch.tensor(v), torch.tensor(0.0), CFG.c1, CFG.c2, CFG.buffer, vp.max_decel, vp.max_decel
    ).item()
    env = _scene({0: (100.0, 1, v), hazv: (100.0 + vp.length + d_f + 5.0, 1, 0.0)})
    _, _, res = _solve(env)
    assert res.h_min[0, 0].item() == pytest.approx(5.0, abs=1e-3)
    assert bool(res.emergency_feasible[0, 0])  # with c2 = 1 full braking always raises h


def test_equal_speeds_connected_leader():
    v = 20.0
    vp = safecav.make("highway").config.vehicle
    speed = torch.tensor(v)
    args = (CFG.c1, CFG.c2, CFG.buffer, vp.max_decel, vp.max_decel)
    d_f = following_distance(speed, speed, *args).item()
    d_l = leading_distance(speed, speed, *args).item()
    assert d_f == pytest.approx(CFG.c1 * v + CFG.buffer)  # equal speeds: no braking term
    assert d_l == pytest.approx(CFG.c1 * v + CFG.buffer)
    # CAV 1 ahead at the same speed, its (zero) acceleration shared over V2V and trusted (the
    # paper's reading, cav_protocol="last-shared").
    trusting = ShieldConfig(cav_protocol="last-shared")
    for extra in (1.0, -1.0, -3.0):
        env = _scene({0: (100.0, 1, v), 1: (100.0 + vp.length + d_f + extra, 1, v)})
        shield, obs, res = _solve(env, trusting)
        assert res.h_min[0, 0].item() == pytest.approx(extra, abs=1e-3)
        u = res.u[0, 0, KEEP_LANE_SPEED].item()
        if extra > 0:  # holding the speed keeps h: the nominal control is accepted as it is
            assert u == pytest.approx(0.0, abs=1e-6)
            assert int(res.binding[0, 0, KEEP_LANE_SPEED]) == -1
        elif extra == -1.0:  # h < 0 must grow by gamma dt |h|: mild braking within the band
            assert -0.5 < u < 0.0
            assert int(res.binding[0, 0, KEEP_LANE_SPEED]) == 1  # the row of vehicle 1
        else:  # more than the speed-holding band can brake
            assert not bool(res.safe[0, 0, KEEP_LANE_SPEED])
        assert bool(res.safe[0, 0, BRAKE])  # braking opens the gap
    # Without communication the leader's acceleration is unknown (worst case: full brake).
    env = _scene({0: (100.0, 1, v), 1: (100.0 + vp.length + d_f + 1.0, 1, v)}, comm=False)
    _, _, res = _solve(env, trusting)
    assert not bool(res.safe[0, 0, KEEP_LANE_SPEED])


def test_simultaneous_decisions_leader_may_stop_this_step():
    # The constructed case: a CAV 1 m beyond the following distance of its leader CAV, both at
    # 20 m/s, the leader's zero acceleration shared. Trusting it, holding the speed predicts h
    # unchanged (1.00 >= 0.90 required); but the leader decides at the same moment and may
    # make an emergency stop, after which h falls below the requirement. The default protocol
    # (and "worst-case") assume that emergency stop of a connected leader and refuse to hold
    # the speed.
    v = 20.0
    vp = safecav.make("highway").config.vehicle
    args = (CFG.c1, CFG.c2, CFG.buffer, vp.max_decel, vp.max_decel)
    d_f = following_distance(torch.tensor(v), torch.tensor(v), *args).item()
    place = {0: (100.0, 1, v), 1: (100.0 + vp.length + d_f + 1.0, 1, v)}
    env = _scene(place)
    shield, obs, trusted = _solve(env, ShieldConfig(cav_protocol="last-shared"))
    assert bool(trusted.safe[0, 0, KEEP_LANE_SPEED])
    rows = shield.qp_data(obs)["front"].map(lambda x: x[0, 0, 0, 1])  # group keep, vehicle 1
    h_now = trusted.h_min[0, 0]
    assert h_now.item() == pytest.approx(1.0, abs=1e-3)
    # The leader's emergency stop instead of its shared acceleration, one step on.
    stop = safecav.safety.context.full_brake(vp, torch.tensor(v))
    travel, v_next = safecav.safety.context.predict(
        torch.tensor(v), stop, env.config.dt, env.config.substeps
    )
    rows.travel, rows.v_next = travel, v_next
    h_next, _ = barrier_next(rows, torch.tensor(v), torch.tensor(0.0), shield.params)
    assert h_next.item() < required(rows, h_now).item() - 0.5, h_next
    for protocol in ("responsibility", "worst-case"):
        _, _, res = _solve(env, ShieldConfig(cav_protocol=protocol))
        assert not bool(res.safe[0, 0, KEEP_LANE_SPEED]), protocol
        assert int(res.safe[0, 0].sum()) < int(trusted.safe[0, 0].sum())
        # Only the follower's own emergency stop keeps h: it matches the leader's.
        assert bool(res.emergency_feasible[0, 0]), protocol
    # The leader (agent 1) drops its rear row of the follower by default: the follower's shield
    # keeps that barrier with the leader at its emergency stop (above). "worst-case" keeps it,
    # with the follower at full throttle.
    resp = Shield.of_env(env, ShieldConfig()).qp_data(obs)["rear"]
    worst = Shield.of_env(env, ShieldConfig(cav_protocol="worst-case")).qp_data(obs)["rear"]
    assert bool(worst.valid.expand(3, 1, env.num_agents, worst.pen.shape[-1])[0, 0, 1, 0])
    assert not bool(resp.valid.expand(3, 1, env.num_agents, resp.pen.shape[-1])[:, 0, 1, 0].any())


@pytest.mark.parametrize("half_gap, expect", [(8.0, False), (60.0, True)])
def test_lane_change_into_short_and_long_gap(half_gap, expect):
    v = 20.0
    # Ego in lane 1; UCV 3 behind and HAZV 4 ahead in lane 2, both at the ego's speed.
    env = _scene({0: (200.0, 1, v), 3: (200.0 - half_gap, 2, v), 4: (200.0 + half_gap, 2, v)})
    _, _, res = _solve(env)
    assert bool(res.safe[0, 0, KEEP_LANE_SPEED])  # lane 1 itself is free
    assert bool(res.safe[0, 0, CHANGE_LANE_LEFT]) == expect


def test_gap_barrier_stops_overtaking_side_by_side():
    # A much faster car right beside the target lane position: the paper's D_f goes negative
    # (its braking distance exceeds the ego's), the bumper-gap barrier still forbids the merge.
    env = _scene({0: (200.0, 1, 10.0), 4: (201.0, 2, 25.0)})
    shield, obs, res = _solve(env)
    assert not bool(res.safe[0, 0, CHANGE_LANE_LEFT])
    terms = shield.qp_data(obs)["terms_front"]
    assert terms.h_now[0, 0, 0, 4].item() > 0  # the paper's barrier alone would accept
    assert terms.h_gap_now[0, 0, 0, 4].item() < 0


def _float64(obs):
    return {k: v.double() if v.is_floating_point() else v for k, v in obs.items()}


@pytest.mark.parametrize("name", ["highway", "highway-hard", "intersection"])
def test_accepted_controls_meet_the_exact_condition(name):
    """Every control the QP accepts keeps h(x_{t+1}) >= (1 - gamma dt) h(x_t) (both barriers)
    under the exact one-step prediction with the true (v + u dt)^2."""
    env = safecav.make(name, num_envs=32, seed=11)
    shield = Shield.of_env(env, ShieldConfig())
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(2)
    checked = 0
    for t in range(150):
        res = shield.solve(obs, info["available_actions"])
        if t % 10 == 5:
            checked += _check_step(shield, _float64(obs))
        score = torch.rand(res.safe.shape, generator=gen).masked_fill(~res.safe, -1.0)
        act = torch.where(res.emergency, env.emergency_stop, score.argmax(-1))
        obs, _, _, _, _, info = env.step(act)
    assert checked > 2000


def _check_step(shield: Shield, obs) -> int:
    data = shield.qp_data(obs)
    sol = data["sol"]
    p = shield.params
    v = obs["ego"][..., 2]  # [B, A]
    count = 0
    for block in ("front", "rear"):
        rows = data[block]
        terms = data["terms_" + block]
        for k, g in enumerate(shield.action_group.tolist()):
            rows_g = rows.map(lambda x, g=g: x[g] if x.shape[0] > 1 else x[0])  # [B, A, J]
            rhs = required(rows_g, terms.h_now[g] if terms.h_now.shape[0] > 1 else terms.h_now[0])
            rhs_gap = required(
                rows_g, terms.h_gap_now[g] if terms.h_gap_now.shape[0] > 1 else terms.h_gap_now[0]
            )
            ok = sol.feasible[k].unsqueeze(-1) & rows_g.valid.expand_as(rhs)
            for u in (sol.lower[k], sol.upper[k], sol.u[k]):
                u = torch.where(sol.feasible[k], u, torch.zeros_like(u)).unsqueeze(-1)
                h1, h1_gap = barrier_next(rows_g, v.unsqueeze(-1), u, p)
                assert bool((h1 >= rhs - 1e-6)[ok].all()), (block, k)
                assert bool((h1_gap >= rhs_gap - 1e-6)[ok].all()), (block, k)
            count += int(ok.sum())
    return count


def test_realised_step_meets_the_condition_against_unconnected_vehicles():
    """The one-step prediction matches the simulator: after a step with an accepted control
    (an action whose nominal control the QP accepts, as the env applies it), the true next
    state keeps h >= (1 - gamma dt) h against every unconnected vehicle, whose worst case
    bounds what it really does (drag, steering and Euler sub-steps included)."""
    from safecav.sim.state import ROLE_CAV

    env = safecav.make("highway", num_envs=64, seed=13)
    shield = Shield.of_env(env, ShieldConfig())
    p = shield.params
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(3)
    checked = 0
    closest = float("inf")
    for _ in range(120):
        res = shield.solve(obs, info["available_actions"])
        data = shield.qp_data(obs)
        score = torch.rand(res.safe.shape, generator=gen).masked_fill(~res.nominal_safe, -1.0)
        stop = ~res.nominal_safe.any(-1)
        act = torch.where(stop, env.emergency_stop, score.argmax(-1))
        accepted = ~stop | res.emergency_feasible  # the emergency stop's single control too
        old = env.state.clone()
        obs, _, _, _, _, info = env.step(act)
        new = env.state
        fresh_lanes = torch.ones(env.num_envs, dtype=torch.bool)
        if "final_index" in info:
            fresh_lanes[info["final_index"]] = False  # those lanes were reset
        grp = shield.action_group[act]  # [B, A]
        a = env.num_agents
        s_e, v_e = new.s[:, :a].unsqueeze(-1), new.speed[:, :a].unsqueeze(-1)  # [B, A, 1]
        s_o, v_o = new.s.unsqueeze(1), new.speed.unsqueeze(1)  # [B, 1, N]
        other_ok = (old.role != ROLE_CAV) & new.alive & ~new.crashed
        ok = (accepted & fresh_lanes.unsqueeze(1) & ~new.crashed[:, :a]).unsqueeze(-1)
        ok = ok & other_ok.unsqueeze(1)
        for block, sign in (("front", 1.0), ("rear", -1.0)):
            rows, terms = data[block], data["terms_" + block]

            def pick(x, grp=grp):  # [G|1, B, A, J] -> the chosen action's group, [B, A, N]
                x = x[..., : env.num_vehicles]  # the real vehicles' rows (then range phantoms)
                x = x.expand(3, *grp.shape, x.shape[-1])
                return x.gather(0, grp.unsqueeze(0).unsqueeze(-1).expand(1, -1, -1, x.shape[-1]))[0]

            rows_k = rows.map(pick)
            rhs = required(rows_k, pick(terms.h_now))
            rhs_gap = required(rows_k, pick(terms.h_gap_now))
            gap = sign * (s_o - s_e)
            if sign > 0:
                dist = following_distance(v_e, v_o, p.c1, p.c2, p.buffer, p.a_max, p.a_max)
            else:
                dist = leading_distance(v_e, v_o, p.c1, p.c2, p.buffer, p.a_max, p.a_max)
            h1 = gap - rows_k.half - dist
            h1_gap = gap - rows_k.half - p.buffer
            # Rows along the road (a pull-out's row measures its path instead,
            # tests/safety/test_safety_pull_out.py).
            along = (rows_k.gap - sign * (old.s.unsqueeze(1) - old.s[:, :a].unsqueeze(-1))).abs()
            mask = ok & rows_k.valid & (along < 1e-3)
            assert bool((h1 >= rhs - 0.01)[mask].all()), (block, float((rhs - h1)[mask].max()))
            assert bool((h1_gap >= rhs_gap - 0.01)[mask].all()), block
            checked += int(mask.sum())
            closest = min(closest, float((h1 - rhs)[mask].min())) if mask.any() else closest
    assert checked > 1000
    assert closest < 0.5  # the check reached states near the boundary

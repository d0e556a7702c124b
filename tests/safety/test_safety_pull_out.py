"""The pull-out: a car stopped behind a standing one leaves it by the next lane, safely.

The standing car's front row of a group that heads for another lane is the free progress of the
path the tracker steers (`safecav.safety.pullout`). Checked: a CAV stopped 3.5 m behind a standing
car passes it (and one without the pull-out does not), the free progress the shield predicts is
never more than the simulator's car really has before it touches the standing car, and a
check whose box is narrower than the car is caught.
"""

from __future__ import annotations

import torch
from conftest import requires_compiler

import safecav
from safecav.safety import pullout
from safecav.safety.exits import rows_of_group
from safecav.sim.actions import (
    BRAKE,
    CHANGE_LANE_LEFT,
    CHANGE_LANE_RIGHT,
    FIRST_THROTTLE,
    KEEP_LANE_SPEED,
)


def _stopped_behind_a_standing_car(**kw):
    """Lane 0 of a highway: CAV 0 standing 3.5 m (bumper to bumper) behind the standing HAZV,
    the other vehicles far ahead in the other lanes."""
    env = safecav.make("highway", num_envs=1, seed=5, shield="mask", **kw)
    env.reset()
    st = env.state
    n, vp = env.num_vehicles, env.config.vehicle
    s = torch.tensor([100.0, 600.0, 700.0, 800.0, 100.0 + vp.length + 3.5])
    lane = torch.tensor([0, 1, 2, 1, 0])
    speed = torch.tensor([0.0, 25.0, 25.0, 25.0, 0.0])
    st.s[0], st.lane[0], st.target_lane[0], st.speed[0] = s, lane, lane, speed
    st.d[0] = env.road.lane_offset(lane)
    st.pos[0] = env.road.cartesian(st.s[0], st.d[0], st.road[0])
    st.heading[0] = env.road.heading[st.road[0]]
    st.hazard_onset[0] = 0.0  # the HAZV brakes, and so stands
    assert n == 5
    return env


def _pass_the_standing_car(env, steps: int = 120) -> tuple[bool, int]:
    """(CAV 0 passed the standing car, its safe-set exits), driving: a left lane change when
    safe, else the firmest safe throttle, keep lane, brake."""
    _, info = env.current()
    order = [CHANGE_LANE_LEFT, *reversed(range(FIRST_THROTTLE, env.num_actions))]
    order += [KEEP_LANE_SPEED, BRAKE]
    exits = 0
    for _ in range(steps):
        safe = info["safe_actions"][0]
        act = torch.full((1, env.num_agents), KEEP_LANE_SPEED)
        act[0, 1:] = torch.where(safe[1:].any(-1), safe[1:].long().argmax(-1), env.emergency_stop)
        picks = [k for k in order if bool(safe[0, k])]
        act[0, 0] = picks[0] if picks else env.emergency_stop
        _, _, _, term, trunc, info = env.step(act)
        assert not bool(term[0] | trunc[0]), "the episode ended"
        exits += int(info["safe_set_exits"][0, 0])
        if float(env.state.s[0, 0]) > float(env.state.s[0, -1]) + env.config.vehicle.length:
            return True, exits
    return False, exits


def test_a_car_stopped_behind_a_standing_one_pulls_out():
    passed, exits = _pass_the_standing_car(_stopped_behind_a_standing_car())
    assert passed
    assert exits == 0


def test_without_the_pull_out_it_stays_behind():
    passed, _ = _pass_the_standing_car(_stopped_behind_a_standing_car(pull_out=False))
    assert not passed


def _behind_standing(gaps: torch.Tensor, **kw):
    """`gaps.shape[0]` highway lanes, in each CAV 0 standing `gaps` [E] (bumper to bumper)
    behind the standing HAZV in lane 0, the other vehicles far ahead in the other lanes."""
    e = gaps.shape[0]
    env = safecav.make("highway", num_envs=e, seed=5, **kw)
    env.reset()
    st, vp = env.state, env.config.vehicle
    s0 = torch.tensor([100.0, 600.0, 700.0, 800.0, 0.0]).expand(e, -1).clone()
    s0[:, -1] = 100.0 + vp.length + gaps
    lane = torch.tensor([0, 1, 2, 1, 0]).expand(e, -1).clone()
    st.s, st.lane, st.target_lane = s0, lane, lane.clone()
    st.speed = torch.tensor([0.0, 25.0, 25.0, 25.0, 0.0]).expand(e, -1).clone()
    st.d = env.road.lane_offset(lane)
    st.pos = env.road.cartesian(st.s, st.d, st.road)
    st.heading = env.road.heading[st.road].clone()
    st.hazard_onset = torch.zeros(e)
    return env


def _left_free_progress(env, front) -> torch.Tensor:
    """CAV 0's free progress to the standing HAZV in the left group's front rows, [E] [m]."""
    left = rows_of_group(front, torch.full((front.gap.shape[1], env.num_agents), 1))
    return (left.gap - left.half)[:, 0, env.num_vehicles - 1]


def contact_errors(gaps: torch.Tensor) -> tuple[int, int, int]:
    """(cars whose predicted free progress exceeds their real progress at contact, cars that
    touched, cars whose path was clear): CAV 0 stands `gaps` [E] (bumper to bumper) behind the
    standing HAZV, one lane each; the shield predicts the free progress of its pull-out to the
    left; then the car drives it without a shield (a left lane change, then keeping its lane
    at the lane change's speed floor, the look-ahead of the prediction) until it touches the
    standing car or has passed it."""
    e = gaps.shape[0]
    env = _behind_standing(gaps)
    obs, _ = env.current()  # (the state was set by hand)
    shield = safecav.safety.Shield.of_env(env)  # (qp_data ignores the mode)
    free = _left_free_progress(env, shield.qp_data(obs)["front"])
    act = torch.full((e, env.num_agents), KEEP_LANE_SPEED)
    act[:, 0] = CHANGE_LANE_LEFT
    touched = torch.zeros(e, dtype=torch.bool)
    contact = torch.full((e,), float("inf"))
    for _ in range(80):
        _, _, _, term, _, info = env.step(act)
        act[:, 0] = KEEP_LANE_SPEED
        crashed = term & ~touched
        if "final_state" in info:
            fs, idx = info["final_state"], info["final_index"]
            hit = crashed[idx] & fs.crashed[:, 0]
            contact[idx[hit]] = fs.s[hit, 0] - 100.0
            touched[idx[hit]] = True
    clear = free >= pullout.CLEAR / 2
    wrong = touched & (free > contact)
    return int(wrong.sum()), int(touched.sum()), int(clear.sum())


def test_the_predicted_pull_out_never_goes_further_than_the_car_can():
    wrong, touched, clear = contact_errors(torch.linspace(0.5, 5.0, 19))
    assert touched > 3 and clear > 3, (touched, clear)
    assert wrong == 0, (wrong, touched)


def test_a_check_with_a_box_narrower_than_the_car_is_caught(monkeypatch):
    # Broken: the swept box 0.3 m narrower than the car on each side, so the corner that
    # touches the standing car is left out.
    monkeypatch.setattr(pullout, "MARGIN", -0.3)
    wrong, touched, _ = contact_errors(torch.linspace(0.5, 5.0, 19))
    assert wrong > 0, touched


def _pull_out_past_a_hidden_lane(**kw):
    """Lane 1: CAV 0 standing 4 m behind the standing HAZV, the UCV standing right behind it
    (its view behind shadowed); CAV 1 coming up lane 0 at 20 m/s, 30 m back, hidden from CAV 0
    by the UCV; no communication."""
    env = safecav.make("highway", num_envs=1, seed=5, shield="mask", comm=False, **kw)
    env.reset()
    st, vp = env.state, env.config.vehicle
    s = torch.tensor([200.0, 170.0, 700.0, 192.0, 200.0 + vp.length + 4.0])
    lane = torch.tensor([1, 0, 2, 1, 1])
    st.s[0], st.lane[0], st.target_lane[0] = s, lane, lane
    st.speed[0] = torch.tensor([0.0, 20.0, 25.0, 0.0, 0.0])
    st.d[0] = env.road.lane_offset(lane)
    st.pos[0] = env.road.cartesian(st.s[0], st.d[0], st.road[0])
    st.heading[0] = env.road.heading[st.road[0]]
    st.hazard_onset[0] = 0.0
    obs, info = env.current()
    assert not bool(obs["known"][0, 0, 1]), "CAV 1 should be hidden from CAV 0"
    return info


def test_a_pull_out_leaves_room_for_a_car_hidden_behind():
    # The right lane behind is hidden by the car behind: a vehicle up to the road's speed may
    # be coming, so the pull-out to the right waits; to the left (lane 2, empty and seen) it
    # may go. Without the assumed hidden vehicle the shield lets CAV 0 cut in front of CAV 1.
    info = _pull_out_past_a_hidden_lane()
    safe = info["safe_actions"][0, 0]
    assert not bool(safe[CHANGE_LANE_RIGHT])
    blind = _pull_out_past_a_hidden_lane(hidden_speed=None)
    assert bool(blind["safe_actions"][0, 0, CHANGE_LANE_RIGHT])


def _reference_progress(x, y, heading, d, s, road_id, target_lane, other, speed, road, vp, cp):
    """The pull-out's free progress by its definition, pose by pose: test each pose against the
    standing car as the path reaches it, the progress of the pose before the first contact."""
    from safecav.sim.collision import pair_overlap
    from safecav.sim.control import pure_pursuit_steering
    from safecav.sim.vehicle import bicycle_step

    ox, oy, oh, ol, ow, os, od = other
    one = torch.ones_like(x)
    half = (
        0.5 * (one * (vp.length + 2 * pullout.MARGIN)),
        0.5 * (one * (vp.width + 2 * pullout.MARGIN)),
    )
    standing = (torch.cos(oh), torch.sin(oh), ol / 2, ow / 2)
    frenet = road.frame(road_id).frenet
    px, py, psi, dd = x, y, heading, d
    free, reached = torch.full_like(x, pullout.CLEAR), s.clone()
    touched = torch.zeros_like(x, dtype=torch.bool)
    s_now, _ = frenet(px, py)
    for _ in range(int(round(pullout.LENGTH / pullout.STEP)) + 1):
        hit = pair_overlap(ox - px, oy - py, (torch.cos(psi), torch.sin(psi), *half), standing)
        free = torch.where(hit & ~touched, reached - s, free)
        touched = touched | hit
        reached = torch.where(touched, reached, s_now)
        steer = pure_pursuit_steering(road, vp, cp, road_id, dd, psi, speed, target_lane)
        px, py, psi, _ = bicycle_step(
            vp, px, py, psi, one, torch.zeros_like(x), steer, pullout.STEP
        )
        s_now, dd = frenet(px, py)
    rel = psi - road.heading[road_id]
    reach = 0.5 * (vp.length * rel.sin().abs() + vp.width * rel.cos().abs())
    beside = (dd - od).abs() < reach + 0.5 * ow + pullout.MARGIN
    behind = s_now - 0.5 * vp.length < os + 0.5 * ol + pullout.MARGIN
    return torch.where(~touched & beside & behind, s_now - s, free).clamp(min=0.0)


def test_the_batched_path_check_matches_the_pose_by_pose_definition():
    # Egos at random gaps, offsets, headings and speeds behind a standing car in lane 0, each
    # pulling out to lane 1 (or, for a third of them, staying: they touch it).
    env = safecav.make("highway", num_envs=1, seed=5)
    road, vp, cp = env.road, env.config.vehicle, env.config.control
    gen = torch.Generator().manual_seed(11)
    e = 300
    u = torch.rand(6, e, generator=gen)
    road_id = torch.zeros(e, dtype=torch.long)
    s = 100.0 + 10.0 * u[0]
    d = road.lane_offset(torch.zeros(e, dtype=torch.long)) + 1.5 * (u[1] - 0.5)
    heading = road.heading[road_id] + 0.4 * (u[2] - 0.5)
    x, y = road.frame(road_id).cartesian(s, d)
    speed = 15.0 * u[3]
    s_o = s + vp.length + 8.0 * u[4]
    d_o = road.lane_offset(torch.zeros(e, dtype=torch.long))
    ox, oy = road.frame(road_id).cartesian(s_o, d_o)
    other = (
        ox,
        oy,
        road.heading[road_id],
        torch.full_like(x, vp.length),
        torch.full_like(x, vp.width),
        s_o,
        d_o,
    )
    target = (u[5] > 1 / 3).long().unsqueeze(0)  # [G = 1, E]
    args = (x, y, heading, d, s, road_id, target, other, speed, road, vp, cp)
    got = pullout.pull_out_progress(*args)
    want = _reference_progress(*args[:6], target[0], *args[7:])
    assert got.shape == (1, e)
    touched = want < pullout.CLEAR
    assert 30 < int(touched.sum()) < e - 30  # both kinds of path are checked
    assert torch.equal(got[0], want)


@requires_compiler
def test_the_compiled_verdict_follows_the_pull_out_path_where_one_is_needed():
    """CAVs stopped 0.5-5 m behind a standing car (the pull-out's case): the compiled verdict,
    which follows pull-out paths only for the agents that need one (a data-dependent count
    inside its graph), gives the eager verdict and the same rows, and some of those paths touch
    the standing car (a finite free progress), so the paths decide the rows."""
    gaps = torch.linspace(0.5, 5.0, 8)
    results = {}
    for name, kw in (("eager", {}), ("compiled", {"compile": True})):
        env = _behind_standing(gaps, shield="mask", **kw)
        _, info = env.current()  # (the state was set by hand)
        results[name] = info["shield"]
    se, sc = results["eager"], results["compiled"]
    free = _left_free_progress(env, se.rows[0])
    assert bool((free < pullout.CLEAR / 2).any()) and bool((free >= pullout.CLEAR / 2).any())
    torch.testing.assert_close(_left_free_progress(env, sc.rows[0]), free, rtol=1e-5, atol=1e-4)
    for field in ("feasible", "safe", "nominal_safe", "binding", "emergency"):
        assert torch.equal(getattr(sc, field), getattr(se, field)), field
    torch.testing.assert_close(sc.u, se.u, rtol=1e-5, atol=1e-5, equal_nan=True)
    for block_c, block_e in zip(sc.rows, se.rows, strict=True):
        torch.testing.assert_close(block_c.gap, block_e.gap, rtol=1e-5, atol=1e-4)

"""Vehicle physics against closed-form answers."""

import dataclasses
import math

import pytest
import torch

import safecav
from safecav.sim.actions import CHANGE_LANE_LEFT, KEEP_LANE_SPEED
from safecav.sim.road import RoadMap
from safecav.sim.vehicle import (
    VehicleParams,
    bicycle_step,
    powertrain_accel,
    throttle_brake_for,
)

P = VehicleParams()
H = 0.05


def _run(p, v0, accel, steer, steps, h=H):
    x = torch.zeros(1, dtype=torch.float64)
    y = torch.zeros(1, dtype=torch.float64)
    psi = torch.zeros(1, dtype=torch.float64)
    v = torch.full((1,), v0, dtype=torch.float64)
    xs = []
    for _ in range(steps):
        a = accel(v) if callable(accel) else torch.full((1,), accel, dtype=torch.float64)
        x, y, psi, v = bicycle_step(
            p, x, y, psi, v, a, torch.full((1,), steer, dtype=torch.float64), h
        )
        xs.append((float(x), float(y), float(psi), float(v)))
    return xs


def test_constant_speed_20_mps_for_2_s_gives_40_m():
    x, y, psi, v = _run(P, 20.0, 0.0, 0.0, int(2.0 / H))[-1]
    assert x == pytest.approx(40.0, abs=1e-9)
    assert y == pytest.approx(0.0, abs=1e-12) and v == pytest.approx(20.0)


def test_constant_acceleration_matches_closed_form():
    # Explicit Euler: x_n = v0 n h + a h^2 n (n - 1) / 2; continuous limit v0 T + a T^2 / 2.
    v0, a, n = 10.0, 2.0, 60
    x, _, _, v = _run(P, v0, a, 0.0, n)[-1]
    assert x == pytest.approx(v0 * n * H + a * H * H * n * (n - 1) / 2, rel=1e-12)
    assert v == pytest.approx(v0 + a * n * H, rel=1e-12)
    t = n * H
    assert x == pytest.approx(v0 * t + a * t * t / 2, abs=a * t * H / 2 + 1e-9)


def test_full_brake_stopping_distance():
    p = dataclasses.replace(P, rolling_resistance=0.0, air_drag=0.0)
    v0 = 25.0

    def brake(v):
        return powertrain_accel(p, v, torch.zeros_like(v), torch.ones_like(v))

    traj = _run(p, v0, brake, 0.0, 200)
    stop = next(i for i, s in enumerate(traj) if s[3] == 0.0)
    x_stop = traj[stop][0]
    expected = v0 * v0 / (2 * p.max_brake_decel)  # 52.08 m
    assert x_stop == pytest.approx(expected, abs=v0 * H)  # Euler adds at most v0 h
    assert traj[-1][0] == pytest.approx(x_stop)  # no reverse once stopped
    assert (stop + 1) * H == pytest.approx(v0 / p.max_brake_decel, abs=H)


def test_circle_at_fixed_steering():
    delta, v = 0.2, 8.0
    beta = math.atan(P.rear_axle_to_cg / P.wheelbase * math.tan(delta))
    radius = P.rear_axle_to_cg / math.sin(beta)
    h = 0.001
    period = 2 * math.pi * radius / v
    traj = _run(P, v, 0.0, delta, int(round(period / h)), h=h)
    # Centre of the circle: perpendicular to the velocity direction (psi + beta) at the start.
    cx, cy = -radius * math.sin(beta), radius * math.cos(beta)
    for x, y, _, _ in traj[:: len(traj) // 20]:
        assert math.hypot(x - cx, y - cy) == pytest.approx(radius, rel=2e-3)
    x_end, y_end, psi_end, _ = traj[-1]
    assert math.hypot(x_end, y_end) < 0.01 * radius
    assert psi_end == pytest.approx(2 * math.pi, rel=1e-2)


def test_powertrain_inverse_and_limits():
    speed = torch.linspace(0.5, 40.0, 50)
    for target in (-5.0, -1.0, 0.0, 0.5, 1.5):
        accel = torch.full_like(speed, target)
        thr, brk = throttle_brake_for(P, speed, accel)
        assert ((thr == 0) | (brk == 0)).all()
        reachable = accel <= powertrain_accel(
            P, speed, torch.ones_like(speed), torch.zeros_like(speed)
        )
        got = powertrain_accel(P, speed, thr, brk)
        assert torch.allclose(got[reachable], accel[reachable], atol=1e-4)
    stopped = torch.zeros(3)
    a = powertrain_accel(P, stopped, torch.zeros(3), torch.ones(3))
    assert (a == 0).all(), "a stopped car must not roll backwards under brake"


def test_engine_force_falls_with_speed():
    one = torch.ones(2)
    slow, fast = powertrain_accel(P, torch.tensor([5.0, 30.0]), one, 0 * one)
    assert slow > fast > 0


@pytest.mark.parametrize("name", ["highway-normal", "intersection-normal"])
def test_lane_change_takes_two_to_four_seconds(name):
    env = safecav.make(name, num_envs=16, seed=3)
    _, info = env.reset()
    ego_lane = env.state.lane[:, 0].clone()
    left = info["available_actions"][:, 0, CHANGE_LANE_LEFT]
    assert left.any()
    actions = torch.full((16, env.num_agents), KEEP_LANE_SPEED, dtype=torch.long)
    actions[:, 0] = torch.where(left, CHANGE_LANE_LEFT, KEEP_LANE_SPEED)
    env.step(actions)
    target_d = env.road.lane_offset(ego_lane + 1)
    settle = torch.full((16,), math.nan)
    alive = torch.ones(16, dtype=torch.bool)
    zeros = torch.zeros_like(actions)
    for t in range(1, 80):
        st = env.state
        alive &= ~st.crashed[:, 0] & (st.step > 0)
        done = ((st.d[:, 0] - target_d).abs() < 0.2) & torch.isnan(settle) & alive
        settle[done] = t * env.config.dt
        env.step(zeros)
    checked = left & ~torch.isnan(settle)
    assert checked.sum() >= 3
    assert ((settle[checked] >= 2.0) & (settle[checked] <= 4.0)).all(), settle[checked]


def test_the_frenet_frame_has_closed_form_answers():
    """A road from (10, 5) pointing up (+y): its left normal is -x, so the point 2 m along it
    and 3.5 m to its left is (6.5, 7); the frame's components broadcast against points."""
    road = RoadMap(
        origin=torch.tensor([[0.0, 0.0], [10.0, 5.0]]),
        direction=torch.tensor([[1.0, 0.0], [0.0, 1.0]]),
        num_lanes=torch.tensor([2, 2]),
        length=torch.tensor([100.0, 100.0]),
        lane_width=3.5,
    )
    frame = road.frame(torch.tensor([[1]]))  # [1, 1]
    x, y = frame.cartesian(torch.tensor([[2.0, 4.0]]), torch.tensor([[3.5], [0.0]]))  # [2, 2]
    assert torch.equal(x, torch.tensor([[6.5, 6.5], [10.0, 10.0]]))
    assert torch.equal(y, torch.tensor([[7.0, 9.0], [7.0, 9.0]]))
    s, d = road.frenet(torch.tensor([[6.5, 7.0]]), torch.tensor([1]))
    assert torch.equal(s, torch.tensor([2.0])) and torch.equal(d, torch.tensor([3.5]))
    assert torch.equal(road.cartesian(s, d, torch.tensor([1])), torch.tensor([[6.5, 7.0]]))

"""safecav's kinematic bicycle model against highway-env's `Vehicle.step`, step by step.

highway-env (`highway_env.vehicle.kinematics.Vehicle`) integrates the same model by explicit
Euler: beta = atan(tan(delta) / 2), position += v [cos(psi + beta), sin(psi + beta)] dt with the
old speed and heading, psi += v sin(beta) / (LENGTH / 2) dt, v += a dt. Its wheelbase is the body
length and the centre of gravity sits half-way, so safecav's `VehicleParams` is set to
wheelbase = LENGTH and rear_axle_to_cg = LENGTH / 2. Steering is limited to highway-env's own
`ControlledVehicle.MAX_STEERING_ANGLE`; the raw `Vehicle` does not clamp, so the reference
input is clipped the way `ControlledVehicle` clips its steering command.

Known, untested differences (safecav's choices, not bugs of this comparison): safecav has no
reverse (speed is clamped at 0; highway-env allows MIN_SPEED = -40 m/s), no MAX_SPEED clip
(highway-env pulls speed back to 40 m/s), and a crashed safecav vehicle stops at once where
highway-env's brakes with a = -v. The inputs here keep speed inside (0, MAX_SPEED) and the
test asserts that highway-env's `clip_actions` left every input untouched.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from safecav.sim.vehicle import VehicleParams, bicycle_step

highway_env = pytest.importorskip("highway_env")
from highway_env.road.road import Road, RoadNetwork  # noqa: E402
from highway_env.vehicle.controller import ControlledVehicle  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

DT = 0.05  # physics sub-step of both simulators here [s]
STEPS = 400  # 20 s of simulated driving per sequence
MAX_STEER = float(ControlledVehicle.MAX_STEERING_ANGLE)  # highway-env's steering limit [rad]


def reference_params() -> VehicleParams:
    """safecav vehicle constants with highway-env's geometry and steering limit."""
    return dataclasses.replace(
        VehicleParams(),
        length=Vehicle.LENGTH,
        width=Vehicle.WIDTH,
        wheelbase=Vehicle.LENGTH,
        rear_axle_to_cg=Vehicle.LENGTH / 2,
        max_steering=MAX_STEER,
    )


def make_sequences() -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Input sequences: name -> (acceleration [T] m/s^2, steering [T] rad, initial speed m/s)."""
    t = np.arange(STEPS) * DT
    rng = np.random.default_rng(1234)
    seqs = {
        "straight_throttle": (np.full(STEPS, 0.8), np.zeros(STEPS), 15.0),
        "constant_turn": (np.full(STEPS, 0.4), np.full(STEPS, 0.05), 20.0),
        "braking_turn": (np.full(STEPS, -0.9), np.full(STEPS, -0.2), 22.0),
        "sinusoidal": (
            0.5 * np.cos(2 * np.pi * t / 7.0),
            0.15 * np.sin(2 * np.pi * t / 4.0),
            25.0,
        ),
        "random": (rng.uniform(-3.0, 3.0, STEPS), rng.uniform(-0.3, 0.3, STEPS), 20.0),
        # slow and beyond the steering limit: tests the clamp and large sideslip angles
        "saturated_steering": (
            rng.uniform(-0.5, 0.5, STEPS),
            1.4 * np.sign(np.sin(2 * np.pi * t / 3.0)),
            6.0,
        ),
    }
    return seqs


def run_highway_env(
    accel: np.ndarray, steer: np.ndarray, x0: float, y0: float, psi0: float, v0: float
) -> np.ndarray:
    """highway-env trajectory, rows (x, y, heading, speed) after each step: [T, 4]."""
    road = Road(
        network=RoadNetwork.straight_road_network(),
        np_random=np.random.RandomState(0),
        record_history=False,
    )
    veh = Vehicle(road, [x0, y0], heading=psi0, speed=v0)
    road.vehicles.append(veh)
    out = np.empty((len(accel), 4))
    for i, (a, d) in enumerate(zip(accel, steer, strict=True)):
        cmd = {"acceleration": float(a), "steering": float(np.clip(d, -MAX_STEER, MAX_STEER))}
        veh.action = dict(cmd)
        veh.step(DT)
        # clip_actions rewrites veh.action in place when a speed limit or a crash interferes
        assert veh.action == cmd, f"highway-env clipped the input at step {i}: {veh.action}"
        assert not veh.crashed
        out[i] = (veh.position[0], veh.position[1], veh.heading, veh.speed)
    return out


def run_safecav(
    p: VehicleParams,
    accel: np.ndarray,  # [T, S]
    steer: np.ndarray,  # [T, S]
    init: np.ndarray,  # [S, 4] (x, y, heading, speed)
    dtype: torch.dtype,
) -> np.ndarray:
    """safecav trajectories of S sequences driven as one batch: [T, S, 4]."""
    x, y, psi, v = (torch.tensor(init[:, j], dtype=dtype) for j in range(4))
    a_t = torch.tensor(accel, dtype=dtype)
    d_t = torch.tensor(steer, dtype=dtype)
    out = np.empty((accel.shape[0], accel.shape[1], 4))
    for i in range(accel.shape[0]):  # time loop; vehicles are batched
        x, y, psi, v = bicycle_step(p, x, y, psi, v, a_t[i], d_t[i], DT)
        out[i] = torch.stack([x, y, psi, v], -1).double().numpy()
    return out


@pytest.fixture(scope="module")
def trajectories():
    """Both simulators over every sequence: names, safecav float64 and float32, reference."""
    seqs = make_sequences()
    names = list(seqs)
    accel = np.stack([seqs[n][0] for n in names], 1)  # [T, S]
    steer = np.stack([seqs[n][1] for n in names], 1)  # [T, S]
    # start off the x axis with a non-zero heading so that no term vanishes by symmetry
    init = np.array(
        [[50.0 + 10 * k, 4.0 + 0.3 * k, 0.1 * k - 0.2, seqs[n][2]] for k, n in enumerate(names)]
    )  # [S, 4]
    ref = np.stack(
        [run_highway_env(accel[:, k], steer[:, k], *init[k]) for k in range(len(names))], 1
    )  # [T, S, 4]
    p = reference_params()
    ours64 = run_safecav(p, accel, steer, init, torch.float64)
    ours32 = run_safecav(p, accel, steer, init, torch.float32)
    return names, ours64, ours32, ref


def test_sequences_stay_in_the_comparable_regime(trajectories):
    names, _, _, ref = trajectories
    speed = ref[..., 3]  # [T, S]
    assert speed.min() > 0.5, (
        "a sequence reached standstill, where safecav clamps and highway-env reverses"
    )
    assert speed.max() < Vehicle.MAX_SPEED
    # every sequence must exercise the lateral model, except the straight one
    turned = np.abs(ref[:, :, 2] - ref[:1, :, 2]).max(0)  # [S]
    assert all(turned[k] > 0.05 for k, n in enumerate(names) if n != "straight_throttle")


def test_float64_matches_highway_env_step_by_step(trajectories):
    names, ours, _, ref = trajectories
    for k, name in enumerate(names):
        pos_err = np.abs(ours[:, k, :2] - ref[:, k, :2]).max()
        psi_err = np.abs(ours[:, k, 2] - ref[:, k, 2]).max()
        v_err = np.abs(ours[:, k, 3] - ref[:, k, 3]).max()
        assert pos_err < 1e-9, f"{name}: position differs by {pos_err:.3e} m"
        assert psi_err < 1e-11, f"{name}: heading differs by {psi_err:.3e} rad"
        assert v_err < 1e-11, f"{name}: speed differs by {v_err:.3e} m/s"


def test_float32_tracks_highway_env_within_rounding(trajectories):
    names, _, ours, ref = trajectories
    for k, name in enumerate(names):
        # float32 resolves ~3e-5 m at 500 m and ~2e-6 m/s at 30 m/s; adding a*dt rounds the same
        # way every step, so speed drifts ~T * 1e-6 and position by its time integral
        pos_err = np.abs(ours[:, k, :2] - ref[:, k, :2]).max()
        psi_err = np.abs(ours[:, k, 2] - ref[:, k, 2]).max()
        v_err = np.abs(ours[:, k, 3] - ref[:, k, 3]).max()
        assert pos_err < 1e-2, f"{name}: position differs by {pos_err:.3e} m"
        assert psi_err < 1e-4, f"{name}: heading differs by {psi_err:.3e} rad"
        assert v_err < 1e-3, f"{name}: speed differs by {v_err:.3e} m/s"


def test_geometry_changes_the_trajectory():
    """The comparison is sensitive: safecav's default geometry must not match highway-env's."""
    seqs = make_sequences()
    accel, steer, v0 = seqs["constant_turn"]
    init = np.array([[0.0, 0.0, 0.0, v0]])
    ref = run_highway_env(accel, steer, *init[0])
    ours = run_safecav(VehicleParams(), accel[:, None], steer[:, None], init, torch.float64)
    assert np.abs(ours[:, 0, :2] - ref[:, :2]).max() > 1.0


def test_one_step_closed_form():
    """A single step from a known state equals the hand-written Euler update."""
    p = reference_params()
    x, y, psi, v, a, delta = 1.0, -2.0, 0.3, 12.0, 1.5, 0.25
    beta = math.atan(0.5 * math.tan(delta))
    expect = (
        x + v * math.cos(psi + beta) * DT,
        y + v * math.sin(psi + beta) * DT,
        psi + v * math.sin(beta) / (Vehicle.LENGTH / 2) * DT,
        v + a * DT,
    )
    ref = run_highway_env(np.array([a]), np.array([delta]), x, y, psi, v)[0]
    got = run_safecav(
        p, np.array([[a]]), np.array([[delta]]), np.array([[x, y, psi, v]]), torch.float64
    )[0, 0]
    np.testing.assert_allclose(ref, expect, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-12)

"""Going first at a crossing: the "clear" rows against a car that never brakes.

The paper's rear barrier lets the ego go first when the crossing car could still brake behind
it. A red-light runner never brakes. The default rows (`ShieldConfig.crossing_rear="clear"`)
let the ego go first only if it leaves the other's path before the other, at full throttle,
could reach it. Checked here as the property it states, against a plain step-by-step
simulation, and in closed loop on the episodes where the paper's barrier let the runner hit a
shielded CAV.
"""

from __future__ import annotations

import dataclasses

import torch

import safecav
from safecav.experiments.evaluate import run_episodes
from safecav.policies.reference import random_policy
from safecav.safety.context import predict
from safecav.safety.junction import clearing_rows
from safecav.sim.features import EGO
from safecav.sim.vehicle import powertrain_accel


def _plain_time_to_cover(dist, v, accel_of, dt, substeps, first_u=None, horizon=30.0):
    """Time [s] a car needs to cover `dist` [m] from speed `v`, moving as the simulator moves
    it (explicit Euler sub-steps, position with the old speed), at `first_u` for the first
    decision step and then at `accel_of(v)` [m/s^2]; inf beyond `horizon`."""
    h = dt / substeps
    t, x = 0.0, 0.0
    while t < horizon:
        u = first_u if (first_u is not None and t < dt - 1e-9) else accel_of(v)
        x += v * h
        v = max(v + u * h, 0.0)
        t += h
        if x >= dist:
            return t
    return float("inf")


def _violations(overstate: float = 1.0) -> tuple[int, int, torch.Tensor, torch.Tensor, float]:
    """Random states through `clearing_rows`, each checked against the plain simulation at
    the least control the row accepts: (states where the other reaches the ego's path first,
    states checked, the least controls u_min [n], the barriers now h [n], a_e). The rows'
    backup acceleration is `overstate` times the one the ego really keeps."""
    env = safecav.make("intersection", num_envs=1, seed=1_000_000, shield="mask")
    shield = env.shield
    st = shield._setting()
    a_e = float(st.clear_accel[0])
    st = dataclasses.replace(st, clear_accel=st.clear_accel * overstate)
    vp, p = env.config.vehicle, shield.params
    n = 400
    gen = torch.Generator().manual_seed(3)
    v = 2.0 + 14.0 * torch.rand(n, generator=gen)
    remaining = 5.0 + 30.0 * torch.rand(n, generator=gen)
    reach = 5.0 + 60.0 * torch.rand(n, generator=gen)
    v_o = 16.0 * torch.rand(n, generator=gen)
    obs = {"ego": torch.zeros(n, 1, len(EGO))}
    obs["ego"][:, 0, EGO["speed"]] = v
    obs["ego"][:, 0, EGO["road"]] = 0.0
    a_o = powertrain_accel(vp, v_o, torch.ones_like(v_o), torch.zeros_like(v_o))
    travel_o, vn_o = predict(v_o, a_o, p.dt, st.substeps)

    def col(x):  # [n] -> [1, B=n, A=1, J=1]
        return x.view(1, n, 1, 1)

    rows, h = clearing_rows(
        col(remaining),
        col(reach),
        col(reach - travel_o),
        col(v_o),
        col(vn_o),
        torch.zeros(1, n, 1, 1),
        obs,
        st,
    )
    # The gap barrier of a rear row: v dt + kappa u dt^2 >= travel - (gap - half - D).
    need = (rows.travel - (rows.gap - rows.half - p.buffer)).view(n)
    u_min = (need - v * p.dt) / (p.kappa * p.dt**2)
    full = powertrain_accel(vp, v, torch.ones_like(v), torch.zeros_like(v))

    def throttle(speed: float) -> float:
        s = torch.tensor([speed])
        return float(powertrain_accel(vp, s, torch.ones(1), torch.zeros(1)))

    bad = checked = 0
    for i in range(n):  # the plain reference, one state at a time
        if not float(u_min[i]) <= float(full[i]):
            continue  # no control clears: the row is infeasible, nothing to check
        u = max(float(u_min[i]), -float(v[i]) / p.dt) + 1e-3
        t_ego = _plain_time_to_cover(
            float(remaining[i]), float(v[i]), lambda _v: a_e, p.dt, st.substeps, first_u=u
        )
        # `reach` keeps the buffer D from the ego's path: the other's front enters the ego's
        # lane strip only after reach + D; both cars move on the simulator's sub-steps.
        t_other = _plain_time_to_cover(
            float(reach[i]) + p.buffer, float(v_o[i]), throttle, p.dt, st.substeps
        )
        bad += int(t_ego >= t_other)
        checked += 1
    return bad, checked, u_min, h.view(n), a_e


def test_clearing_rows_are_sound_against_a_plain_simulation():
    bad, checked, u_min, h, a_e = _violations()
    assert bad == 0 and checked > 100, (bad, checked)
    # The rows are not vacuous: some states need more than holding speed, some clear anyway.
    assert bool((u_min > 0.5).any()) and bool((u_min < -1.0).any())
    # Their barrier now says whether the ego clears holding its backup from now on.
    assert float(((h >= 0) == (u_min <= a_e + 1e-3)).float().mean()) > 0.9


def test_the_check_catches_rows_that_overstate_the_backup():
    bad, checked, *_ = _violations(overstate=3.0)
    assert bad > 0, (bad, checked)


def _runner_episodes(crossing_rear: str):
    """The shielded random policy on 60 held-out `intersection` episodes where the paper's
    rear barrier let the red-light runner hit a CAV (lane 19, step 43)."""
    env = safecav.make(
        "intersection", num_envs=60, seed=1_000_011, shield="mask", crossing_rear=crossing_rear
    )
    return run_episodes(env, random_policy(env, 1_000_011), 60, progress=False).summary()


def test_cavs_that_go_first_are_not_hit_by_the_red_light_runner():
    assert _runner_episodes("clear")["collision_free_rate"] == 1.0


def test_the_papers_rear_barrier_lets_the_runner_hit():
    assert _runner_episodes("brake")["collision_free_rate"] < 1.0

"""The batched scalar CBF-QP solver against a general QP solver, and its building blocks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import safecav
from safecav.safety import Shield, ShieldConfig, export_qps, solve_interval_qp
from safecav.safety.bands import BandTable, action_bands
from safecav.safety.context import full_brake, full_throttle
from safecav.sim.actions import CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT, KEEP_LANE_SPEED, accel_band
from safecav.sim.vehicle import powertrain_accel

qpsolvers = pytest.importorskip("qpsolvers")
SOLVER = "daqp" if "daqp" in qpsolvers.available_solvers else "clarabel"


def _collect(name: str, steps: int = 120, every: int = 20, b: int = 32) -> dict[str, torch.Tensor]:
    """Exported QPs of states a random policy reaches in `name` (half shielded, half not)."""
    env = safecav.make(name, num_envs=b, seed=3)
    shield = Shield.of_env(env, ShieldConfig())
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(5)
    parts: list[dict[str, torch.Tensor]] = []
    for t in range(steps):
        avail = info["available_actions"]
        res = shield.solve(obs, avail)
        # Half of the lanes follow the shield, so the states include crowded and near-miss ones.
        mask = torch.where(torch.arange(b).view(-1, 1, 1) % 2 == 0, res.safe, avail)
        score = torch.rand(mask.shape, generator=gen).masked_fill(~mask, -1.0)
        stop = score.amax(-1) < 0
        act = torch.where(stop, env.emergency_stop, score.argmax(-1))
        if t % every == every - 1:
            parts.append(export_qps(shield, obs))
        obs, _, _, _, _, info = env.step(act)
    return {k: torch.cat([p[k].flatten(0, 2) for p in parts]) for k in parts[0]}


def _solve_general(p, q, g, h, lb, ub):
    """One QP with qpsolvers, rows with h = +inf dropped; None if infeasible."""
    keep = np.isfinite(h)
    return qpsolvers.solve_qp(
        p,
        q,
        g[keep] if keep.any() else None,
        h[keep] if keep.any() else None,
        lb=lb,
        ub=ub,
        solver=SOLVER,
    )


@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_batched_solver_agrees_with_qpsolvers(name):
    qp = _collect(name)
    n = qp["u"].shape[0]
    assert n >= 1000
    d = {k: v.double().numpy() for k, v in qp.items() if k not in ("feasible", "binding")}
    feasible = qp["feasible"].numpy()
    # The general reference solver on the exported rows: its interval decides what is
    # degenerate (within the tolerances of either solver) and must match the shield.
    ref = solve_interval_qp(
        qp["G"][..., 0].double(),
        qp["h"].double(),
        qp["lb"][:, 0].double(),
        qp["ub"][:, 0].double(),
        -qp["q"][:, 0].double(),
    )
    assert torch.equal(ref.feasible, qp["feasible"])
    width = (ref.upper - ref.lower).numpy()
    skipped = 0
    mismatched = []
    for i in range(n):
        if abs(width[i]) < 1e-5:
            skipped += 1
            continue
        x = _solve_general(d["P"][i], d["q"][i], d["G"][i], d["h"][i], d["lb"][i], d["ub"][i])
        if (x is not None) != bool(feasible[i]):
            mismatched.append((i, "feasibility", x, feasible[i]))
        elif x is not None and abs(float(x[0]) - d["u"][i]) > 1e-4:
            mismatched.append((i, "u", float(x[0]), d["u"][i]))
    assert not mismatched, mismatched[:5]
    assert skipped < 0.02 * n
    # Both outcomes must be exercised, or the comparison says little.
    assert 0.02 * n < feasible.sum() < 0.98 * n


def test_interval_solver_closed_form_cases():
    inf = float("inf")
    # Rows: u <= 1 (g > 0), -u <= 2 (u >= -2); box [-5, 5].
    g = torch.tensor([[1.0, -1.0], [1.0, -1.0], [2.0, 0.0], [0.0, 0.0]])
    h = torch.tensor([[1.0, 2.0], [1.0, 2.0], [1.0, inf], [-1.0, inf]])
    lb = torch.tensor([-5.0, 3.0, -5.0, -1.0])
    ub = torch.tensor([5.0, 4.0, 5.0, 1.0])
    u_nom = torch.tensor([3.0, 3.5, -1.0, 0.0])
    sol = solve_interval_qp(g, h, lb, ub, u_nom)
    assert sol.feasible.tolist() == [True, False, True, False]
    assert sol.u[0].item() == 1.0 and sol.binding[0].item() == 0  # clipped by row 0
    assert torch.isnan(sol.u[1]) and sol.binding[1].item() == 0  # upper row below lb empties it
    assert sol.u[2].item() == -1.0 and sol.binding[2].item() == -1  # inside: nothing binds
    assert sol.binding[3].item() == 0  # a violated constant row 0 * u <= -1
    lo = solve_interval_qp(g[:1, 1:], h[:1, 1:], lb[:1], ub[:1], torch.tensor([-4.0]))
    assert lo.u.item() == -2.0 and lo.binding.item() == 0


def test_fast_bands_and_limits_equal_the_simulator():
    env = safecav.make("highway", num_envs=1)
    vp = env.config.vehicle
    gen = torch.Generator().manual_seed(0)
    crawl = torch.rand(100, generator=gen) * 3.0  # around the lane change's speed floor
    speed = torch.cat(
        [
            torch.zeros(3),
            torch.rand(500, generator=gen) * 45,
            crawl,
            torch.tensor([1e-7, 2e-6, 1.999, 2.0, 60.0]),
        ]
    )
    changing = torch.rand(len(speed), generator=gen) < 0.5
    k1 = env.num_actions + 1
    ids = torch.arange(k1).expand(len(speed), -1)
    for under_way in (None, changing):
        fast = action_bands(BandTable.build(env.actions, vp), vp, speed, under_way)
        arg = None if under_way is None else under_way.unsqueeze(-1)
        ref = accel_band(env.actions, vp, ids, speed.unsqueeze(-1), arg)
        for x, y in zip(fast, ref, strict=True):
            assert torch.equal(x.T, y)
    # Below the floor a lane change accelerates; keeping the lane only while a change is
    # under way.
    low, high, nominal = accel_band(env.actions, vp, ids, speed.unsqueeze(-1), changing[:, None])
    slow = speed < env.config.lane_change_speed
    floor = env.config.lane_change_accel
    for lateral in (CHANGE_LANE_LEFT, CHANGE_LANE_RIGHT):
        assert torch.allclose(nominal[slow, lateral], torch.full_like(speed[slow], floor))
    assert torch.allclose(nominal[slow & changing, KEEP_LANE_SPEED], torch.tensor(floor))
    assert torch.all(nominal[slow & ~changing, KEEP_LANE_SPEED] == 0.0)
    cruising = ~slow & (speed < 30.0)  # (beyond the engine can hold no speed)
    assert torch.all(nominal[cruising, KEEP_LANE_SPEED].abs() < 1e-6)
    held = speed < 40.0
    assert torch.all(high[held] >= nominal[held]) and torch.all(low[held] <= nominal[held])
    # The worst cases of other vehicles are the powertrain's limits at their speed.
    zero, one = torch.zeros_like(speed), torch.ones_like(speed)
    assert torch.equal(full_brake(vp, speed), powertrain_accel(vp, speed, zero, one))
    assert torch.equal(full_throttle(vp, speed), powertrain_accel(vp, speed, one, zero))


def test_export_qps_on_env_shapes_and_conventions():
    env = safecav.make("highway-hard", num_envs=4, seed=0)
    env.reset()
    qp = export_qps(env)
    b, a, k = 4, env.num_agents, env.num_actions
    j = qp["h"].shape[-1]
    assert qp["P"].shape == (b, a, k, 1, 1) and bool((qp["P"] == 1).all())
    assert qp["q"].shape == (b, a, k, 1)
    assert qp["G"].shape == (b, a, k, j, 1)
    assert qp["lb"].shape == qp["ub"].shape == (b, a, k, 1)
    assert qp["feasible"].shape == qp["u"].shape == qp["binding"].shape == (b, a, k)
    unused = ~torch.isfinite(qp["h"])
    assert bool((qp["G"][..., 0][unused] == 0).all())
    assert bool((qp["lb"] <= qp["ub"]).all())
    assert len(Shield.of_env(env, ShieldConfig()).row_labels()) == j
    u = qp["u"][qp["feasible"]]
    assert bool(torch.isfinite(u).all())
    assert bool(torch.isnan(qp["u"][~qp["feasible"]]).all())

"""Executed = verified, safe-set exits and the least-violating fallback."""

from __future__ import annotations

import pytest
import torch

import safecav
from safecav.policies.reference import random_policy
from safecav.safety import shield as shield_module
from safecav.safety.barriers import BarrierParams
from safecav.safety.context import full_brake
from safecav.safety.fallback import least_violating
from safecav.safety.qp import IntervalSolution


def _exits(env, steps: int, seed: int = 3):
    """Safe-set exits of agents that did not emergency-stop, their count, and all exits."""
    obs, info = env.reset()
    policy = random_policy(env, seed)
    policy_exits = decisions = total = 0
    per_episode = torch.zeros(env.num_envs)
    for _ in range(steps):
        act = policy(obs, info)
        obs, *_, info = env.step(act)
        exits = info["safe_set_exits"]
        policy_exits += int((exits & (act != env.emergency_stop)).sum())
        decisions += int((act != env.emergency_stop).sum())
        total += int(exits.sum())
        per_episode += exits.sum(1)
        if "episode" in info:
            lanes = info["episode"]["lane"]
            assert torch.equal(info["episode"]["safe_set_exits"], per_episode[lanes])
            per_episode[lanes] = 0
    return policy_exits, decisions, total


@pytest.mark.parametrize("comm", [True, False])
@pytest.mark.parametrize("name", ["highway-hard", "intersection"])
def test_mask_mode_applies_only_controls_it_verified(name, comm):
    env = safecav.make(name, num_envs=32, seed=5, shield="mask", comm=comm)
    _, info = env.reset()
    res = info["shield"]
    # The safe set is the set whose nominal control (what mask mode carries out) meets every row.
    assert torch.equal(res.safe, res.nominal_safe)
    # Forward invariance, measured on the simulator's real ego motion: outside emergencies no
    # agent leaves its safe set.
    policy_exits, decisions, _ = _exits(env, 60)
    assert decisions > 1000
    assert policy_exits == 0, (policy_exits, decisions)


@pytest.mark.parametrize("name", ["highway-hard", "intersection-normal"])
def test_filter_mode_applies_only_controls_it_verified(name):
    # Filter mode carries out u at the edge of the feasible interval, where a millimetre counts:
    # the pedals hold u as the mean over the physics sub-steps, and the rear rows carry the
    # ego's possible shortfall of progress along its road.
    env = safecav.make(name, num_envs=32, seed=6, shield="filter")
    policy_exits, decisions, _ = _exits(env, 60)
    assert decisions > 1000
    assert policy_exits == 0, (policy_exits, decisions)


def test_a_broken_shield_is_caught_by_the_exit_count(monkeypatch):
    env = safecav.make("highway", num_envs=32, seed=5, shield="mask")
    honest, decisions, _ = _exits(env, 60)

    def accept_everything(rb, lb, ub, u_nom, tol=1e-6):
        ones = torch.ones_like(u_nom, dtype=torch.bool)
        return IntervalSolution(ones, u_nom, torch.full_like(u_nom, -1).long(), lb, ub)

    monkeypatch.setattr(shield_module, "solve_bounds", accept_everything)
    broken = safecav.make("highway", num_envs=32, seed=5, shield="mask")
    caught, broken_decisions, _ = _exits(broken, 60)
    assert caught > 0.01 * broken_decisions, (caught, broken_decisions)
    assert caught > 20 * max(honest, 1)


def test_exits_are_nan_without_a_shield_and_reported_with_one():
    from safecav.experiments.evaluate import run_episodes

    env = safecav.make("highway", num_envs=8, seed=1, horizon=2.0)
    s = run_episodes(env, random_policy(env, 1), 8).summary()
    assert s["safe_set_exits_per_1000_steps"] != s["safe_set_exits_per_1000_steps"]  # nan
    env = safecav.make("highway", num_envs=8, seed=1, horizon=2.0, shield="mask")
    s = run_episodes(env, random_policy(env, 1), 8).summary()
    assert s["safe_set_exits_per_1000_steps"] >= 0.0 and 0.0 <= s["emergency_share"] <= 1.0


def _brute_force(cf, cr, gf, gr, v, lb, ub, p, points=20001):
    """The lexicographic optimum on a fine grid of u (the same linear rows as the fallback):
    front violation no more than at lb, then least rear violation, then the smallest u."""
    from safecav.safety.barriers import band_terms, block_slopes

    slope, t0, delta = band_terms(v, lb, ub, p.dt)
    g_f, g_r, g_gf, g_gr = block_slopes(slope, p)
    cq = p.c2 / (2.0 * p.a_max)
    u = torch.linspace(0.0, 1.0, points, dtype=torch.float64)
    u = lb[:, None] + (ub - lb)[:, None] * u  # [E, P]

    def part(g, h):  # noqa: E306
        return (g[..., None] * u[:, None] - h[..., None]).clamp(min=0.0).sum(1)

    front = part(g_f[:, None].expand_as(cf), cf - (cq * (t0 + delta))[:, None]) + part(
        torch.full_like(gf, g_gf), gf
    )
    rear = part(g_r[:, None].expand_as(cr), cr + (cq * t0)[:, None]) + part(
        torch.full_like(gr, g_gr), gr
    )
    ok = front <= front[:, :1] + 1e-9
    best_rear = torch.where(ok, rear, torch.inf).amin(-1, keepdim=True)
    ok = ok & (rear <= best_rear + 1e-9)
    pick = torch.where(ok, u, torch.inf).amin(-1)
    return pick, (front + rear).gather(-1, ok.to(torch.uint8).argmax(-1, keepdim=True))[:, 0]


def test_least_violating_control_is_the_lexicographic_optimum():
    gen = torch.Generator().manual_seed(0)
    p = BarrierParams(c1=0.5, c2=1.0, buffer=1.0, a_max=6.0, dt=0.1, kappa=0.25)
    e, j = 256, 3
    v = torch.rand(e, generator=gen, dtype=torch.float64) * 25
    lb = torch.clamp(-v / p.dt, min=-6.5)  # as the shield bounds it: speed stays >= 0
    ub = 0.0 * v
    # Terms around the band's scale, so that rows bind anywhere in it or not at all.
    cf, cr, gf, gr = (torch.randn(e, j, generator=gen, dtype=torch.float64) for _ in range(4))
    cf, gf = 0.3 * cf + 0.5, 0.3 * gf + 0.5  # front rows broken at full brake in some cases
    u, violation = least_violating(cf, cr, gf, gr, v, lb, ub, p)
    assert bool(((u >= lb - 1e-9) & (u <= ub + 1e-9)).all())
    ref_u, ref_violation = _brute_force(cf, cr, gf, gr, v, lb, ub, p)
    step = 6.5 / 20000
    assert torch.allclose(u, ref_u, atol=2 * step), float((u - ref_u).abs().max())
    assert torch.allclose(violation, ref_violation, atol=1e-2)
    assert bool((u > lb + 1e-6).any()) and bool((u == lb).any())  # both cases occur
    # Nothing violated: zero, with the firmest braking.
    big = torch.full((1, j), 1e3, dtype=torch.float64)
    u0, v0 = least_violating(big, big, big, big, v[:1], lb[:1], ub[:1], p)
    assert float(v0) == 0.0 and float(u0) == pytest.approx(float(lb[0]))


def test_least_violating_fallback_is_applied_in_an_emergency():
    # Spawned too close (no speed cap at spawn): some CAVs start in an emergency.
    env = safecav.make(
        "highway-hard",
        num_envs=16,
        seed=2,
        comm=False,
        shield="mask",
        fallback="least-violating",
        spawn_reaction=0.0,
    )
    _, info = env.reset()
    res = info["shield"]
    assert bool(res.emergency.any())
    assert bool(torch.isfinite(res.fallback_u[res.emergency]).all())
    assert bool(torch.isnan(res.fallback_u[~res.emergency]).all())
    act = torch.where(res.emergency, env.emergency_stop, res.safe.float().argmax(-1))
    v0 = env.state.speed[:, : env.num_agents].clone()
    env.step(act)
    # Speed follows the chosen control, not a blind full brake (some emergencies coast).
    dv = (env.state.speed[:, : env.num_agents] - v0)[res.emergency]
    planned = res.fallback_u[res.emergency] * env.config.dt
    assert torch.allclose(dv, planned.clamp(min=-v0[res.emergency]), atol=0.02)
    with pytest.raises(safecav.ConfigError, match="fallback"):
        safecav.make("highway", shield="mask", fallback="coast")


def test_least_violating_fallback_brakes_fully_near_crossing_traffic():
    env = safecav.make("intersection", num_envs=32, seed=6, comm=False, shield="mask")
    obs, info = env.reset()
    vp, dt = env.config.vehicle, env.config.dt
    near_seen = 0
    for _ in range(40):
        res = info["shield"]
        data = env.shield.qp_data(obs)
        n = env.shield.same_road_columns
        near = torch.zeros_like(res.emergency)
        for block in ("front", "rear"):
            valid = data[block].valid[..., n:]
            near |= valid.expand(3, *valid.shape[1:])[0].any(-1)
        v = res.speed
        brake = torch.maximum(full_brake(vp, v), -v / dt)
        em = res.emergency
        assert torch.allclose(res.fallback_u[em & near], brake[em & near])
        near_seen += int((em & near).sum())
        safe = info["safe_actions"]
        act = torch.where(safe.any(-1), safe.float().argmax(-1), env.emergency_stop)
        obs, _, _, _, _, info = env.step(act)
    assert near_seen > 0

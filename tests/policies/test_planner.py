"""The planner: a search whose candidate 0 is IDM-MOBIL, run on copies of the env's lanes,
whose actions always lie in the safe set."""

from __future__ import annotations

import pytest
import torch

import safecav
from safecav.config import ConfigError
from safecav.policies import make_policy
from safecav.policies.planner import PlannerBudget, planner_policy

SMALL = PlannerBudget(candidates=3, horizon=6, hold=3, replan=2)


def _env(name: str = "highway", num_envs: int = 2, **kw):
    return safecav.make(name, num_envs=num_envs, seed=1_000_000, shield="mask", **kw)


@pytest.mark.parametrize("name", ["highway-hard", "intersection"])
def test_one_candidate_is_idm_mobil(name):
    """With one candidate there is nothing to choose: the planner drives IDM-MOBIL exactly."""
    env, twin = _env(name), _env(name)
    plan = planner_policy(env, 0, PlannerBudget(candidates=1, horizon=2, hold=1, replan=1))
    idm = make_policy("idm-mobil", twin, 0)
    obs, info = env.reset()
    obs2, info2 = twin.reset()
    for _ in range(12):
        a = plan(obs, info)
        assert torch.equal(a, idm(obs2, info2))
        obs, *_, info = env.step(a)
        obs2, *_, info2 = twin.step(a)


@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_the_planner_acts_in_the_safe_set_and_leaves_the_env_alone(name):
    env = _env(name, v2x_loss=0.3)
    plan = planner_policy(env, 0, SMALL)
    obs, info = env.reset()
    for _ in range(8):
        before = env.snapshot()
        a = plan(obs, info)
        # Searching on copies left the env where it was.
        after = env.snapshot()
        assert torch.equal(before.state.pos, after.state.pos)
        assert torch.equal(before.lane_index, after.lane_index)
        safe = info["safe_actions"]
        chosen = safe.gather(-1, a.clamp(max=env.num_actions - 1).unsqueeze(-1)).squeeze(-1)
        stop = a == env.emergency_stop
        assert bool((chosen | (stop & ~safe.any(-1))).all())
        obs, *_, info = env.step(a)


def test_the_planner_is_deterministic_for_a_seed():
    runs = []
    for _ in range(2):
        env = _env("intersection")
        plan = planner_policy(env, 3, SMALL)
        obs, info = env.reset()
        acts = []
        for _ in range(6):
            acts.append(plan(obs, info))
            obs, *_, info = env.step(acts[-1])
        runs.append(torch.stack(acts))
    assert torch.equal(runs[0], runs[1])


def test_the_planner_finds_better_than_idm_mobil_on_its_model():
    """Two seconds into the episodes (at the start every car is at its speed, and IDM-MOBIL
    is hard to beat), the chosen candidate's imagined return is at least IDM-MOBIL's, and
    somewhere strictly above (the search has something to find)."""
    env = _env("highway", num_envs=4)
    budget = PlannerBudget(candidates=6, horizon=20, hold=5, replan=5)
    obs, info = env.reset()
    drive_env = make_policy("idm-mobil", env, 0)
    for _ in range(20):
        obs, *_, info = env.step(drive_env(obs, info))
    chosen = planner_policy(env, 0, budget)(obs, info)
    idm = make_policy("idm-mobil", env, 0)(obs, info)

    def imagined(first: torch.Tensor) -> torch.Tensor:
        copy = _env("highway", num_envs=4, invalid_action="substitute")
        o, i = copy.restore(env.snapshot())
        drive = make_policy("idm-mobil", copy, 0)
        total = torch.zeros(4)
        running = torch.ones(4, dtype=torch.bool)
        for t in range(budget.horizon):
            a = first if t < budget.hold else drive(o, i)
            o, r, _, term, trunc, i = copy.step(a)
            total += r.sum(-1) * running
            running &= ~(term | trunc)
        return total

    better, base = imagined(chosen), imagined(idm)
    assert bool((better >= base - 1e-3).all())
    assert bool((better > base + 1e-3).any())


def test_the_planner_refuses_what_it_cannot_plan_on():
    with pytest.raises(ConfigError, match="needs the embedded simulator"):
        planner_policy(object(), 0)
    with pytest.raises(ConfigError, match="replan: in"):
        planner_policy(_env(), 0, PlannerBudget(hold=2, replan=3))
    with pytest.raises(ConfigError, match="candidates: at least 1"):
        planner_policy(_env(), 0, PlannerBudget(candidates=0))

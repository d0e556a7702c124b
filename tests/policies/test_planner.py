"""The planner: a search on copies of the env's lanes whose candidate 0 is IDM-MOBIL, whose
model is the simulator itself, and whose actions always lie in the safe set."""

from __future__ import annotations

import pytest
import torch

import safecav
from safecav.config import ConfigError
from safecav.policies import make_policy
from safecav.policies.planner import IDM, Planner, PlannerBudget, planner_policy

SMALL = PlannerBudget(horizon=6, hold=3, replan=2, random_candidates=2)


def _env(name: str = "highway", num_envs: int = 2, **kw):
    return safecav.make(name, num_envs=num_envs, seed=1_000_000, shield="mask", **kw)


@pytest.mark.parametrize("name", ["highway-hard", "intersection"])
def test_candidate_zero_is_idm_mobil_and_its_imagined_return_is_the_simulators(name):
    """The model is the simulator: the all-IDM candidate's imagined return is what IDM-MOBIL
    gets in a copy of the env driven on its own (up to float rounding, the copies sit at other
    places of a larger batch); and every single deviation is searched."""
    env = _env(name)
    planner = Planner(env, 0, PlannerBudget(horizon=15, hold=5, replan=5, random_candidates=1))
    obs, info = env.reset()
    cand, possible = planner.candidates(info["safe_actions"])
    a, k = env.num_agents, env.num_actions
    assert cand.shape == (2, 1 + a * k + 1, a) and bool((cand[:, 0] == IDM).all())
    deviations = cand[0, 1 : 1 + a * k]
    assert bool(((deviations != IDM).sum(-1) == 1).all())  # one agent deviates in each
    assert len({tuple(row.tolist()) for row in deviations}) == a * k  # all of them
    assert bool(possible[:, 0].all())
    imagined = planner.imagined_returns(cand)[:, 0]
    copy = _env(name, invalid_action="substitute")
    o, i = copy.restore(env.snapshot())
    drive = make_policy("idm-mobil", copy, 0)
    total, running = torch.zeros(2), torch.ones(2, dtype=torch.bool)
    for _ in range(15):
        o, r, _, term, trunc, i = copy.step(drive(o, i))
        total += r.sum(-1) * running
        running &= ~(term | trunc)
    assert torch.allclose(imagined, total, rtol=1e-4)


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
    planner = Planner(env, 0, PlannerBudget(horizon=20, hold=5, replan=5, random_candidates=4))
    obs, info = env.reset()
    drive = make_policy("idm-mobil", env, 0)
    for _ in range(20):
        obs, *_, info = env.step(drive(obs, info))
    chosen = planner.search(info["safe_actions"])
    cand = torch.full((4, planner.num_candidates, env.num_agents), IDM)
    cand[:, 0] = chosen
    scores = planner.imagined_returns(cand)
    assert bool((scores[:, 0] >= scores[:, 1]).all())
    assert bool((scores[:, 0] > scores[:, 1] + 1e-3).any())
    assert bool((chosen != IDM).any())


def test_the_planner_refuses_what_it_cannot_plan_on():
    with pytest.raises(ConfigError, match="needs the embedded simulator"):
        planner_policy(object(), 0)
    with pytest.raises(ConfigError, match="replan: in"):
        planner_policy(_env(), 0, PlannerBudget(hold=2, replan=3))
    with pytest.raises(ConfigError, match="random_candidates: at least 0"):
        planner_policy(_env(), 0, PlannerBudget(random_candidates=-1))

"""The PettingZoo wrapper: API compliance, seeding, final observations and input errors."""

from __future__ import annotations

import numpy as np
import pettingzoo
import pytest
import torch
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test

import safecav
from safecav.config import ConfigError
from safecav.envs.pettingzoo_env import SafeCAVParallelEnv
from safecav.sim.actions import KEEP_LANE_SPEED
from safecav.sim.features import EGO

SHORT = 3.0  # horizon [s] that keeps every episode within a few dozen steps


def masked_actions(env, obs, rng: np.random.Generator) -> dict[str, int]:
    """A random available action per live agent."""
    out = {}
    for agent in env.agents:
        choices = np.flatnonzero(obs[agent]["action_mask"])
        out[agent] = int(rng.choice(choices))
    return out


def run_episode(env, seed: int, action_seed: int):
    """Observations, rewards and costs of one episode under seeded random available actions."""
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    while env.agents:
        obs, rew, term, trunc, infos = env.step(masked_actions(env, obs, rng))
        trace.append((obs, rew, {a: i["cost"] for a, i in infos.items()}, term, trunc))
    return trace


def same(x, y) -> bool:
    """Deep equality of nested dicts / tuples of arrays and scalars (NaN equals NaN)."""
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(same(x[k], y[k]) for k in x)
    if isinstance(x, (tuple, list)):
        return len(x) == len(y) and all(same(a, b) for a, b in zip(x, y, strict=True))
    return np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_parallel_api(name):
    env = safecav.parallel_env(name, seed=0, horizon=SHORT)
    parallel_api_test(env, num_cycles=40)


class UnmaskedView(pettingzoo.ParallelEnv):
    """The env with `action_mask` hidden from observations and infos, so that PettingZoo's own
    tests sample from the whole action space (as a mask-unaware library does)."""

    metadata = SafeCAVParallelEnv.metadata

    def __init__(self, env: SafeCAVParallelEnv):
        self.env = env
        self.possible_agents = env.possible_agents
        self.render_mode = None
        self._space = spaces.Dict(
            {k: v for k, v in env.observation_space("cav_0").spaces.items() if k != "action_mask"}
        )

    @property
    def agents(self):
        return self.env.agents

    def observation_space(self, agent):
        return self._space

    def action_space(self, agent):
        return self.env.action_space(agent)

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._strip(obs), self._strip(infos)

    def step(self, actions):
        obs, rew, term, trunc, infos = self.env.step(actions)
        return self._strip(obs), rew, term, trunc, self._strip(infos)

    @staticmethod
    def _strip(per_agent):
        return {a: {k: v for k, v in d.items() if k != "action_mask"} for a, d in per_agent.items()}


@pytest.mark.parametrize("shield", ["off", "mask"])
@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_parallel_seed_test(name, shield):
    # PettingZoo's seed test samples from the unmasked space until the first episode ends (up to
    # 100 cycles): every element of the space must be accepted, and deterministically so.
    parallel_seed_test(lambda: safecav.parallel_env(name, seed=0, shield=shield), num_cycles=100)


@pytest.mark.parametrize("name", ["intersection", "highway-hard"])
def test_parallel_api_unmasked(name):
    env = UnmaskedView(safecav.parallel_env(name, seed=0, shield="mask", horizon=SHORT))
    parallel_api_test(env, num_cycles=200)


@pytest.mark.parametrize("shield", ["off", "mask"])
@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_unmasked_random_rollout_reports_every_substitution(name, shield):
    env = safecav.parallel_env(name, seed=3, shield=shield, horizon=6.0)
    k = env.env.num_actions
    rng = np.random.default_rng(17)
    obs, _ = env.reset(seed=3)
    substituted = kept = episodes = 0
    counted = 0
    for _ in range(400):
        actions = {ag: int(rng.integers(k)) for ag in env.agents}
        masks = {ag: obs[ag]["action_mask"] for ag in env.agents}
        obs, _, _, _, infos = env.step(actions)
        for ag, requested in actions.items():
            info, mask = infos[ag], masks[ag]
            executed = info["executed_action"]
            if mask[requested]:
                assert not info["substituted"] and executed == requested, (ag, requested)
                kept += 1
            else:
                assert info["substituted"] and executed != requested, (ag, requested)
                assert mask[executed], (ag, executed)
                assert executed < k or not mask[:k].any(), (ag, executed)
                substituted += 1
                counted += 1
        if not env.agents:
            episode = next(iter(infos.values()))["episode"]
            assert episode["substitutions"] == counted
            counted, episodes = 0, episodes + 1
            obs, _ = env.reset()
    assert substituted > 0 and kept > 0 and episodes > 0


def test_raise_mode_refuses_actions_outside_the_mask():
    env = safecav.parallel_env("highway", seed=0, invalid_action="raise")
    obs, _ = env.reset(seed=0)
    k = env.env.num_actions
    agent, action = next(
        (a, int(np.flatnonzero(o["action_mask"][:k] == 0)[0]))
        for a, o in obs.items()
        if (o["action_mask"][:k] == 0).any()
    )
    acts = {a: KEEP_LANE_SPEED for a in env.agents}
    acts[agent] = action
    with pytest.raises(ValueError, match="unavailable"):
        env.step(acts)
    with pytest.raises(ValueError, match="invalid_action"):
        safecav.parallel_env("highway", invalid_action="ignore")


@pytest.mark.parametrize("name", ["intersection", "highway-hard"])
def test_spaces_contain_observations(name):
    env = safecav.parallel_env(name, seed=1, horizon=SHORT)
    a = env.env.num_agents
    assert env.possible_agents == [f"cav_{i}" for i in range(a)]
    assert env.action_space("cav_0").n == env.env.num_actions + 1  # EMERGENCY_STOP is K
    assert env.observation_space("cav_0") is env.observation_space("cav_0")
    rng = np.random.default_rng(0)
    obs, infos = env.reset(seed=1)
    steps = 0
    while env.agents:
        for agent, o in obs.items():
            assert env.observation_space(agent).contains(o), agent
            assert o["ego"].dtype == np.float32 and o["action_mask"].dtype == np.int8
        obs, rew, term, trunc, infos = env.step(masked_actions(env, obs, rng))
        steps += 1
        for agent in obs:
            assert isinstance(rew[agent], float) and isinstance(infos[agent]["cost"], float)
            assert np.array_equal(infos[agent]["action_mask"], obs[agent]["action_mask"])
    for agent, o in obs.items():
        assert env.observation_space(agent).contains(o), agent
    episode = infos["cav_0"]["episode"]
    assert episode["length"] == steps
    assert isinstance(episode["collided"], bool) and isinstance(episode["return"], float)


def test_same_seed_same_trajectory_and_different_seed_differs():
    env1 = safecav.parallel_env("highway", seed=0, horizon=SHORT)
    env2 = safecav.parallel_env("highway", seed=0, horizon=SHORT)
    t1 = run_episode(env1, seed=5, action_seed=11)
    t2 = run_episode(env2, seed=5, action_seed=11)
    assert len(t1) > 2
    assert same(t1, t2)
    # The same env replays the episode after reset(seed=5), whatever ran in between.
    env1.reset(seed=9)
    assert same(run_episode(env1, seed=5, action_seed=11), t1)
    t3 = run_episode(env2, seed=6, action_seed=11)
    assert not same(t3[0], t1[0])


def test_reset_without_seed_starts_next_episode():
    env = safecav.parallel_env("intersection", seed=4)
    first, _ = env.reset(seed=4)
    second, _ = env.reset()
    assert not same(first, second)
    again, _ = env.reset(seed=4)
    assert same(again, first)
    # A fresh env's first unseeded reset is its constructor seed's first episode.
    fresh, _ = safecav.parallel_env("intersection", seed=4).reset()
    assert same(fresh, first)


def _first_colliding_seed(name: str) -> int:
    """A seed whose first episode ends in a collision under keep-lane (found, not assumed)."""
    env = safecav.make(name, num_envs=1)
    for seed in range(50):
        env.reset(seed=seed)
        for _ in range(env.config.horizon_steps):
            *_, term, _, _ = env.step(torch.zeros(1, env.num_agents, dtype=torch.long))
            if bool(term.any()):
                return seed
    raise AssertionError("no colliding keep-lane episode in 50 seeds")


@pytest.mark.parametrize(
    ("name", "expect_terminated"), [("intersection", True), ("highway-normal", False)]
)
def test_final_observation_is_terminal_state(name, expect_terminated):
    seed = _first_colliding_seed(name) if expect_terminated else 0
    horizon = 20.0 if expect_terminated else 2.0
    env = safecav.parallel_env(name, seed=seed, horizon=horizon)
    obs, _ = env.reset(seed=seed)
    steps = 0
    while env.agents:
        obs, _, term, trunc, infos = env.step({a: KEEP_LANE_SPEED for a in env.agents})
        steps += 1
    assert all(term.values()) == expect_terminated
    assert all(trunc.values()) != expect_terminated
    assert env.agents == []
    t = obs["cav_0"]["ego"][EGO["time"]]
    assert t == pytest.approx(steps * env.env.config.dt / horizon, rel=1e-4)
    assert t > 0
    assert infos["cav_0"]["episode"]["collided"] == expect_terminated
    with pytest.raises(ValueError, match="reset"):
        env.step({})
    # The batched lane already holds the next episode; the wrapper must not have shown it.
    nxt, _ = env.reset()
    assert nxt["cav_0"]["ego"][EGO["time"]] == 0.0


def test_departed_agent_is_removed_and_others_continue():
    env = safecav.parallel_env("highway-normal", seed=0, horizon=SHORT)
    env.reset(seed=0)
    env.step({a: KEEP_LANE_SPEED for a in env.agents})
    # Stand-in for a CAV leaving the scene (the batched env clears `alive` when it does).
    env.env.state.alive[0, 1] = False
    _, _, term, trunc, _ = env.step({a: KEEP_LANE_SPEED for a in env.agents})
    assert term == {"cav_0": False, "cav_1": True, "cav_2": False}
    assert not any(trunc.values())
    assert env.agents == ["cav_0", "cav_2"]
    obs, *_ = env.step({"cav_0": KEEP_LANE_SPEED, "cav_2": KEEP_LANE_SPEED})
    assert sorted(obs) == ["cav_0", "cav_2"]
    with pytest.raises(ValueError, match="cav_1"):
        env.step({a: KEEP_LANE_SPEED for a in env.possible_agents})


def test_unknown_scenario_lists_names():
    with pytest.raises(ConfigError) as err:
        safecav.parallel_env("motorway")
    for name in safecav.SCENARIO_NAMES:
        assert name in str(err.value)


def test_bad_actions_raise():
    env = safecav.parallel_env("highway", seed=0)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="missing.*cav_2"):
        env.step({"cav_0": KEEP_LANE_SPEED, "cav_1": KEEP_LANE_SPEED})
    with pytest.raises(ValueError, match="integer"):
        env.step({a: 0.5 for a in env.agents})
    with pytest.raises(ValueError, match="unknown agent"):
        env.action_space("cav_9")
    with pytest.raises(ValueError, match="0..6"):
        env.step({a: 99 for a in env.agents})


def test_shielded_env_masks_unsafe_actions():
    env = safecav.parallel_env("highway", seed=1, shield="mask", horizon=3.0)
    parallel_api_test(env, num_cycles=40)
    obs, infos = env.reset(seed=1)
    safe = env.env.current()[1]["safe_actions"][0]
    k = env.env.num_actions
    for i, agent in enumerate(env.possible_agents):
        assert (obs[agent]["action_mask"][:k] == safe[i].numpy()).all()
        assert obs[agent]["action_mask"][k] == int(not safe[i].any())


@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_shielded_masks_are_never_empty_and_sampling_from_them_is_never_substituted(name):
    """Issue 31: a live agent with no safe action used to get an all-zero mask (its only
    action, the emergency stop, lay outside Discrete(K)). Now the stop is action K of
    Discrete(K+1) and is allowed exactly where nothing else is (that such masks occur is
    tests/envs/test_action_mask.py's)."""
    env = safecav.parallel_env(name, seed=5, shield="mask", horizon=8.0)
    k = env.env.num_actions
    assert env.action_space("cav_0") == spaces.Discrete(k + 1)
    rng = np.random.default_rng(11)
    obs, _ = env.reset(seed=5)
    for _ in range(300):
        for agent in env.agents:
            mask = obs[agent]["action_mask"]
            assert mask.shape == (k + 1,) and mask.any(), (agent, mask)
            assert mask[k] == int(not mask[:k].any()), (agent, mask)
            assert env.observation_space(agent)["action_mask"].contains(mask)
        actions = masked_actions(env, obs, rng)
        obs, _, _, _, infos = env.step(actions)
        for agent, requested in actions.items():
            assert not infos[agent]["substituted"], (agent, requested)
            assert infos[agent]["executed_action"] == requested
        if not env.agents:
            obs, _ = env.reset()


def test_rgb_array_render_draws_the_current_scene():
    env = safecav.parallel_env("highway", seed=0, render_mode="rgb_array", horizon=SHORT)
    assert "rgb_array" in env.metadata["render_modes"]
    env.reset(seed=0)
    first = env.render()
    assert isinstance(first, np.ndarray) and first.dtype == np.uint8
    assert first.ndim == 3 and first.shape[2] == 3 and min(first.shape[:2]) > 100
    cav = np.array([44, 160, 44], dtype=np.uint8)  # COLOR_CAV #2ca02c: the CAVs are drawn
    assert (first == cav).all(-1).sum() > 50 * env.env.num_agents
    assert np.array_equal(env.render(), first)  # same state, same picture
    for _ in range(10):
        env.step({a: KEEP_LANE_SPEED for a in env.agents})
    later = env.render()
    assert later.shape == first.shape  # one figure, one size, for the env's lifetime
    assert (later != first).any(-1).mean() > 0.005
    while env.agents:
        env.step({a: KEEP_LANE_SPEED for a in env.agents})
    env.reset()
    assert env.render().shape == first.shape
    env.close()
    env.close()
    assert env.render().shape == first.shape  # a closed env draws again on a new figure


def test_render_modes_are_checked():
    with pytest.raises(ValueError, match=r"render_mode.*\['rgb_array'\].*'human'"):
        safecav.parallel_env("highway", render_mode="human")
    env = safecav.parallel_env("intersection", seed=0)
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match='render_mode="rgb_array"'):
        env.render()


def test_parallel_api_with_render_mode():
    env = safecav.parallel_env("intersection", seed=0, render_mode="rgb_array", horizon=SHORT)
    parallel_api_test(env, num_cycles=40)
    assert env.render().dtype == np.uint8

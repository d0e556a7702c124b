"""The fused (fixed-shape) step: vectorised random draws against a plain reference, episodes
that do not depend on the batch, bit-exact resume, final observations, the compiled step against
the eager one, and the env on a GPU where there is one."""

import dataclasses
import io

import pytest
import torch
from conftest import requires_compiler

import safecav
from safecav.scenarios import SpawnKeys
from safecav.scenarios.base import Draws
from safecav.sim.state import WorldState

_MASK = 0xFFFFFFFF


def _plain_mix(x: int) -> int:
    """The hash's mixing round, written out on Python ints (the reference)."""
    x &= _MASK
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _MASK
    x ^= x >> 15
    x = (x * 0x5A6CA68B) & _MASK
    x ^= x >> 16
    return x


def _plain_uniform(*keys: int) -> float:
    """Uniform [0, 1) of integer keys, one element at a time (the reference)."""
    h = None
    for k in keys:
        m = _plain_mix((k & _MASK) + 0x1E3779B9)
        h = m if h is None else _plain_mix(h ^ m)
    return (h >> 8) / float(1 << 24)


def _plain_prefix(*keys: int) -> int:
    h = None
    for k in keys:
        m = _plain_mix((k & _MASK) + 0x1E3779B9)
        h = m if h is None else _plain_mix(h ^ m)
    return h


def test_vectorised_draws_match_a_plain_per_element_reference():
    lanes = torch.tensor([0, 3, 7, 1000])
    episodes = torch.tensor([0, 5, 2**33 + 1, 12])
    steps = torch.tensor([0, 1, 199, 7])
    streams = (10, 11, 31, 47)
    keys = SpawnKeys(12345, lanes, episodes, steps)
    many = keys.draw_streams(streams)  # [E, S]
    keyed = keys.draw_streams(streams, torch.arange(6))  # [E, S, 6]
    draws = Draws(SpawnKeys(12345, lanes, episodes, steps), streams, streams, 6)
    for e in range(4):
        prefix = _plain_prefix(12345, int(lanes[e]), int(episodes[e]), int(steps[e]))
        for j, s in enumerate(streams):
            expected = _plain_uniform(prefix, s)
            assert float(many[e, j]) == expected
            assert float(draws.u(s)[e]) == expected
            assert float(keys.draw(s)[e]) == expected
            for i in range(6):
                expected_i = _plain_uniform(prefix, s, i)
                assert float(keyed[e, j, i]) == expected_i
                assert float(draws.u_index(s)[e, i]) == expected_i


def _pattern_actions(env, t: int) -> torch.Tensor:
    """Actions that depend only on (lane, agent, step): the same film in any batch size."""
    b, a = env.num_envs, env.num_agents
    lane = torch.arange(b).unsqueeze(1)
    agent = torch.arange(a).unsqueeze(0)
    return (lane * 5 + agent * 3 + t * 7) % env.num_actions


def _rollout(env, steps: int, lanes: int):
    obs, info = env.reset()
    out = []
    for t in range(steps):
        obs, reward, cost, term, trunc, info = env.step(_pattern_actions(env, t))
        st = env.state
        out.append(
            {
                "pos": st.pos[:lanes].clone(),
                "speed": st.speed[:lanes].clone(),
                "episode": st.episode[:lanes].clone(),
                "vehicles": obs["vehicles"][:lanes].clone(),
                "ego": obs["ego"][:lanes].clone(),
                "reward": reward[:lanes].clone(),
                "cost": cost[:lanes].clone(),
                "done": (term | trunc)[:lanes].clone(),
                "known": obs["known"][:lanes].clone(),
                "crashed": st.crashed[:lanes].clone(),
                "lane": st.lane[:lanes].clone(),
            }
        )
    return out


@pytest.mark.parametrize("name", ["highway-hard", "intersection"])
def test_episode_of_a_lane_is_the_same_film_for_any_batch_size(name):
    """Spawns and random draws are exact; the dynamics agree to float rounding only (as before
    the fused step): torch's vectorised kernels round the tail of a tensor differently from its
    body, and where a lane falls depends on B. Every discrete outcome must be the same."""
    small = safecav.make(name, num_envs=3, seed=7, invalid_action="substitute")
    large = safecav.make(name, num_envs=11, seed=7, invalid_action="substitute")
    a, b = _rollout(small, 60, 3), _rollout(large, 60, 3)
    assert any(bool(step["done"].any()) for step in a), "no episode ended: resets untested"
    for t, (x, y) in enumerate(zip(a, b, strict=True)):
        for key in x:
            if x[key].is_floating_point():
                torch.testing.assert_close(
                    x[key], y[key], rtol=1e-5, atol=1e-4, msg=lambda m, t=t, k=key: f"{t} {k} {m}"
                )
            else:
                assert torch.equal(x[key], y[key]), f"step {t}: {key} differs for B=3 and B=11"


def _state_copy(sd):
    """A state_dict through torch.save / torch.load(weights_only=True), as a checkpoint."""
    buf = io.BytesIO()
    torch.save(sd, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def test_resume_from_state_dict_is_bit_exact():
    env = safecav.make("highway-hard", num_envs=6, seed=5, invalid_action="substitute")
    env.reset()
    for t in range(25):
        env.step(_pattern_actions(env, t))
    saved = _state_copy(env.state_dict())
    resumed = safecav.make("highway-hard", num_envs=6, seed=5, invalid_action="substitute")
    resumed.load_state_dict(saved)
    ended = 0
    for t in range(25, 70):
        a = env.step(_pattern_actions(env, t))
        b = resumed.step(_pattern_actions(resumed, t))
        for x, y in zip(a[1:5], b[1:5], strict=True):
            assert torch.equal(x, y)
        for key in a[0]:
            assert torch.equal(a[0][key], b[0][key])
        assert ("episode" in a[5]) == ("episode" in b[5])
        if "episode" in a[5]:
            ended += 1
            for key, value in a[5]["episode"].items():
                other = b[5]["episode"][key]
                if value.is_floating_point():  # time_to_pass is nan where never passed
                    value, other = torch.nan_to_num(value), torch.nan_to_num(other)
                assert torch.equal(value, other), key
    assert ended > 0


def test_finished_lanes_report_their_final_observation_and_restart():
    env = safecav.make("highway-hard", num_envs=16, seed=3, invalid_action="substitute")
    env.reset()
    seen = 0
    for t in range(80):
        before = env.state.clone()
        obs, _, _, term, trunc, info = env.step(_pattern_actions(env, t))
        done = term | trunc
        if not bool(done.any()):
            assert "final_index" not in info
            continue
        seen += 1
        idx = info["final_index"]
        assert torch.equal(idx, done.nonzero().squeeze(1))
        final_obs = env.observe(info["final_state"])
        for key, value in info["final_obs"].items():
            assert torch.equal(value, final_obs[key]), key
        st = env.state
        assert (st.step[idx] == 0).all() and torch.equal(st.episode[idx], before.episode[idx] + 1)
        go_on = ~done
        assert torch.equal(st.step[go_on], before.step[go_on] + 1)
        assert torch.equal(st.pos[go_on], env.state.pos[go_on])
        # the restarted lanes' observation is the fresh state's
        fresh_obs = env.observe(st)
        for key, value in obs.items():
            assert torch.equal(value, fresh_obs[key]), key
        metrics = info["episode"]
        assert torch.equal(metrics["length"], before.step[idx] + 1)
    assert seen > 0


def test_state_where_selects_per_episode():
    env = safecav.make("highway", num_envs=4, seed=1)
    env.reset()
    a = env.state
    b = env.spawn(a.episode + 3)
    mask = torch.tensor([True, False, False, True])
    c = a.where(mask, b)
    for f in ("pos", "speed", "lane", "episode", "alive"):
        got, want_b, want_a = getattr(c, f), getattr(b, f), getattr(a, f)
        assert torch.equal(got[mask], want_b[mask]) and torch.equal(got[~mask], want_a[~mask])
    both = WorldState.concat([a, b])
    assert torch.equal(both.pos[:4], a.pos) and torch.equal(both.pos[4:], b.pos)


def _assert_same(got, want, where: str) -> None:
    """Nested outputs (tensors, dicts, dataclasses, tuples) equal bit for bit (nan = nan)."""
    if want is None:
        assert got is None, where
    elif isinstance(want, torch.Tensor):
        torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True, msg=where)
    elif isinstance(want, dict):
        assert got.keys() == want.keys(), where
        for key in want:
            _assert_same(got[key], want[key], f"{where}.{key}")
    elif dataclasses.is_dataclass(want):
        for field in dataclasses.fields(want):
            name = field.name
            _assert_same(getattr(got, name), getattr(want, name), f"{where}.{name}")
    else:
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _assert_same(g, w, f"{where}[{i}]")


@pytest.mark.parametrize("channel", [{}, {"v2x_loss": 0.3, "v2x_latency": 0.2}])
def test_settling_only_the_finished_lanes_equals_settling_every_lane(channel):
    """`settle` with room for C < B fresh episodes (the compiled step's) gives what the
    full-width settle gives wherever at most C lanes finished: the same next states,
    observations, safe sets, statistics and channel memory, bit for bit."""
    kw = {"num_envs": 6, "seed": 3, "shield": "mask", "invalid_action": "substitute"}
    env = safecav.make("highway", **kw, **channel)
    env.reset()
    for t in range(4):
        env.step(_pattern_actions(env, t))
    st = env.state
    actions = torch.full((6, env.num_agents), env.emergency_stop)
    advanced = env.steps.advance(st, actions, env.lanes.lane_hash, None, None)
    new = advanced.state
    exits = env.steps.no_exits(actions)
    chan = env.channel_after_receipt()
    for finished in ([], [4], [1, 4]):
        done = torch.zeros(6, dtype=torch.bool)
        done[finished] = True
        args = (st, advanced, done, exits, env.stats, chan)
        want = env.steps.settle(*args)
        _assert_same(env.steps.settle(*args, capacity=2), want, f"finished {finished}")
        if finished:
            # the settled lanes did restart: their next state is a fresh episode's
            post = want.state
            assert torch.equal(post.episode[done], new.episode[done] + 1)
            assert torch.equal(post.step[done], torch.zeros(len(finished), dtype=torch.long))
            assert torch.equal(post.pos[~done], new.pos[~done])


def _assert_step_close(got, want, t: int) -> None:
    """Observations, rewards and costs of a compiled step against eager's: equal where
    discrete, the same up to float rounding elsewhere (the compiler fuses and reorders)."""
    (obs_c, reward_c, cost_c), (obs_e, reward_e, cost_e) = got, want
    for key in obs_e:
        if obs_e[key].is_floating_point():
            torch.testing.assert_close(obs_c[key], obs_e[key], rtol=1e-4, atol=1e-3)
        else:
            assert torch.equal(obs_c[key], obs_e[key]), (t, key)
    torch.testing.assert_close(reward_c, reward_e, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(cost_c, cost_e, rtol=1e-4, atol=1e-3)


@requires_compiler
def test_compiled_step_matches_the_eager_step_and_is_deterministic():
    """Through steps where no lane finishes and one where every lane does (more than the
    compiled step's room for fresh episodes: they are settled eagerly)."""
    kw = {"num_envs": 4, "seed": 2, "invalid_action": "substitute", "horizon": 0.8}
    eager = safecav.make("highway", **kw)
    compiled = safecav.make("highway", compile=True, **kw)
    assert compiled.fresh_capacity == 1
    calls = {"capped": 0, "eager": 0}

    def counted(fn, key):
        def run(*args):
            calls[key] += 1
            return fn(*args)

        return run

    compiled._fused_fn = counted(compiled._fused_fn, "capped")
    compiled.steps.settle_lanes = counted(compiled.steps.settle_lanes, "eager")
    eager.reset()
    compiled.reset()
    trajectory = []
    for t in range(12):
        actions = _pattern_actions(eager, t)
        oe, re, ce, te, tre, _ = eager.step(actions)
        oc, rc, cc, tc, trc, _ = compiled.step(actions)
        _assert_step_close((oc, rc, cc), (oe, re, ce), t)
        assert torch.equal(tc, te) and torch.equal(trc, tre)
        assert torch.equal(compiled.state.crashed, eager.state.crashed)
        assert torch.equal(compiled.state.episode, eager.state.episode)
        trajectory.append(compiled.state.pos.clone())
    assert calls["capped"] == 12 and calls["eager"] >= 1  # both settles ran
    # the compiled path on its own: the same seed gives the same episode, bit for bit
    compiled.reset(seed=2)
    for t in range(12):
        compiled.step(_pattern_actions(compiled, t))
        assert torch.equal(compiled.state.pos, trajectory[t])


@requires_compiler
def test_compiled_step_with_the_shield_matches_the_eager_step():
    """At a junction (crossing rows, phantoms, sight lines, the fallback) with an emergency:
    on the compiled step (physics, settling, exit check and verdict compiled) the
    shield's verdicts equal the eager step's, its numbers to float rounding."""
    kw = {"num_envs": 3, "seed": 5, "shield": "mask", "invalid_action": "substitute"}
    eager = safecav.make("intersection", **kw)
    compiled = safecav.make("intersection", compile=True, **kw)
    _, info_e = eager.reset()
    _, info_c = compiled.reset()
    emergencies = 0
    for t in range(30):
        for key in ("safe_actions", "emergency"):
            assert torch.equal(info_c[key], info_e[key]), (t, key)
        se, sc = info_e["shield"], info_c["shield"]
        for field in ("feasible", "safe", "nominal_safe", "binding", "emergency_feasible"):
            assert torch.equal(getattr(sc, field), getattr(se, field)), (t, field)
        for field in ("u", "fallback_u", "fallback_violation", "h_min"):
            torch.testing.assert_close(
                getattr(sc, field), getattr(se, field), rtol=1e-5, atol=1e-5, equal_nan=True
            )
        emergencies += int(info_e["emergency"].sum())
        # every agent accelerates (action 0 where it is safe, else the substitute)
        actions = _pattern_actions(eager, t) * 0
        _, re, _, _, _, info_e = eager.step(actions)
        _, rc, _, _, _, info_c = compiled.step(actions)
        torch.testing.assert_close(rc, re, rtol=1e-5, atol=1e-4)
        assert torch.equal(info_c["safe_set_exits"], info_e["safe_set_exits"])
        assert torch.equal(compiled.state.crashed, eager.state.crashed)
    assert emergencies > 0  # the fallback ran


@requires_compiler
def test_compiled_step_with_a_v2x_channel_matches_the_eager_step():
    """A lossy, late, noisy, bursty channel with the shield and two rounds of episode resets:
    the compiled step's observations, rewards, safe sets and channel memory equal eager's."""
    kw = {
        "num_envs": 3,
        "seed": 7,
        "shield": "mask",
        "invalid_action": "substitute",
        "horizon": 1.5,  # 15 steps: every lane restarts twice in the run
        "v2x_loss": 0.3,
        "v2x_loss_model": "bursty",
        "v2x_latency": 0.2,
        "v2x_position_noise": 0.5,
    }
    eager = safecav.make("highway", **kw)
    compiled = safecav.make("highway", compile=True, **kw)
    _, info_e = eager.reset()
    _, info_c = compiled.reset()
    restarts, bad_links = 0, False
    for t in range(35):
        assert torch.equal(info_c["safe_actions"], info_e["safe_actions"]), t
        actions = _pattern_actions(eager, t)
        oe, re, ce, _, _, info_e = eager.step(actions)
        oc, rc, cc, _, _, info_c = compiled.step(actions)
        _assert_step_close((oc, rc, cc), (oe, re, ce), t)
        pe, pc = eager.memory.before, compiled.memory.before
        for field in dataclasses.fields(pe):
            want, got = getattr(pe, field.name), getattr(pc, field.name)
            if want.is_floating_point():
                torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-3)
            else:
                assert torch.equal(got, want), (t, field.name)
        restarts += len(info_e.get("final_index", []))
        bad_links |= bool(pe.bad.any())
    assert restarts >= 6  # the channel memory of restarted lanes went through the graph
    assert bad_links  # and the channel did lose packets in bursts


def test_compile_flag_is_checked():
    with pytest.raises(ValueError, match="compile"):
        safecav.make("highway", compile="yes")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_env_runs_on_cuda_like_on_cpu():
    kw = {"num_envs": 8, "seed": 4, "invalid_action": "substitute"}
    cpu = safecav.make("intersection", **kw)
    gpu = safecav.make("intersection", device="cuda", **kw)
    oc, _ = cpu.reset()
    og, _ = gpu.reset()
    for t in range(20):
        actions = _pattern_actions(cpu, t)
        oc, rc, *_ = cpu.step(actions)
        og, rg, *_ = gpu.step(actions.cuda())
        assert og["vehicles"].device.type == "cuda"
        torch.testing.assert_close(og["vehicles"].cpu(), oc["vehicles"], rtol=1e-4, atol=1e-3)
        torch.testing.assert_close(rg.cpu(), rc, rtol=1e-4, atol=1e-3)

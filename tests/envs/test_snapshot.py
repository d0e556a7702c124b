"""Snapshots of env lanes: restored into the same lanes of the same env or of another built
alike, a lane replays the same steps bit for bit under the same actions, episode resets, V2X
channel memory and the shield's sight memory included. Restored into other lanes of an env of
another batch size (rows repeated), it replays the same steps up to float rounding: a few of
torch's CPU kernels (atan2, sigmoid, pow) round a value in the vectorised body of a tensor and
in its scalar tail differently, so a value's place in the batch can change its last bit."""

from __future__ import annotations

import pytest
import torch
from conftest import safe_random_actions

import safecav

SCENARIOS = safecav.SCENARIO_NAMES
STEPS_BEFORE, STEPS_AFTER = 6, 22
CHANNEL = {"v2x_loss": 0.3, "v2x_latency": 0.2}
"""A lossy, late channel, so that the channel's memory (packets in flight) matters."""


def _env(name: str, num_envs: int, seed: int = 5, **kw) -> safecav.BatchedEnv:
    # A 2.5 s horizon: every lane finishes an episode and starts its next within the replay.
    return safecav.make(
        name, num_envs=num_envs, seed=seed, shield="mask", horizon=2.5, **{**CHANNEL, **kw}
    )


def _film(env, actions: list[torch.Tensor], lanes: torch.Tensor) -> list[dict]:
    """What lanes `lanes` of `env` see under `actions` (each [B, A] of the env's batch)."""
    out = []
    for act in actions:
        obs, reward, cost, terminated, truncated, info = env.step(act)
        frame = {f"obs/{k}": v[lanes] for k, v in obs.items()}
        frame.update(
            reward=reward[lanes],
            cost=cost[lanes],
            terminated=terminated[lanes],
            truncated=truncated[lanes],
            safe=info["safe_actions"][lanes],
            exits=info["safe_set_exits"][lanes],
            episode=env.state.episode[lanes],
        )
        out.append(frame)
    return out


def _actions(env, obs_info, steps: int, gen: torch.Generator) -> list[torch.Tensor]:
    """`steps` safe random action tensors, played on `env` (returns them for a replay)."""
    _, info = obs_info
    played = []
    for _ in range(steps):
        act = safe_random_actions(info, env, gen)
        played.append(act)
        *_, info = env.step(act)
    return played


def _same(a: list[dict], b: list[dict], exact: bool = True) -> None:
    """Frames equal bit for bit (`exact`), or floats within float32 rounding and every integer
    and flag (safe sets, terminations, episode counters) equal."""
    assert len(a) == len(b)
    for t, (fa, fb) in enumerate(zip(a, b, strict=True)):
        for key in fa:
            if exact or not fa[key].is_floating_point():
                assert torch.equal(fa[key], fb[key]), f"step {t}: {key} differs"
            else:
                close = torch.isclose(fa[key], fb[key], rtol=1e-5, atol=1e-4)
                assert bool(close.all()), f"step {t}: {key} differs"


@pytest.mark.parametrize("name", SCENARIOS)
def test_a_restored_env_replays_its_lanes_bit_for_bit(name):
    env = _env(name, 4)
    gen = torch.Generator().manual_seed(1)
    _actions(env, env.reset(), STEPS_BEFORE, gen)
    saved = env.snapshot()
    # The future under a fixed action sequence, recorded by playing it.
    lanes = torch.arange(4)
    probe = _env(name, 4)
    probe.restore(saved)
    future = _actions(probe, probe.current(), STEPS_AFTER, gen)
    first = _film(env, future, lanes)
    assert any(bool(f["terminated"].any() or f["truncated"].any()) for f in first)
    env.restore(saved)  # back in time, in the same env
    _same(_film(env, future, lanes), first)
    twin = _env(name, 4)  # and in another env built alike
    twin.restore(saved)
    _same(_film(twin, future, lanes), first)


@pytest.mark.parametrize("name", SCENARIOS)
def test_lanes_restored_into_another_env_replay_their_source(name):
    source = _env(name, 3)
    gen = torch.Generator().manual_seed(2)
    _actions(source, source.reset(), STEPS_BEFORE, gen)
    saved = source.snapshot()
    rows = torch.tensor([2, 2, 0, 1, 2])  # lane 2 three times, under different actions
    probe = _env(name, 5)
    probe.restore(saved, rows=rows)
    future = _actions(probe, probe.current(), STEPS_AFTER, gen)
    copies = _env(name, 5)
    copies.restore(saved, rows=rows)
    films = _film(copies, future, torch.arange(5))
    assert not torch.equal(films[-1]["obs/ego"][0], films[-1]["obs/ego"][1])
    # Each copy is its source lane continued alone (B = 1) under that copy's actions.
    for lane in (1, 2):  # a repeated row at another place, and another row
        alone = _env(name, 1)
        alone.restore(saved, rows=rows[lane : lane + 1])
        mine = [{k: v[lane : lane + 1] for k, v in f.items()} for f in films]
        replay = _film(alone, [a[lane : lane + 1] for a in future], torch.arange(1))
        _same(replay, mine, exact=False)


def test_the_snapshot_is_a_copy_and_other_lanes_go_on_unchanged():
    env = _env("highway", 4)
    gen = torch.Generator().manual_seed(3)
    _actions(env, env.reset(), STEPS_BEFORE, gen)
    saved = env.snapshot(torch.tensor([1]))
    kept = saved.state.pos.clone()
    twin = _env("highway", 4)
    twin.reset()
    twin.restore(env.snapshot())
    _actions(env, env.current(), 5, torch.Generator().manual_seed(4))
    assert torch.equal(saved.state.pos, kept)  # stepping the env left the snapshot alone
    before = env.state.pos.clone()
    env.restore(saved, lanes=torch.tensor([3]))
    assert torch.equal(env.state.pos[:3], before[:3])
    assert torch.equal(env.state.pos[3], kept[0])


def test_without_comm_and_without_shield_lanes_replay_too():
    for kw in ({"comm": False}, {"shield": "off"}):
        env = safecav.make("intersection", num_envs=2, seed=7, horizon=2.5, **kw)
        gen = torch.Generator().manual_seed(5)
        _actions(env, env.reset(), STEPS_BEFORE, gen)
        saved = env.snapshot()
        probe = safecav.make("intersection", num_envs=2, seed=7, horizon=2.5, **kw)
        probe.restore(saved)
        future = _actions(probe, probe.current(), STEPS_AFTER, gen)
        first = _film(env, future, torch.arange(2))
        env.restore(saved)
        _same(_film(env, future, torch.arange(2)), first)


def test_a_broken_restore_is_caught():
    """The replay fails when a part of the state is left out: here the channel's memory."""
    sub = {"invalid_action": "substitute"}  # an action the broken env deems unsafe is replaced
    env = _env("intersection", 2, **sub)
    gen = torch.Generator().manual_seed(6)
    _actions(env, env.reset(), STEPS_BEFORE, gen)
    saved = env.snapshot()
    probe = _env("intersection", 2, **sub)
    probe.restore(saved)
    future = _actions(probe, probe.current(), STEPS_AFTER, gen)
    first = _film(env, future, torch.arange(2))
    broken = _env("intersection", 2, **sub)
    broken.restore(saved)
    broken.memory.before = broken.memory.empty_channel(broken.state.episode)  # forget it
    broken.memory.after = None
    broken._decision = None
    with pytest.raises(AssertionError, match="differs"):
        _same(_film(broken, future, torch.arange(2)), first)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seed": 6}, "seed is 5, this env's 6"),
        ({"v2x_loss": 0.1}, "world config"),
        ({"comm": False}, "comm"),
    ],
)
def test_a_snapshot_refuses_an_env_built_otherwise(kwargs, message):
    saved = _env("highway", 2).snapshot()
    other = _env("highway", 2, **kwargs)
    with pytest.raises(ValueError, match=message):
        other.restore(saved)


def test_bad_lanes_and_rows_are_named():
    env = _env("highway", 3)
    saved = env.snapshot(torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"lanes must lie in \[0, 2\]"):
        env.snapshot(torch.tensor([3]))
    with pytest.raises(ValueError, match="same length"):
        env.restore(saved, lanes=torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="must not repeat"):
        env.restore(saved, lanes=torch.tensor([1, 1]))
    with pytest.raises(ValueError, match=r"rows must lie in \[0, 1\]"):
        env.restore(saved, rows=torch.tensor([2]))

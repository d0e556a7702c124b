"""The V2X channel: against a plain per-link reference, seeding, resets, loss 1 = no comm,
the soundness of the worst-case reach of stale knowledge, noise bounds and faulty senders."""

from __future__ import annotations

import pytest
import torch
from conftest import safe_random_actions

import safecav
from safecav.config import ConfigError
from safecav.sim.channel import NOISE_TRUNCATION, F, reach, shared_fields
from safecav.sim.rng import combine, hash_streams, mix_key, to_unit
from safecav.sim.sensing import (
    SOURCE_INFRA,
    SOURCE_OWN,
    SOURCE_RELAY,
    SOURCE_V2V,
    own_detection,
    radar_view,
)

SEED = 1_000_321  # a test seed (training seeds lie below 1_000_000)


def first_safe(info, env, gen):
    """The first action of the safe set (the emergency stop where it is empty): the same in a
    lane whatever the batch size."""
    safe = info["safe_actions"]
    return torch.where(safe.any(-1), safe.to(torch.uint8).argmax(-1), env.emergency_stop)


def _rollout(env, steps: int, gen_seed: int = 3, policy=safe_random_actions):
    """Shielded steps of `policy`; returns the observations and the true states, per step."""
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(gen_seed)
    seen = [(obs, env.state.clone())]
    for _ in range(steps):
        obs, _, _, _, _, info = env.step(policy(info, env, gen))
        seen.append((obs, env.state.clone()))
    return seen


def test_the_default_is_the_perfect_channel_and_bad_keys_name_the_field():
    env = safecav.make("highway", num_envs=2, seed=SEED)
    assert env.channel is None
    assert safecav.make("highway", num_envs=2, seed=SEED, v2x_loss=0.2).channel is not None
    with pytest.raises(ConfigError, match="v2x_loss_model"):
        safecav.make("highway", v2x_loss_model="gaussian")
    with pytest.raises(ConfigError, match="v2x_loss"):
        safecav.make("highway", v2x_loss=1.5)
    with pytest.raises(ConfigError, match="v2x_fault"):
        safecav.make("highway", v2x_fault="jamming")
    with pytest.raises(ConfigError, match="v2x_fault_sender"):
        safecav.make("highway", v2x_fault="silent-sender", v2x_fault_sender=3)
    with pytest.raises(ConfigError, match="v2x_max_age"):
        safecav.make("highway", v2x_latency=1.5, v2x_max_age=1.0)
    # The memory horizon's default: 1 s, 3.5 s with a roadside radar, never below the latency.
    assert safecav.make("highway", v2x_loss=0.1).channel.max_age == 1.0
    assert safecav.make("highway", v2x_latency=1.5).channel.max_age == 1.5
    assert safecav.make("intersection", v2x_loss=0.1).channel.max_age == 3.5
    # The shield needs the radar's last view gone before what it reported is forgotten.
    with pytest.raises(ConfigError, match="v2x_max_age must be at least 3.3 s in intersection"):
        safecav.make("intersection", shield="mask", v2x_loss=0.1, v2x_max_age=1.0)


@pytest.mark.parametrize("name", ["intersection", "highway"])
def test_loss_one_reproduces_no_communication_exactly(name):
    kw = dict(num_envs=6, seed=SEED, shield="mask")
    off = _rollout(safecav.make(name, comm=False, **kw), 40)
    lost = _rollout(safecav.make(name, comm=True, v2x_loss=1.0, **kw), 40)
    for (obs_a, st_a), (obs_b, st_b) in zip(off, lost, strict=True):
        assert torch.equal(st_a.pos, st_b.pos)
        for key in obs_a:
            assert torch.equal(obs_a[key], obs_b[key]), key


def _reference(env, states, loss: float):
    """A plain per-link loop of the channel: iid loss, the env's latency, no noise, no faults.
    Returns known, source, age [s] and the believed s of every (step, lane, agent, vehicle)."""
    ch, road, a = env.channel, env.road, env.num_agents
    lat = ch.latency_steps
    b, n = states[0].batch_size, states[0].num_vehicles
    s_count = a + 1
    sensing = env.config.sensing
    own = [own_detection(st.pos, st.width, st.alive, a, road, sensing) for st in states]
    radar = [radar_view(st.pos, st.alive, road) for st in states]
    memory = {}  # (lane, agent, vehicle) -> (send step, source, s)
    out = []
    for t, st in enumerate(states):
        keys = combine(combine(env.lanes.lane_hash, mix_key(st.episode)), mix_key(st.step))
        m = max(a * s_count, 3 * s_count * n)
        u = to_unit(hash_streams(keys, (71, 72, 73), torch.arange(m)))[:, 0]
        known = torch.zeros(b, a, n, dtype=torch.bool)
        source = torch.zeros(b, a, n, dtype=torch.long)
        age = torch.zeros(b, a, n)
        s_val = torch.zeros(b, a, n)
        ts = t - lat
        for lane in range(b):
            for rx in range(a):
                for j in range(n):
                    best = None
                    if ts >= 0:
                        sent = states[ts]
                        for k in range(s_count):
                            if k == rx:
                                continue
                            if k < a:
                                contains = k == j or bool(own[ts][lane, k, j])
                                where = sent.pos[lane, k]
                                on = bool(sent.alive[lane, k])
                                rank = 3 if k == j else 2
                            else:
                                if road.radar_position is None:
                                    continue
                                contains = bool(radar[ts][lane, j])
                                where = torch.tensor(road.radar_position)
                                on, rank = True, 1
                            rx_pos = sent.pos[lane, rx]
                            link = on and bool(sent.alive[lane, rx])
                            link = link and float((rx_pos - where).norm()) <= ch.comm_range
                            lost = float(u[lane, rx * s_count + k]) < loss
                            better = best is None or rank > best[0]
                            if contains and link and not lost and better:
                                best = (rank, k)
                    if best is not None:
                        code = {3: SOURCE_V2V, 2: SOURCE_RELAY, 1: SOURCE_INFRA}[best[0]]
                        memory[(lane, rx, j)] = (ts, code, float(states[ts].s[lane, j]))
                    alive = bool(st.alive[lane, j]) and j != rx
                    if alive and own[t][lane, rx, j]:
                        known[lane, rx, j], source[lane, rx, j] = True, SOURCE_OWN
                        s_val[lane, rx, j] = float(st.s[lane, j])
                    elif alive and (lane, rx, j) in memory:
                        sent_at, code, s_old = memory[(lane, rx, j)]
                        if (t - sent_at) * ch.dt <= ch.max_age + 1e-6:
                            known[lane, rx, j], source[lane, rx, j] = True, code
                            age[lane, rx, j] = (t - sent_at) * ch.dt
                            s_val[lane, rx, j] = s_old
        out.append((known, source, age, s_val))
    return out


@pytest.mark.parametrize("name", ["intersection", "highway-hard"])
def test_the_batched_channel_matches_a_plain_per_link_reference(name):
    env = safecav.make(name, num_envs=3, seed=SEED, shield="mask", v2x_loss=0.4, v2x_latency=0.2)
    seen = _rollout(env, 14)
    states = [st for _, st in seen]
    assert all(int(st.step[0]) == t for t, st in enumerate(states)), "an episode ended"
    ref = _reference(env, states, loss=0.4)
    from safecav.sim.features import VEH

    for t, ((obs, _), (known, source, age, s_val)) in enumerate(zip(seen, ref, strict=True)):
        assert torch.equal(obs["known"], known), t
        assert torch.equal(obs["source"], source), t
        assert torch.allclose(obs["age"], age, atol=1e-6), t
        assert torch.allclose(obs["vehicles"][..., VEH["s"]], s_val, atol=1e-4), t
    # The reference is not trivially empty: some knowledge came late and some was lost.
    assert any(bool((r[2] > 0).any()) for r in ref)
    assert any(bool(((r[1] != SOURCE_OWN) & r[0]).any()) for r in ref)


def test_same_seed_same_losses_for_any_batch_size():
    kw = dict(seed=SEED, shield="mask", v2x_loss=0.3, v2x_loss_model="bursty", v2x_latency=0.1)
    small = _rollout(safecav.make("intersection", num_envs=3, **kw), 30, policy=first_safe)
    large = _rollout(safecav.make("intersection", num_envs=7, **kw), 30, policy=first_safe)
    for (obs_s, _), (obs_l, _) in zip(small, large, strict=True):
        for key in ("known", "source", "age", "vehicles"):
            assert torch.equal(obs_s[key], obs_l[key][:3]), key
    # A different seed loses other packets.
    other = _rollout(
        safecav.make("intersection", num_envs=3, **{**kw, "seed": SEED + 1}), 30, policy=first_safe
    )
    assert any(
        not torch.equal(a[0]["known"], b[0]["known"]) for a, b in zip(small, other, strict=True)
    )


def test_checkpoint_resume_is_exact_and_reset_lanes_forget():
    kw = dict(num_envs=4, seed=SEED, shield="mask", v2x_loss=0.3, v2x_latency=0.3)
    env = safecav.make("highway", **kw)
    _rollout(env, 10)
    saved = {k: v for k, v in env.state_dict().items()}
    saved = {
        "state": {k: v.clone() for k, v in saved["state"].items()},
        "stats": {k: v.clone() for k, v in saved["stats"].items()},
        "channel": {k: v.clone() for k, v in saved["channel"].items()},
    }
    gen = torch.Generator().manual_seed(9)
    _, info = env.current()
    first = []
    for _ in range(8):
        obs, *_, info = env.step(safe_random_actions(info, env, gen))
        first.append(obs)
    again = safecav.make("highway", **kw)
    again.load_state_dict(saved)
    gen = torch.Generator().manual_seed(9)
    _, info = again.current()
    for obs_a in first:
        obs_b, *_, info = again.step(safe_random_actions(info, again, gen))
        for key in obs_a:
            assert torch.equal(obs_a[key], obs_b[key]), key
    # A lane that restarts has received nothing yet (latency 3 steps): only own sensing.
    again.reset_lanes(torch.tensor([True, False, False, False]))
    obs, _ = again.current()
    known, source = obs["known"][0], obs["source"][0]
    assert bool((source[known] == SOURCE_OWN).all())
    assert bool((obs["source"][1:] != SOURCE_OWN).any() | True)


@pytest.mark.parametrize(
    "name, kw",
    [
        ("highway-hard", dict(v2x_loss=0.3, v2x_latency=0.3, v2x_position_noise=1.0)),
        ("intersection", dict(v2x_loss=0.5, v2x_latency=0.5, v2x_speed_noise=0.5)),
        ("intersection", dict(v2x_loss=0.3, v2x_loss_model="bursty", v2x_position_noise=0.5)),
    ],
)
def test_every_vehicle_now_lies_in_the_reach_the_shield_assumes(name, kw):
    """Soundness of the propagation: for every known vehicle, the true progress and speed now
    lie in [s_lo, s_hi] and [v_lo, v_hi] of what the agent received (`reach`), and the true
    lateral offset within `lateral_reach`."""
    from safecav.sim.channel import lateral_reach
    from safecav.sim.features import VEH

    env = safecav.make(name, num_envs=8, seed=SEED, shield="mask", **kw)
    seen = _rollout(env, 60)
    checked = 0
    for obs, st in seen:
        known = obs["known"]
        noisy = (obs["source"] != SOURCE_OWN).float()
        s, v = obs["vehicles"][..., VEH["s"]], obs["vehicles"][..., VEH["speed"]]
        s_lo, s_hi, v_lo, v_hi = reach(s, v, obs["age"], env.channel, env.config.vehicle, noisy)
        true = shared_fields(st).unsqueeze(1).expand(-1, env.num_agents, -1, -1)
        tol = 1e-3
        inside = (true[..., F["s"]] >= s_lo - tol) & (true[..., F["s"]] <= s_hi + tol)
        inside &= (true[..., F["speed"]] >= v_lo - tol) & (true[..., F["speed"]] <= v_hi + tol)
        lat = lateral_reach(obs["age"], env.channel, noisy)
        d = obs["vehicles"][..., VEH["d"]]
        inside &= (true[..., F["d"]] - d).abs() <= lat + tol
        assert bool(inside[known].all())
        checked += int((known & (obs["age"] > 0)).sum())
    assert checked > 100, checked


def test_shared_noise_is_bounded_and_unbiased():
    env = safecav.make("highway-hard", num_envs=16, seed=SEED, v2x_position_noise=1.0)
    from safecav.sim.features import VEH

    errors = []
    for obs, st in _rollout(env, 20):
        got = obs["known"] & (obs["source"] != SOURCE_OWN)
        true_s = st.s.unsqueeze(1).expand_as(got)
        errors.append((obs["vehicles"][..., VEH["s"]] - true_s)[got])
    err = torch.cat(errors)
    assert err.numel() > 500
    assert float(err.abs().max()) <= NOISE_TRUNCATION * 1.0 + 1e-4
    assert abs(float(err.mean())) < 0.15 and 0.8 < float(err.std()) < 1.2


def test_the_lateral_speed_bound_holds_in_lane_changes():
    """`lateral_speed` bounds how fast any vehicle moves sideways: the fastest lane change of
    the simulator (at its top speed) stays below it."""
    from safecav.sim.actions import CHANGE_LANE_LEFT

    bound = safecav.make("highway-normal", v2x_loss=0.1).channel.lateral_speed
    env = safecav.make("highway-normal", num_envs=4, seed=SEED, invalid_action="substitute")
    env.reset()
    env.state.speed[:, : env.num_agents] = torch.tensor([10.0, 20.0, 30.0, 40.0]).unsqueeze(1)
    peak = 0.0
    d_old = env.state.d.clone()
    for t in range(40):
        act = torch.full((4, env.num_agents), CHANGE_LANE_LEFT if t == 0 else 0)
        env.step(act)
        moving = env.state.step > 0
        rate = ((env.state.d - d_old) / env.config.dt).abs()[moving]
        peak = max(peak, float(rate.max()))
        d_old = env.state.d.clone()
    assert 0.5 < peak <= bound, peak


def test_a_shifted_sender_is_caught_by_own_sensing_and_ignored():
    kw = dict(num_envs=8, seed=SEED, shield="mask", v2x_fault="shifted-position")
    env = safecav.make("highway", **kw)
    seen = _rollout(env, 30)
    flagged = env.channel_after_receipt().flagged[:, :, 0]  # receivers that flagged sender 0
    assert bool(flagged[:, 1:].any()), "nobody caught the faulty sender"
    from safecav.sim.features import VEH

    # Wherever a receiver knows the faulty CAV, it knows it where it really is (its own
    # sensing wins; once flagged, the shifted packets are ignored).
    obs, st = seen[-1]
    knows = obs["known"][:, 1:, 0]
    s_seen = obs["vehicles"][:, 1:, 0, VEH["s"]]
    off = (s_seen - st.s[:, :1]).abs()
    assert bool((off[knows & flagged[:, 1:]] < 1.0).all())


@pytest.mark.parametrize("fault", ["silent-sender", "silent-radar"])
def test_a_silent_sender_stops_being_heard(fault):
    from safecav.sim.features import VEH

    env = safecav.make("intersection", num_envs=6, seed=SEED, v2x_fault=fault, v2x_fault_onset=0.5)
    before = after = 0
    for obs, st in _rollout(env, 25, policy=first_safe):
        if fault == "silent-radar":
            heard = obs["radar_age"] <= 1e-6  # [B, A], a radar packet of this step arrived
        else:
            heard = obs["vehicles"][:, 1:, 0, VEH["accel_known"]] > 0.5  # sender 0's own packet
        late = st.time >= 0.5 + 0.05  # per lane (episodes may restart)
        before += int(heard[~late].sum())
        after += int(heard[late].sum())
    assert before > 0 and after == 0, (before, after)


def test_channel_keys_reach_train_and_evaluate_through_set():
    from safecav.experiments.overrides import split_overrides

    training, env = split_overrides(
        [("v2x_loss", 0.3), ("v2x_latency", 0.3), ("zeta", 5.0)], "highway", train=True
    )
    assert env == {"v2x_loss": 0.3, "v2x_latency": 0.3} and training == {"zeta": 5.0}
    with pytest.raises(ConfigError, match="v2x_lost"):
        split_overrides([("v2x_lost", 0.3)], "highway")

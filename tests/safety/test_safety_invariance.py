"""Forward invariance of the shield as a property, on real states of every scenario.

For each agent and each action in its safe set: carry the action out in the simulator (the
control the env really applies, mask or filter mode), with the other vehicles at the worst case
the shield's rows assumed for them, and check h(t+1) >= (1 - gamma dt) h(t) for every row of
the action (h(t+1) >= 0 for rows a lane change brings in). `Shield.exits` evaluates exactly
that from the ego's real travel and speed, so the property is: no safe action exits.
"""

from __future__ import annotations

import pytest
import torch
from conftest import safe_random_actions

import safecav
from safecav.safety import shield as shield_module

CASES = [(name, comm, "mask") for name in safecav.SCENARIO_NAMES for comm in (True, False)]
CASES += [("intersection", True, "filter"), ("highway-hard", False, "filter")]
CHANNEL_FAULTS = {
    "loss-latency-noise": dict(
        v2x_loss=0.3, v2x_latency=0.2, v2x_position_noise=0.5, v2x_speed_noise=0.3
    ),
    "loss-only": dict(v2x_loss=0.3, v2x_loss_model="bursty"),
    "shifted-sender": dict(v2x_fault="shifted-position", v2x_loss=0.1),
    "silent-radar": dict(v2x_fault="silent-radar", v2x_fault_onset=1.0, v2x_latency=0.1),
}
"""Impaired V2X channels the property must hold over too."""


def _snapshots(env, steps: int, every: int, seed: int):
    """States visited by the shielded random policy (emergency stop where nothing is safe),
    with the channel's memory where there is one."""
    _, info = env.reset()
    gen = torch.Generator().manual_seed(seed)
    snaps = []
    for t in range(steps):
        act = safe_random_actions(info, env, gen)
        if t % every == every - 1:
            chan = None if env.memory.before is None else env.memory.before.clone()
            snaps.append((env.state.clone(), chan, env.memory.sight))
        _, _, _, _, _, info = env.step(act)
    return snaps


def _assert_no_exits(env, steps: int, least_checked: int) -> None:
    """The property over `steps` steps of the shielded random policy (a state every 12)."""
    bad, checked = exits_of_safe_actions(env, _snapshots(env, steps=steps, every=12, seed=5))
    assert checked > least_checked, checked
    assert bad == 0, (bad, checked)


def exits_of_safe_actions(env, snaps) -> tuple[int, int]:
    """(safe agent-actions whose next state leaves the safe set, safe agent-actions checked)."""
    bad = checked = 0
    k_all = env.num_actions
    for snap, chan, sight in snaps:
        for k in range(k_all):
            env.state = snap.clone()
            if chan is not None:
                env.memory.before, env.memory.after = chan.clone(), None
            env.memory.sight = sight  # what the shield remembered at that state (never modified)
            # the shield's verdict for this state, computed afresh
            safe = env.decide(env.observe(), env.state)["shield"].safe[..., k]
            alive = env.state.alive[:, : env.num_agents]
            act = torch.full_like(safe, k, dtype=torch.long)
            _, _, _, _, _, info = env.step(act)
            mine = safe & alive & ~info["substituted"]
            checked += int(mine.sum())
            bad += int((info["safe_set_exits"] & mine).sum())
    return bad, checked


@pytest.mark.parametrize("name, comm, mode", CASES)
def test_no_action_in_the_safe_set_leaves_it(name, comm, mode):
    env = safecav.make(
        name, num_envs=32, seed=101, comm=comm, shield=mode, invalid_action="substitute"
    )
    snaps = _snapshots(env, steps=48, every=12, seed=5)
    bad, checked = exits_of_safe_actions(env, snaps)
    assert checked > 500, checked
    assert bad == 0, (bad, checked)


@pytest.mark.parametrize(
    "name, fault",
    [("intersection", f) for f in CHANNEL_FAULTS] + [("highway-hard", "loss-latency-noise")],
)
def test_no_safe_action_leaves_the_safe_set_over_an_impaired_channel(name, fault):
    env = safecav.make(
        name,
        num_envs=24,
        seed=101,
        shield="mask",
        invalid_action="substitute",
        **CHANNEL_FAULTS[fault],
    )
    _assert_no_exits(env, steps=36, least_checked=300)


@pytest.mark.parametrize("comm", [True, False])
def test_no_safe_action_leaves_the_safe_set_with_the_strict_preset(comm):
    # Every crossing car, seen or hidden, may be a runner: clearing rows for the phantoms too.
    env = safecav.make(
        "intersection",
        num_envs=24,
        seed=101,
        comm=comm,
        shield="mask",
        shield_preset="strict",
        invalid_action="substitute",
    )
    _assert_no_exits(env, steps=36, least_checked=300)


def test_a_broken_shield_fails_the_property(monkeypatch):
    # Broken: mask mode accepts an action when some control in its band is safe, while the env
    # carries out the nominal control (checked one control, applied another).
    real_solve = shield_module.Shield.solve

    def lax_solve(self, obs, available, sight=None):
        res = real_solve(self, obs, available, sight)
        res.safe = res.feasible & available.to(torch.bool)
        res.emergency = res.emergency & ~res.safe.any(-1)
        return res

    monkeypatch.setattr(shield_module.Shield, "solve", lax_solve)
    env = safecav.make(
        "highway-hard", num_envs=32, seed=101, comm=True, shield="mask", invalid_action="substitute"
    )
    snaps = _snapshots(env, steps=48, every=12, seed=5)
    bad, checked = exits_of_safe_actions(env, snaps)
    assert bad > 0, checked


def phantom_misses(env, steps: int = 60) -> tuple[int, int]:
    """(unknown vehicles on a crossing approach nearer the junction than their lane's phantom
    (by more than one phantom spacing, the sampling of sight), unknown approaching vehicles
    seen), from the agents' observations and the shield's sight memory under the shielded
    random policy; the truth comes from the world state. Vehicles behind a car the shield
    trusts to wait at its red light (a blocked lane) are the trust's, not the phantom's."""
    from safecav.safety.phantoms import phantoms

    shield = env.shield
    geo = shield._geometry
    spacing = shield.config.phantom_spacing
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(9)
    misses = total = 0
    a = env.num_agents
    for _ in range(steps):
        ph = phantoms(obs, shield._setting(), env.memory.sight)
        phantom_s = env.road.junction_entry_s[geo.lane_road] - ph.t  # [B, A, M]
        # Every vehicle before its junction entry that the agent does not know.
        s = env.state.s.unsqueeze(1)  # [B, 1, N]
        lane_id = geo.first_node[env.state.road] + env.state.lane  # [B, N] lane node
        before = (s < env.road.junction_entry_s[env.state.road].unsqueeze(1)) & env.state.alive[
            :, None
        ]
        unknown = before & ~obs["known"]
        unknown[:, :, :a] = False  # the agents themselves

        def per_vehicle(x, lane_id=lane_id):
            return x.gather(2, lane_id.unsqueeze(1).expand(-1, a, -1))  # [B, A, M] -> [B, A, N]

        check = unknown & per_vehicle(ph.crossing) & ~per_vehicle(ph.blocked)
        total += int(check.sum())
        missed = ~per_vehicle(ph.has) | (s > per_vehicle(phantom_s) + spacing)
        misses += int((check & missed).sum())
        obs, _, _, _, _, info = env.step(safe_random_actions(info, env, gen))
    return misses, total


@pytest.mark.parametrize(
    "kw",
    [
        dict(comm=False),
        dict(v2x_latency=0.5, v2x_loss=0.3),
        # Lossy too: without loss the CAVs' own packets keep every approaching car known.
        dict(v2x_fault="silent-radar", v2x_fault_onset=1.0, v2x_loss=0.3, v2x_latency=0.3),
    ],
    ids=["no-comm", "radar-late-and-lossy", "radar-silent"],
)
def test_no_hidden_vehicle_is_nearer_the_junction_than_its_phantom(kw):
    # Without communication, or with a radar whose view comes late, lost or not at all (with
    # a perfect one, the radar sees every approach near the junction).
    # 10 s: what the silent radar last reported (at 1 s) is remembered up to `v2x_max_age`.
    env = safecav.make("intersection", num_envs=64, seed=303, shield="mask", **kw)
    misses, total = phantom_misses(env, steps=100)
    assert total > 200, total
    assert misses == 0, (misses, total)


def test_a_remembered_lane_hides_no_vehicle():
    # The sight memory (a lane seen empty stays so but for its worst-case refill) on the
    # intersection's normal traffic, where the cross-street car waits at its red light.
    # (With communication the radar sees every approach near the junction.)
    env = safecav.make("intersection-normal", num_envs=64, seed=404, shield="mask", comm=False)
    misses, total = phantom_misses(env, steps=100)
    assert total > 200, total
    assert misses == 0, (misses, total)


def test_a_memory_that_forgets_known_vehicles_misses_hidden_ones(monkeypatch):
    # Broken: the memory hands on the phantom as far out as sight and memory put it, past the
    # known vehicles of its lane, so a known car that is hidden next step is covered by nothing.
    from safecav.safety import phantoms as phantom_module

    real_phantoms = phantom_module.phantoms

    def phantoms(obs, st, memory=None):
        ph = real_phantoms(obs, st, memory)
        return ph._replace(memory=phantom_module.SightMemory(edge=ph.t, speed=ph.speed))

    monkeypatch.setattr(phantom_module, "phantoms", phantoms)
    env = safecav.make("intersection", num_envs=64, seed=303, comm=False, shield="mask")
    misses, total = phantom_misses(env, steps=100)
    assert misses > 0, total


def phantom_memory_jumps(env, steps: int = 60) -> tuple[int, int]:
    """(phantoms that came nearer the junction than their lane's memory of the step before,
    driven one step, allowed, lanes with a memory followed), under the shielded random
    policy: the memory must reach the next step's shield (the env carries it)."""
    from safecav.safety.phantoms import NO_MEMORY, phantom_motion, phantoms

    shield = env.shield
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(13)
    jumps = followed = 0
    before = None
    for _ in range(steps):
        st = shield._setting()
        ph = phantoms(obs, st, env.memory.sight)
        if before is not None:
            travel, _ = phantom_motion(st.vehicle, before.speed, st.params.dt, st.substeps)
            live = (before.edge > 0.5 * NO_MEMORY) & ph.has
            jumps += int((live & (ph.t < before.edge - travel - 1e-4)).sum())
            followed += int(live.sum())
        before = ph.memory
        obs, _, _, _, _, info = env.step(safe_random_actions(info, env, gen))
        done = info.get("final_index")
        if done is not None:
            before = before._replace(edge=before.edge.index_fill(0, done, NO_MEMORY))
    return jumps, followed


def test_a_hidden_lane_brings_its_phantom_no_nearer_than_remembered():
    env = safecav.make("intersection", num_envs=32, seed=303, comm=False, shield="mask")
    jumps, followed = phantom_memory_jumps(env)
    assert followed > 1000, followed
    assert jumps == 0, (jumps, followed)


def test_an_env_that_drops_the_sight_memory_lets_phantoms_jump(monkeypatch):
    env = safecav.make("intersection", num_envs=32, seed=303, comm=False, shield="mask")
    monkeypatch.setattr(env, "carry_sight", lambda decision, done: None)
    monkeypatch.setattr(env.memory, "sight", None)
    jumps, followed = phantom_memory_jumps(env)
    assert jumps > 0, followed


def test_coverage_without_vehicle_occlusion_misses_hidden_vehicles(monkeypatch):
    # Broken: the coverage takes every point in range and outside buildings as seen, although
    # vehicles hide what lies behind them from the sensors.
    env = safecav.make("intersection", num_envs=64, seed=303, comm=False, shield="mask")
    real = env.shield._setting

    def no_occlusion():
        import dataclasses

        return dataclasses.replace(real(), vehicle_occlusion=False)

    monkeypatch.setattr(env.shield, "_setting", no_occlusion)
    misses, total = phantom_misses(env)
    assert misses > 0, total


def radar_phantom_jumps(env, steps: int = 60) -> tuple[int, int]:
    """(phantoms the radar's edge placed that the next step puts nearer the junction than
    their row's one-step prediction, such phantoms followed), under the shielded random policy.
    The row predicts the phantom at its speed under full throttle; the next step places it
    afresh, whether or not the radar's next packet came."""
    from safecav.safety.context import full_throttle, predict
    from safecav.safety.phantoms import sight_phantoms

    shield = env.shield
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(11)
    jumps = followed = 0
    before = None
    for _ in range(steps):
        st = shield._setting()
        ph = sight_phantoms(obs, st)  # the radar's view alone, without the sight memory
        if before is not None:
            t, speed, placed = before
            accel = full_throttle(st.vehicle, speed).clamp(min=0.0)
            travel, _ = predict(speed, accel, st.params.dt, st.substeps)
            both = placed & ph.has
            jumps += int((both & (t - ph.t > travel + 1e-4)).sum())
            followed += int(both.sum())
        before = (ph.t, ph.speed, ph.by_radar)
        obs, _, _, _, _, info = env.step(safe_random_actions(info, env, gen))
    return jumps, followed


RADAR_CHANNELS = {
    "radar-silent": dict(v2x_fault="silent-radar", v2x_fault_onset=1.0),
    "radar-late-and-lossy": dict(v2x_latency=0.3, v2x_loss=0.3, v2x_loss_model="bursty"),
}


@pytest.mark.parametrize("channel", list(RADAR_CHANNELS))
def test_a_phantom_at_the_radar_edge_moves_no_further_than_predicted(channel):
    # What the radar saw empty stops being vouched for no faster than the phantom that stands
    # at its edge drives, so a packet that does not come cannot bring the phantom nearer than
    # its row assumed (the silent radar's leak: the edge retreated at the engine's top speed
    # while the phantom drove at its point's speed).
    env = safecav.make(
        "intersection", num_envs=32, seed=303, shield="mask", **RADAR_CHANNELS[channel]
    )
    jumps, followed = radar_phantom_jumps(env)
    assert followed > 500, followed
    assert jumps == 0, (jumps, followed)


def test_a_radar_edge_retreating_faster_than_its_phantom_fails_the_property(monkeypatch):
    # Broken: the earlier rule, the view shrinking at the engine's top speed while the phantom
    # at its edge drives at the speed of the disc's edge (the silent radar's leak).
    from safecav.safety import phantoms as phantom_module

    def top_speed_edge(obs, st):
        view, age = st.radar_view, obs["radar_age"].unsqueeze(-1)
        edge = view.edge[0] - st.vehicle.engine_top_speed * age
        edge = torch.where(age <= st.channel.max_age, edge, -torch.inf)
        return edge, view.speed[0].expand_as(edge)

    monkeypatch.setattr(phantom_module, "radar_edge_now", top_speed_edge)
    env = safecav.make(
        "intersection", num_envs=32, seed=303, shield="mask", **RADAR_CHANNELS["radar-silent"]
    )
    jumps, followed = radar_phantom_jumps(env)
    assert jumps > 0, followed


def handover_misses(env, steps: int, seed: int = 7) -> tuple[int, int]:
    """(rear rows the responsibility protocol dropped for a CAV behind the ego whose own front
    rows do not check the ego in every group, rear rows it dropped), over the shielded random
    policy. A dropped row is one the worst-case protocol keeps; the CAV's rows are built from
    its own observation, as its shield builds them."""
    import dataclasses

    from safecav.safety.barriers import BIG
    from safecav.safety.relevant import same_road_rows

    a = env.num_agents
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(seed)
    misses = drops = 0
    for _ in range(steps):
        st = env.shield._setting()
        front, rear = same_road_rows(obs, st)
        _, rear_all = same_road_rows(obs, dataclasses.replace(st, cav_protocol="worst-case"))
        shape = torch.broadcast_shapes(rear.pen.shape, rear_all.pen.shape)
        dropped = (rear.pen.expand(shape) >= 0.5 * BIG) & (rear_all.pen.expand(shape) < 0.5 * BIG)
        dropped = dropped.any(0)[..., :a]  # [B, ego, k]
        checks = (front.pen < 0.5 * BIG).expand(shape).all(0)[..., :a]  # [B, k, ego]
        misses += int((dropped & ~checks.transpose(1, 2)).sum())
        drops += int(dropped.sum())
        obs, _, _, _, _, info = env.step(safe_random_actions(info, env, gen))
    return misses, drops


HANDOVER_CASES = {
    "perfect": {},
    "bursty-latency": dict(v2x_latency=0.3, v2x_loss=0.5, v2x_loss_model="bursty"),
    "loss-latency-noise": CHANNEL_FAULTS["loss-latency-noise"],
    # A sender flagged for its shifted position still hands its follower row over.
    "shifted-sender": dict(v2x_fault="shifted-position", v2x_latency=0.1),
}
"""Channels of the handover property ("bursty-latency" is the one the broken rule fails on)."""


@pytest.mark.parametrize("name", ["intersection", "highway-hard"])
@pytest.mark.parametrize("channel", list(HANDOVER_CASES))
def test_a_dropped_rear_row_is_checked_by_the_follower(name, channel):
    # Executed = verified for the handover: the ego drops the row of a CAV behind it only
    # while that CAV's own shield checks the ego as its front vehicle in every action.
    env = safecav.make(name, num_envs=48, seed=101, shield="mask", **HANDOVER_CASES[channel])
    misses, drops = handover_misses(env, steps=120)
    assert drops > 1000, drops  # the handover happened
    assert misses == 0, (misses, drops)


def test_a_handover_trusting_stale_target_lanes_fails_the_property(monkeypatch):
    # Broken: over the channel, the perfect channel's rule (any linked CAV, both target lanes
    # as last shared), which trusts the follower to know what only a late packet could tell.
    import dataclasses

    from safecav.safety import relevant

    perfect_rule = relevant.follower_keeps
    monkeypatch.setattr(
        relevant,
        "follower_keeps",
        lambda obs, st: perfect_rule(obs, dataclasses.replace(st, channel=None)),
    )
    kw = HANDOVER_CASES["bursty-latency"]
    env = safecav.make("highway-hard", num_envs=48, seed=101, shield="mask", **kw)
    misses, drops = handover_misses(env, steps=120)
    assert misses > 0, drops

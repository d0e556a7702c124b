"""The SUMO backend (safecav/backends): the same scenarios, spawns, observation and shield in a
second simulator. Needs libsumo (installed by .ci/run through the `sumo` extra)."""

from __future__ import annotations

import dataclasses
import json
import subprocess

import pytest
import torch

libsumo = pytest.importorskip(
    "libsumo", reason="libsumo is not installed (pip install -c constraints.txt -e '.[sumo]')"
)

import safecav  # noqa: E402
from safecav.backends.network import build_network, sumo_home  # noqa: E402
from safecav.backends.sumo import make_sumo  # noqa: E402
from safecav.config import ConfigError  # noqa: E402
from safecav.experiments.cli import main  # noqa: E402
from safecav.sim.road import SIGNAL_RED  # noqa: E402
from safecav.sim.state import ROLE_CAV, ROLE_HAZV  # noqa: E402

SEED = 1_000_000
KEEP = 0  # KEEP_LANE_SPEED

CAV_BOUND = 0.05
"""Keep-lane CAVs, SUMO against embedded, over 5 s [m]: both carry out the same speeds; SUMO's
ballistic position update differs from the embedded Euler sub-steps by h^2 |a| per step
(h = 0.05 s), about nothing at a held speed."""

HAZV_BOUND = 0.5
"""The commanded hazard vehicle over 5 s [m]: h^2 * sum |a| is at most 0.0025 m per m/s of
speed change, 0.55 m for a full stop from 22 m/s (measured below 0.4 m on 12 lanes)."""


def _pair(name: str, lane: int, **kw):
    sumo = make_sumo(name, seed=SEED, lane=lane, **kw)
    emb = safecav.make(name, num_envs=1, seed=SEED, first_lane=lane, **kw)
    sumo.reset()
    emb.reset()
    return sumo, emb


@pytest.mark.parametrize("lane", [0, 3, 7])
def test_keep_lane_highway_agrees_with_embedded(lane):
    sumo, emb = _pair("highway", lane)
    assert torch.allclose(sumo.state.pos, emb.state.pos, atol=1e-3)  # the same spawn
    role = emb.state.role[0]
    keep = torch.full((1, emb.num_agents), KEEP, dtype=torch.long)
    worst = torch.zeros(emb.num_vehicles)
    for _ in range(50):  # 5 s
        _, _, _, t1, _, i1 = sumo.step(keep)
        _, _, _, t2, _, i2 = emb.step(keep)
        if bool(t1) != bool(t2):
            # A collision with the braking HAZV, whose position the two simulators put up to
            # HAZV_BOUND apart, may come one step apart: the other ends at the next step.
            late = emb if bool(t1) else sumo
            _, _, _, t_late, _, i_late = late.step(keep)
            assert bool(t_late)
            i1, i2 = (i1, i_late) if bool(t1) else (i_late, i2)
            t1 = t2 = t_late
        if bool(t1):
            assert bool(i1["episode"]["collided"]) == bool(i2["episode"]["collided"])
            break
        worst = torch.maximum(worst, (sumo.state.pos[0] - emb.state.pos[0]).norm(dim=-1))
    sumo.close()
    assert float(worst[role == ROLE_CAV].max()) < CAV_BOUND
    assert float(worst[role == ROLE_HAZV].max()) < HAZV_BOUND


def test_highway_hazard_brakes_hard_in_sumo():
    sumo = make_sumo("highway", seed=SEED, lane=2)
    sumo.reset()
    h = sumo.num_vehicles - 1
    onset = float(sumo.state.hazard_onset[0])
    keep = torch.full((1, sumo.num_agents), KEEP, dtype=torch.long)
    before, after = [], []
    while float(sumo.state.time[0]) < onset + 2.0:
        t = float(sumo.state.time[0])
        v0 = float(sumo.state.speed[0, h])
        _, _, _, term, _, info = sumo.step(keep)
        state = info["final_state"] if bool(term) else sumo.state
        decel = (v0 - float(state.speed[0, h])) / sumo.config.dt
        (after if t >= onset else before).append(decel)
        if bool(term):
            break
    sumo.close()
    assert max(before) < 1.0  # no hard braking before the onset
    # brake pedal 0.9..1.0 of a 6 m/s^2 brake: at least 5.4 m/s^2 while it still moves
    assert min(after[:10]) > 5.3


def test_intersection_hazard_runs_the_red_in_sumo():
    sumo = make_sumo("intersection", seed=SEED, lane=1)
    sumo.reset()
    road = sumo.road
    h, waiting = sumo.num_vehicles - 1, sumo.num_agents + 1
    keep = torch.full((1, sumo.num_agents), KEEP, dtype=torch.long)
    ran_red, waiter_entered = False, False
    for _ in range(60):
        signal = sumo.sumo_signal()
        assert torch.equal(signal, sumo.signal_state(sumo.state))  # SUMO shows the plan
        _, _, _, term, _, info = sumo.step(keep)
        state = info["final_state"] if bool(term) else sumo.state
        in_box = road.in_junction(state.pos[0])
        red = sumo.signal_state(state)[0, state.road[0]] == SIGNAL_RED
        ran_red |= bool(in_box[h] & red[h])
        waiter_entered |= bool(in_box[waiting])
        if bool(term):
            break
    sumo.close()
    assert ran_red  # the HAZV, commanded through TraCI, enters the junction at red
    assert not waiter_entered  # the UCV beside it, driven by SUMO, waits at the red light


@pytest.mark.parametrize("name", ["highway", "intersection"])
def test_shield_rows_from_sumo_states_equal_embedded(name):
    sumo = make_sumo(name, seed=SEED, shield="mask", lane=4)
    obs, info = sumo.reset()
    emb = safecav.make(name, num_envs=1, seed=SEED, shield="mask", first_lane=4)
    gen = torch.Generator().manual_seed(0)
    for step in range(15):
        state = sumo.state
        emb.load_state_dict(
            {
                "state": {f.name: getattr(state, f.name) for f in dataclasses.fields(state)},
                "stats": emb.state_dict()["stats"],
            }
        )
        e_obs, e_info = emb.current()
        for key in obs:
            assert torch.equal(obs[key], e_obs[key]), key
        assert torch.equal(info["safe_actions"], e_info["safe_actions"])
        for mine, theirs in zip(info["shield"].rows, e_info["shield"].rows, strict=True):
            for f in dataclasses.fields(mine):
                a, b = getattr(mine, f.name), getattr(theirs, f.name)
                if isinstance(a, torch.Tensor):
                    assert torch.equal(a, b), (step, f.name)
        safe = info["safe_actions"] & info["available_actions"]
        weights = safe[0].float() + 1e-9
        actions = torch.multinomial(weights, 1, generator=gen).view(1, -1)
        actions = torch.where(safe.any(-1), actions, sumo.emergency_stop)
        obs, _, _, term, _, info = sumo.step(actions)
        if bool(term):
            break
    sumo.close()


def test_run_episodes_and_cli_on_sumo(capsys):
    code = main(
        [
            "evaluate",
            "--backend",
            "sumo",
            "--scenario",
            "highway-normal",
            "--policy",
            "keep-lane",
            "--shield",
            "mask",
            "--episodes",
            "2",
            "--num-envs",
            "2",
            "--set",
            "horizon=3.0",
            "--json",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["backend"] == "sumo"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--backend", "carla"], "--backend must be one of embedded, sumo"),
        (["--jobs", "2"], "--jobs needs --backend sumo"),
        (["--backend", "sumo", "--ucv-model", "wiedemann"], "ucv_model: must be one of idm"),
        (["--backend", "sumo", "--net", "missing.net.xml"], "no such file"),
    ],
)
def test_bad_backend_input_is_a_clear_error(argv, message, capsys):
    code = main(["evaluate", "--scenario", "highway", "--episodes", "1", *argv])
    assert code == 2
    assert message in capsys.readouterr().err


def test_user_network_must_hold_the_road_map(tmp_path, capsys):
    # The intersection's network does not hold the highway: refused, naming the road.
    intersection = safecav.make("intersection").scenario.road_map()
    other = build_network(intersection, tmp_path)
    code = main(
        ["evaluate", "--backend", "sumo", "--scenario", "highway", "--net", str(other)]
        + ["--episodes", "1"]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "road 0 (3 lanes of 3.5 m" in err and "is not in the network" in err
    broken = tmp_path / "broken.net.xml"
    broken.write_text("<net><edge", encoding="utf-8")
    with pytest.raises(ConfigError, match="not a readable SUMO network"):
        make_sumo("highway", network=broken)


def test_user_network_split_into_edges_runs(tmp_path):
    # A user's highway of two edges (700 m + 800 m) holds the map: it runs, same spawn.
    nodes = tmp_path / "n.nod.xml"
    edges = tmp_path / "e.edg.xml"
    nodes.write_text(
        '<nodes><node id="a" x="0" y="8.75"/><node id="m" x="700" y="8.75"/>'
        '<node id="b" x="1500" y="8.75"/></nodes>',
        encoding="utf-8",
    )
    edges.write_text(
        '<edges><edge id="e1" from="a" to="m" numLanes="3" speed="50" width="3.5"/>'
        '<edge id="e2" from="m" to="b" numLanes="3" speed="50" width="3.5"/></edges>',
        encoding="utf-8",
    )
    net = tmp_path / "user.net.xml"
    subprocess.run(
        [str(sumo_home() / "bin" / "netconvert"), "-n", str(nodes), "-e", str(edges)]
        + ["-o", str(net), "--offset.disable-normalization", "true", "--no-warnings", "true"],
        check=True,
        capture_output=True,
    )
    sumo = make_sumo("highway", seed=SEED, network=net)
    sumo.reset()
    emb = safecav.make("highway", num_envs=1, seed=SEED)
    emb.reset()
    assert torch.allclose(sumo.state.pos, emb.state.pos, atol=1e-3)
    keep = torch.full((1, sumo.num_agents), KEEP, dtype=torch.long)
    for _ in range(10):
        sumo.step(keep)
        emb.step(keep)
    cav = emb.state.role[0] == ROLE_CAV
    assert float((sumo.state.pos[0] - emb.state.pos[0]).norm(dim=-1)[cav].max()) < CAV_BOUND
    sumo.close()


def test_checkpoint_in_sumo_parallel_equals_serial(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "--scenario", "highway", "--method", "fc-ca2c", "--steps", "128"]
    argv += ["--num-envs", "8", "--out", str(run), "--set", "horizon=2.0"]
    assert main(argv) == 0
    capsys.readouterr()
    results = []
    for jobs in ("1", "2"):
        code = main(
            ["evaluate", "--backend", "sumo", "--checkpoint", str(run), "--episodes", "2"]
            + ["--num-envs", "2", "--jobs", jobs, "--json"]
        )
        assert code == 0
        results.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    serial, parallel = results
    assert serial["shield"] == "mask" and "env" in serial["from_run"]  # the run's settings
    for key in ("collision_free_rate", "mean_return", "safe_set_exits_per_1000_steps"):
        assert serial[key] == parallel[key], key


def test_krauss_ucvs_replay_the_same_episode():
    from safecav.backends.sumo import SumoConfig

    runs = []
    for _ in range(2):
        sumo = make_sumo("highway", seed=SEED, lane=5, sumo=SumoConfig(ucv_model="krauss"))
        sumo.reset()
        keep = torch.full((1, sumo.num_agents), KEEP, dtype=torch.long)
        trace = []
        for _ in range(20):
            sumo.step(keep)
            trace.append(sumo.state.pos.clone())
        sumo.close()
        runs.append(torch.stack(trace))
    assert torch.equal(runs[0], runs[1])  # SUMO's driver noise is seeded by the episode


@pytest.mark.parametrize("name", ["highway", "intersection"])
def test_generated_network_lanes_lie_on_the_road_map(name, tmp_path):
    import sumolib

    from safecav.backends.network import lane_centre_error, road_edges

    road = safecav.make(name).scenario.road_map()
    net = sumolib.net.readNet(str(build_network(road, tmp_path)))
    for r, sr in enumerate(road_edges(road)):
        for edge, s0, s1 in zip(sr.edges, sr.starts, sr.ends, strict=True):
            lanes = net.getEdge(edge).getLanes()
            assert len(lanes) == int(road.num_lanes[r])
            for index, lane in enumerate(lanes):  # SUMO lane 0 is the map's lane 0
                assert lane_centre_error(road, r, index, lane.getShape()) < 1e-3
                assert abs(lane.getLength() - (s1 - s0)) < 1e-3


def test_the_v2x_channel_runs_in_sumo_and_loss_one_is_no_comm():
    """The channel's memory follows SUMO's steps and restarts with its episodes: with every
    packet lost SUMO sees exactly what it sees without communication."""
    runs = []
    for kw in (dict(comm=False), dict(comm=True, v2x_loss=1.0), dict(v2x_latency=0.2)):
        env = make_sumo("intersection", seed=SEED, shield="mask", **kw)
        obs, info = env.reset()
        seen = [obs]
        for _ in range(20):
            safe = info["safe_actions"]
            act = torch.where(safe.any(-1), safe.to(torch.uint8).argmax(-1), env.emergency_stop)
            obs, *_, info = env.step(act)
            seen.append(obs)
        env.close()
        runs.append(seen)
    for a, b in zip(runs[0], runs[1], strict=True):
        for key in a:
            assert torch.equal(a[key], b[key]), key
    assert any(bool((o["age"] > 0).any()) for o in runs[2])  # late packets arrived

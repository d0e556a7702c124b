"""A user's network and demand in the SUMO backend (`--net FILE.net.xml --routes FILE.rou.xml`):
networks built with netconvert at other positions and angles, SUMO's own vehicles, the vehicles
of the CAV type shielded agents. Needs libsumo (installed by .ci/run through the `sumo` extra)."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest
import torch

libsumo = pytest.importorskip(
    "libsumo", reason="libsumo is not installed (pip install -c constraints.txt -e '.[sumo]')"
)

from safecav.backends.network import sumo_home  # noqa: E402
from safecav.backends.routes import make_routes  # noqa: E402
from safecav.config import ConfigError  # noqa: E402
from safecav.experiments.cli import main  # noqa: E402

POSITION_BOUND = 1.0e-3
"""Map positions turned back into the network against SUMO's own [m] (float32 state)."""

ANGLE_BOUND = 5.0e-4
"""The map's angle read from the network against the angle the network was built at [rad]:
a .net.xml stores coordinates to 0.01 m, 1.7e-4 rad over a 60 m edge."""


def _netconvert(folder: Path, name: str, nodes: list[str], edges: list[str], *extra: str):
    nod, edg = folder / f"{name}.nod.xml", folder / f"{name}.edg.xml"
    out = folder / f"{name}.net.xml"
    nod.write_text("<nodes>" + "".join(nodes) + "</nodes>", encoding="utf-8")
    edg.write_text("<edges>" + "".join(edges) + "</edges>", encoding="utf-8")
    cmd = [str(sumo_home() / "bin" / "netconvert"), "-n", str(nod), "-e", str(edg)]
    cmd += ["-o", str(out), "--offset.disable-normalization", "true", "--no-turnarounds", "true"]
    cmd += ["--no-warnings", "true", *extra]
    subprocess.run(cmd, check=True, capture_output=True)
    return out


def _highway(
    folder: Path,
    x0: float,
    y0: float,
    degrees: float,
    *,
    curved: bool = False,
    lane0_width: float | None = None,
    lanes: int = 3,
    length: float = 500.0,
):
    """A straight road of two edges from (x0, y0) at `degrees` (one bent edge with `curved`,
    lane 0 narrower with `lane0_width`)."""
    a = math.radians(degrees)
    pts = [(x0 + s * math.cos(a), y0 + s * math.sin(a)) for s in (0.0, length / 2, length)]
    nodes = [f'<node id="h{k}" x="{x:.4f}" y="{y:.4f}"/>' for k, (x, y) in enumerate(pts)]
    edges = []
    for k in range(2):
        shape = ""
        if curved and k == 0:
            (xa, ya), (xb, yb) = pts[0], pts[1]
            mx, my = (xa + xb) / 2 - 20 * math.sin(a), (ya + yb) / 2 + 20 * math.cos(a)
            shape = f' shape="{xa:.4f},{ya:.4f} {mx:.4f},{my:.4f} {xb:.4f},{yb:.4f}"'
        inner = f'<lane index="0" width="{lane0_width}"/>' if lane0_width and k == 0 else ""
        edges.append(
            f'<edge id="hw{k}" from="h{k}" to="h{k + 1}" numLanes="{lanes}" speed="33" '
            f'width="3.5"{shape}>{inner}</edge>'
        )
    return _netconvert(folder, "highway", nodes, edges)


def _junction(
    folder: Path,
    cx: float,
    cy: float,
    degrees: float,
    *,
    arms=(0, 90, 180, 270),
    kind: str = "traffic_light",
    arm: float = 150.0,
):
    """A junction at (cx, cy) whose arms point at `degrees` + `arms` (degrees)."""
    nodes = [f'<node id="C" x="{cx}" y="{cy}" type="{kind}" radius="0" keepClear="false"/>']
    edges = []
    for k, off in enumerate(arms):
        ang = math.radians(degrees + off)
        nodes.append(
            f'<node id="A{k}" x="{cx + arm * math.cos(ang):.4f}" '
            f'y="{cy + arm * math.sin(ang):.4f}"/>'
        )
        for eid, a, b in ((f"A{k}in", f"A{k}", "C"), (f"A{k}out", "C", f"A{k}")):
            edges.append(
                f'<edge id="{eid}" from="{a}" to="{b}" numLanes="2" speed="15" width="3.5"/>'
            )
    return _netconvert(
        folder,
        "junction",
        nodes,
        edges,
        "--junctions.corner-detail",
        "0",
        "--tls.default-type",
        "static",
    )


VTYPES = (
    '<vType id="cav" length="5" width="1.8" accel="3" decel="6" sigma="0"/>'
    '<vType id="car" length="4.5" width="1.8" carFollowModel="IDM" sigma="0"/>'
)


def _routes(folder: Path, flows: list[str], vtypes: str = VTYPES) -> Path:
    out = folder / "demand.rou.xml"
    out.write_text(f"<routes>{vtypes}{''.join(flows)}</routes>", encoding="utf-8")
    return out


HIGHWAY_FLOWS = [
    '<flow id="c" type="cav" begin="0" number="3" period="2" from="hw0" to="hw1" '
    'departLane="random" departSpeed="15"/>',
    '<flow id="u" type="car" begin="0" number="8" period="1" from="hw0" to="hw1" '
    'departLane="random" departSpeed="18"/>',
]

JUNCTION_FLOWS = [
    '<flow id="c" type="cav" begin="0" number="3" period="3" from="A3in" to="A1out" '
    'departLane="random" departSpeed="10"/>',
    '<flow id="u" type="car" begin="0" number="4" period="2" from="A2in" to="A0out" '
    'departLane="random" departSpeed="10"/>',
    '<flow id="t" type="car" begin="1" number="2" period="4" from="A1in" to="A2out" '
    'departSpeed="10"/>',
]


def _check_slots(env) -> None:
    """Agent slots hold exactly the CAV-type vehicles on the mapped roads, UCV slots the
    others; map positions turned back into the network are SUMO's."""
    st = env.state
    mapped = set(env._edge_road)
    for slot, vid in enumerate(env.slot_ids()):
        alive = bool(st.alive[0, slot])
        assert alive == (vid is not None)
        if vid is None:
            continue
        # A vehicle whose type TraCI changed (the CAVs' lateral speed) gets its own copy of it.
        is_cav = libsumo.vehicle.getTypeID(vid).split("@")[0] == "cav"
        assert (slot < env.num_agents) == is_cav, (slot, vid)  # enough agent slots here
        centre = env.frame.to_network(st.pos[0, slot].double())
        heading = float(st.heading[0, slot]) + env.frame.angle
        half = float(st.length[0, slot]) / 2
        fx, fy = libsumo.vehicle.getPosition(vid)
        front = (
            float(centre[0]) + half * math.cos(heading),
            float(centre[1]) + half * math.sin(heading),
        )
        assert math.hypot(front[0] - fx, front[1] - fy) < POSITION_BOUND, vid
    on_map = {v for v in libsumo.vehicle.getIDList() if libsumo.vehicle.getRoadID(v) in mapped}
    assert on_map <= set(v for v in env.slot_ids() if v is not None)


def _run_shielded(env, steps: int, seed: int = 0):
    """`steps` of a random policy over each agent's safe actions; the per-step checks; returns
    how many decisions the shield narrowed and the episode metrics (None: not finished)."""
    gen = torch.Generator().manual_seed(seed)
    obs, info = env.reset()
    narrowed, agents_seen = 0, set()
    _check_slots(env)
    for _ in range(steps):
        safe = info["safe_actions"] & info["available_actions"]
        alive = env.state.alive[0, : env.num_agents]
        narrowed += int(((info["available_actions"] & ~info["safe_actions"]).any(-1) & alive).sum())
        weights = safe[0].float() + 1e-9
        actions = torch.multinomial(weights, 1, generator=gen).view(1, -1)
        actions = torch.where(safe.any(-1), actions, env.emergency_stop)
        obs, _, _, term, trunc, info = env.step(actions)
        done = actions[0]
        # Only actions of the shield's safe set (or the emergency stop) were carried out.
        executed = info["executed_actions"][0]
        assert torch.equal(executed, done)
        for k in range(env.num_agents):
            if bool(alive[k]) and int(executed[k]) != env.emergency_stop:
                assert bool(safe[0, k, executed[k]])
        if bool(term | trunc):
            return narrowed, agents_seen, info["episode"]
        _check_slots(env)
        agents_seen |= {v for v in env.agent_ids() if v is not None}
    return narrowed, agents_seen, None


def test_turned_and_moved_highway_runs_the_users_demand(tmp_path):
    net = _highway(tmp_path, 120.0, -40.0, 30.0)
    routes = _routes(tmp_path, HIGHWAY_FLOWS)
    env = make_routes("highway", net, routes, shield="mask", seed=5, horizon=8.0)
    assert abs(env.frame.angle - math.radians(30.0)) < ANGLE_BOUND
    assert int(env.road.num_lanes[0]) == 3 and abs(float(env.road.length[0]) - 500.0) < 0.05
    try:
        narrowed, agents, episode = _run_shielded(env, 90)
    finally:
        env.close()
    assert agents == {"c.0", "c.1", "c.2"}  # every CAV of the type became an agent
    assert episode is not None and int(episode["length"]) == 80  # the horizon
    assert not bool(episode["collided"])
    assert narrowed > 0  # the shield saw the UCVs SUMO drives and removed actions


def test_moved_and_turned_junction_runs_the_users_demand(tmp_path):
    net = _junction(tmp_path, 300.0, 200.0, 20.0, arm=60.0)
    routes = _routes(tmp_path, JUNCTION_FLOWS)
    env = make_routes("intersection", net, routes, shield="mask", seed=3, horizon=10.0)
    assert env.road.has_junction and abs(env.frame.angle - math.radians(20.0)) < ANGLE_BOUND
    x, y = env.frame.origin
    assert math.hypot(x - 300.0, y - 200.0) < 0.05  # the map's centre is the junction's
    roads_seen: dict[str, set[int]] = {}
    try:
        obs, info = env.reset()
        for _ in range(100):
            assert torch.equal(env.sumo_signal(), env.signal_state(env.state))
            safe = info["safe_actions"] & info["available_actions"]
            act = torch.where(safe.any(-1), safe.to(torch.uint8).argmax(-1), env.emergency_stop)
            obs, _, _, term, trunc, info = env.step(act)
            if bool(term | trunc):
                break
            _check_slots(env)
            for slot, vid in enumerate(env.slot_ids()):
                if vid is not None:
                    roads_seen.setdefault(vid, set()).add(int(env.state.road[0, slot]))
    finally:
        env.close()
    assert roads_seen["c.0"] == {0}  # the CAVs drive road 0 straight on
    assert roads_seen["t.0"] == {3, 2}  # a UCV turning right moves onto the westbound road


def test_cli_runs_a_users_network_and_routes(tmp_path, capsys):
    net = _highway(tmp_path, -30.0, 500.0, -75.0)
    routes = _routes(tmp_path, HIGHWAY_FLOWS)
    code = main(
        ["evaluate", "--backend", "sumo", "--scenario", "highway", "--net", str(net)]
        + ["--routes", str(routes), "--cav-type", "cav", "--shield", "mask", "--episodes", "1"]
        + ["--num-envs", "1", "--set", "horizon=3.0", "--json"]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 1 and summary["backend"] == "sumo"


def _bad(tmp_path: Path, case: str) -> list[str]:
    """evaluate arguments of one bad input (only its files are built)."""

    def hw(**kw) -> str:
        return str(_highway(tmp_path, 10.0, 20.0, 45.0, **kw))

    def jn(**kw) -> str:
        return str(_junction(tmp_path, 0.0, 0.0, 10.0, **kw))

    def rou(flows=HIGHWAY_FLOWS) -> str:
        return str(_routes(tmp_path, flows))

    bus = HIGHWAY_FLOWS[1].replace('"car"', '"bus"').replace('id="u"', 'id="b"')
    nowhere = HIGHWAY_FLOWS[0].replace("hw1", "hw9")
    west = JUNCTION_FLOWS[0].replace("A3in", "A0in").replace("A1out", "A2out")
    cases = {
        "no net file": lambda: ["--net", str(tmp_path / "none.net.xml"), "--routes", rou()],
        "no routes file": lambda: ["--net", hw(), "--routes", str(tmp_path / "none.rou.xml")],
        "routes without net": lambda: ["--routes", rou()],
        "cav-type without routes": lambda: ["--net", hw(), "--cav-type", "cav"],
        "ucv-slots without routes": lambda: ["--net", hw(), "--ucv-slots", "4"],
        "unknown cav type": lambda: ["--net", hw(), "--routes", rou(), "--cav-type", "robotaxi"],
        "no cav vehicle": lambda: ["--net", hw(), "--routes", rou(HIGHWAY_FLOWS[1:])],
        "undefined vtype": lambda: ["--net", hw(), "--routes", rou([*HIGHWAY_FLOWS, bus])],
        "edge not in net": lambda: ["--net", hw(), "--routes", rou([nowhere])],
        "curved road": lambda: ["--net", hw(curved=True), "--routes", rou()],
        "lanes of different widths": lambda: ["--net", hw(lane0_width=3.0), "--routes", rou()],
        "road size set": lambda: ["--net", hw(), "--routes", rou(), "--set", "lane_width=3.0"],
        "no traffic light": lambda: ["--net", jn(kind="priority"), "--routes", rou(JUNCTION_FLOWS)],
        "not perpendicular": lambda: [
            "--net",
            jn(arms=(0, 80, 180, 260)),
            "--routes",
            rou(JUNCTION_FLOWS),
        ],
        "three arms": lambda: ["--net", jn(arms=(0, 90, 180)), "--routes", rou([west])],
    }
    return cases[case]()


BAD = {
    "no net file": "--net",
    "no routes file": "--routes",
    "routes without net": "--routes needs --net",
    "cav-type without routes": "--cav-type needs --routes",
    "ucv-slots without routes": "--ucv-slots needs --routes",
    "unknown cav type": "--cav-type 'robotaxi': no such vType",
    "no cav vehicle": "no vehicle, trip or flow of the CAV type 'cav'",
    "undefined vtype": "has type 'bus', which the file does not define",
    "edge not in net": "names edge 'hw9', which the network",
    "curved road": "edge 'hw0' is curved",
    "lanes of different widths": "edge 'hw0' has lanes of different widths (3, 3.5",
    "road size set": "--set lane_width: with --routes the road's size is read from the network",
    "no traffic light": "needs exactly one traffic-light junction; the network has 0",
    "not perpendicular": "junction 'C' is not four perpendicular approaches",
    "three arms": "junction 'C' has 3 incoming and 3 outgoing edges",
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_user_input_is_a_clear_error(case, tmp_path, capsys):
    scenario = (
        "intersection"
        if case in {"no traffic light", "not perpendicular", "three arms"}
        else "highway"
    )
    argv = ["evaluate", "--backend", "sumo", "--scenario", scenario, "--episodes", "1"]
    code = main(argv + _bad(tmp_path, case))
    err = capsys.readouterr().err
    assert code == 2, err
    assert BAD[case] in err
    if case in {"no net file", "no routes file"}:
        assert "no such file" in err


def test_a_cav_route_that_turns_is_refused(tmp_path):
    net = _junction(tmp_path, 0.0, 0.0, 0.0)
    turning = JUNCTION_FLOWS[0].replace('to="A1out"', 'to="A2out"')  # northbound, turns left
    env = make_routes("intersection", net, _routes(tmp_path, [turning]), horizon=2.0)
    try:
        with pytest.raises(ConfigError, match="CAV 'c.0' .* turns from edge 'A3in' onto edge"):
            env.reset()
    finally:
        env.close()


def test_too_few_ucv_slots_is_a_clear_error(tmp_path):
    net = _highway(tmp_path, 0.0, 0.0, 10.0)
    env = make_routes("highway", net, _routes(tmp_path, HIGHWAY_FLOWS), ucv_slots=2, horizon=5.0)
    keep = torch.zeros(1, env.num_agents, dtype=torch.long)
    try:
        env.reset()
        with pytest.raises(ConfigError, match="all 2 UCV slots were taken; raise --ucv-slots"):
            for _ in range(50):
                env.step(keep)
    finally:
        env.close()


def test_same_seed_replays_the_same_users_episode(tmp_path):
    net = _highway(tmp_path, 50.0, 50.0, -120.0)
    routes = _routes(tmp_path, HIGHWAY_FLOWS)
    traces = []
    for _ in range(2):
        env = make_routes("highway", net, routes, seed=11, lane=2, horizon=4.0)
        env.reset()
        keep = torch.zeros(1, env.num_agents, dtype=torch.long)
        trace = []
        for _ in range(30):
            env.step(keep)
            trace.append(env.state.pos.clone())
        env.close()
        traces.append(torch.stack(trace))
    assert torch.equal(traces[0], traces[1])

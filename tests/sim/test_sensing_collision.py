"""Sensing with occlusion and V2X, and oriented-box collisions against a slow reference."""

import math

import pytest
import torch

import safecav
from safecav.sim.collision import box_overlap
from safecav.sim.sensing import SOURCE_INFRA, SOURCE_OWN, SOURCE_V2V, SensingParams, knowledge


def _place(env, positions, roads):
    """Put the vehicles of lane 0 at `positions` on `roads` (heading along each road)."""
    st = env.state
    pos = torch.tensor(positions, dtype=torch.float32).unsqueeze(0)
    road = torch.tensor(roads).unsqueeze(0)
    st.pos[:1] = pos
    st.road[:1] = road
    st.heading[:1] = env.road.heading[road]
    return env.knowledge(st.select(torch.tensor([0])))


def test_vehicle_behind_building_needs_communication():
    # CAVs northbound 40-60 m before the junction; HAZV on the eastbound approach hidden by the
    # south-west building; radar at the junction sees it.
    positions = [
        [5.25, -45.0],
        [5.25, -60.0],
        [1.75, -52.0],
        [-5.25, 100.0],
        [-45.0, 5.25],
        [-35.0, -5.25],
    ]
    roads = [0, 0, 0, 3, 2, 1]
    hazv = 5
    for comm, expect in ((False, False), (True, True)):
        env = safecav.make("intersection", num_envs=1, seed=0, comm=comm)
        env.reset()
        know = _place(env, positions, roads)
        assert bool(know.own[0, 0, hazv]) is False, "the building must hide the HAZV"
        assert bool(know.known[0, 0, hazv]) is expect
        if comm:
            assert int(know.source[0, 0, hazv]) == SOURCE_INFRA
            assert int(know.source[0, 0, 1]) in (SOURCE_OWN, SOURCE_V2V)


def test_clear_line_of_sight_within_range_is_detected_without_comm():
    env = safecav.make("intersection", num_envs=1, seed=0, comm=False)
    env.reset()
    positions = [
        [5.25, -10.0],
        [5.25, -60.0],
        [1.75, -80.0],
        [-5.25, 100.0],
        [-45.0, 5.25],
        [-20.0, -5.25],
    ]
    know = _place(env, positions, [0, 0, 0, 3, 2, 1])
    assert bool(know.own[0, 0, 5])  # near the junction the cross street is in view
    assert not bool(know.known[0, 0, 3])  # 110 m away: out of sensor range
    assert not bool(know.known[0, 0, 0])  # never itself


def test_vehicle_hides_the_one_behind_it():
    env = safecav.make("highway-normal", num_envs=1, seed=0, comm=False)
    env.reset()
    # CAV 0, a car 15 m ahead in the same lane, the HAZV 30 m ahead in the same lane.
    pos = [[0.0, 0.0], [-30.0, 3.5], [-80.0, 7.0], [15.0, 0.0], [30.0, 0.0]]
    know = _place(env, pos, [0] * 5)
    assert bool(know.own[0, 0, 3]) and not bool(know.own[0, 0, 4])
    env_c = safecav.make("highway-normal", num_envs=1, seed=0, comm=True)
    env_c.reset()
    know_c = _place(env_c, pos, [0] * 5)
    assert not bool(know_c.known[0, 0, 4]), "no CAV sees it either, so comm cannot help"
    pos2 = [[0.0, 0.0], [25.0, 3.5], [-80.0, 7.0], [15.0, 0.0], [30.0, 0.0]]
    know_c = _place(env_c, pos2, [0] * 5)
    assert bool(know_c.known[0, 0, 4]), "CAV 1 in the next lane sees it and shares it"


def test_communication_range_limits_v2v():
    params = SensingParams(sensor_range=50.0, comm_range=100.0, vehicle_occlusion=False)
    env = safecav.make("highway-normal", num_envs=1, seed=0)
    pos = torch.tensor([[[0.0, 0.0], [99.0, 3.5], [150.0, 7.0], [400.0, 0.0], [500.0, 0.0]]])
    width = torch.full((1, 5), 2.0)
    alive = torch.ones(1, 5, dtype=torch.bool)
    know = knowledge(pos, width, alive, 3, env.road, params, comm=True)
    assert bool(know.known[0, 0, 1]) and not bool(know.known[0, 0, 2])


def _corners(c, h, length, width):
    dx, dy = math.cos(h), math.sin(h)
    out = []
    for sl, sw in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        out.append(
            (
                c[0] + sl * length / 2 * dx - sw * width / 2 * dy,
                c[1] + sl * length / 2 * dy + sw * width / 2 * dx,
            )
        )
    return out


def _segments_cross(p1, p2, q1, q2):
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def _inside(p, poly):
    signs = []
    for i in range(4):
        a, b = poly[i], poly[(i + 1) % 4]
        signs.append((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) > 0)
    return all(signs) or not any(signs)


def _reference_overlap(a, b):
    """Polygon test: edges cross, or one polygon contains a corner of the other."""
    if any(
        _segments_cross(a[i], a[(i + 1) % 4], b[j], b[(j + 1) % 4])
        for i in range(4)
        for j in range(4)
    ):
        return True
    return any(_inside(p, b) for p in a) or any(_inside(p, a) for p in b)


def test_box_overlap_matches_polygon_reference():
    gen = torch.Generator().manual_seed(0)
    n = 400
    centers = torch.rand(n, 2, 2, generator=gen) * 8.0
    heads = (torch.rand(n, 2, generator=gen) - 0.5) * 2 * math.pi
    lengths = 3.0 + torch.rand(n, 2, generator=gen) * 3.0
    widths = 1.5 + torch.rand(n, 2, generator=gen) * 1.0
    got = box_overlap(centers, heads, lengths, widths)[:, 0, 1]
    want = torch.tensor(
        [
            _reference_overlap(
                _corners(
                    centers[i, 0].tolist(),
                    float(heads[i, 0]),
                    float(lengths[i, 0]),
                    float(widths[i, 0]),
                ),
                _corners(
                    centers[i, 1].tolist(),
                    float(heads[i, 1]),
                    float(lengths[i, 1]),
                    float(widths[i, 1]),
                ),
            )
            for i in range(n)
        ]
    )
    assert want.any() and (~want).any()
    assert torch.equal(got, want)


@pytest.mark.parametrize("gap,hit", [(4.7, True), (4.9, False)])
def test_rear_end_boxes(gap, hit):
    c = torch.tensor([[[0.0, 0.0], [gap, 0.0]]])
    out = box_overlap(c, torch.zeros(1, 2), torch.full((1, 2), 4.8), torch.full((1, 2), 2.0))
    assert bool(out[0, 0, 1]) is hit and bool(out[0, 1, 0]) is hit and not out[0, 0, 0]


@pytest.mark.parametrize("name", ["intersection", "highway-hard"])
def test_own_detection_is_symmetric(name):
    # The shield's handover over an impaired channel rests on this: a CAV the ego detects
    # detects the ego (one sight line, one range, the same occluders from either end).
    from safecav.sim.sensing import own_detection

    env = safecav.make(name, num_envs=1, seed=0)
    gen = torch.Generator().manual_seed(3)
    b, n = 256, 12
    centre = torch.tensor([0.0, 0.0]) if env.road.has_junction else torch.tensor([200.0, 5.0])
    pos = centre + (torch.rand(b, n, 2, generator=gen) - 0.5) * torch.tensor([120.0, 120.0])
    if not env.road.has_junction:
        pos[..., 1] = centre[1] + (torch.rand(b, n, generator=gen) - 0.5) * 14.0
    width = 1.6 + 0.8 * torch.rand(b, n, generator=gen)
    alive = torch.rand(b, n, generator=gen) < 0.9
    own = own_detection(pos, width, alive, n, env.road, SensingParams())
    both_alive = alive.unsqueeze(1) & alive.unsqueeze(2)
    own = own & both_alive  # between vehicles in the scene
    assert torch.equal(own, own.transpose(1, 2))
    in_range = (pos.unsqueeze(1) - pos.unsqueeze(2)).norm(dim=-1) <= SensingParams().sensor_range
    hidden = in_range & both_alive & ~own & ~torch.eye(n, dtype=torch.bool)
    assert int(own.sum()) > 1000 and int(hidden.sum()) > 1000  # both sides of the test occur


def _crowd(gen, b: int, n: int, length: float):
    """Vehicles on a 3-lane road `length` m long, a third of them bunched near the range's
    edge seen from vehicle 0 (100 m), some dead."""
    x = torch.rand(b, n, generator=gen) * length
    x[:, n // 3 : 2 * n // 3] = x[:, :1] + 100.0 + (torch.rand(b, n // 3, generator=gen) - 0.5)
    y = torch.randint(0, 3, (b, n), generator=gen).float() * 3.5
    y += (torch.rand(b, n, generator=gen) - 0.5) * 0.6
    width = 1.6 + torch.rand(b, n, generator=gen) * 0.8
    alive = torch.rand(b, n, generator=gen) > 0.1
    return torch.stack([x, y], -1), width, alive


@pytest.mark.parametrize("layout", ["random road", "highway-hard, 100 vehicles", "intersection"])
def test_occlusion_on_the_near_vehicles_equals_the_test_on_all(layout, monkeypatch):
    """The eager step tests occlusion only among the vehicles near each observer; its answer
    is the full test's, bit for bit (the full one runs when pruning is off)."""
    from safecav.sim import sensing

    # highway-hard with 100 vehicles: 33 spawn rows of 3 behind the hazard vehicle, which
    # starts far enough ahead for the last row to lie on the road (benchmarks/timing/scaling.py)
    crowd = dict(num_cavs=5, num_ucvs=94, rows=33, front_s=(568.0, 608.0), pass_s=898.0)

    gen = torch.Generator().manual_seed(3)
    if layout == "random road":
        pos, width, alive = _crowd(gen, 16, 120, 2000.0)
        road, a = safecav.make("highway").road, 5
    else:
        name, extra = ("intersection", {}) if layout == "intersection" else (
            "highway-hard", crowd)  # fmt: skip
        env = safecav.make(name, num_envs=16, seed=2, **extra)
        env.reset()
        for _ in range(30):
            env.step(torch.zeros(16, env.num_agents, dtype=torch.long))
        st = env.state
        pos, width, alive, road, a = st.pos, st.width, st.alive, env.road, env.num_agents
    params = SensingParams()
    monkeypatch.setattr(sensing, "OCCLUSION_PRUNE_SHARE", 1.0)  # always on the near ones
    near = sensing._near_vehicles(
        ((pos[:, :a].unsqueeze(2) - pos.unsqueeze(1)) ** 2).sum(-1),
        alive,
        params.occluder_radius_factor * width,
        params.sensor_range,
    )
    pruned = sensing.own_detection(pos, width, alive, a, road, params)
    monkeypatch.setattr(sensing, "OCCLUSION_PRUNE_SHARE", 0.0)  # always on all
    full = sensing.own_detection(pos, width, alive, a, road, params)
    assert torch.equal(pruned, full)
    if layout != "intersection":  # a crowded road: pruning leaves most vehicles out
        assert near.shape[-1] < pos.shape[1] / 2
    no_occlusion = sensing.own_detection(
        pos, width, alive, a, road, SensingParams(vehicle_occlusion=False)
    )
    assert (no_occlusion & ~full).any()  # vehicles do hide others here


def test_the_broad_phase_keeps_every_collision_of_the_all_pairs_test(monkeypatch):
    """From PRUNE_MIN_BOXES boxes on, `box_overlap` tests only the pairs near enough to touch;
    its answer is the all-pairs test's, bit for bit, on a crowd with boxes that overlap, touch
    corner to corner and nearly touch."""
    from safecav.sim import collision

    gen = torch.Generator().manual_seed(5)
    b, n = 8, 80
    center = torch.rand(b, n, 2, generator=gen) * torch.tensor([120.0, 12.0])
    heading = (torch.rand(b, n, generator=gen) - 0.5) * 2 * math.pi
    length = 3.0 + torch.rand(b, n, generator=gen) * 3.0
    width = 1.5 + torch.rand(b, n, generator=gen) * 1.0
    # Pairs corner to corner, just apart along their diagonal: the broad phase's edge case.
    heading[:, 1], length[:, 1], width[:, 1] = heading[:, 0], length[:, 0], width[:, 0]
    diag = torch.stack([length[:, 0], width[:, 0]], -1)
    direction = torch.stack([torch.cos(heading[:, 0]), torch.sin(heading[:, 0])], -1)
    normal = torch.stack([-direction[:, 1], direction[:, 0]], -1)
    gap = torch.linspace(-0.02, 0.02, b).unsqueeze(-1)
    offset = direction * diag[:, :1] + normal * diag[:, 1:]
    center[:, 1] = center[:, 0] + offset * (1.0 + gap)
    valid = torch.rand(b, n, generator=gen) > 0.1
    valid[:, :2] = True
    monkeypatch.setattr(collision, "PRUNE_MIN_BOXES", 2)
    pruned = collision.box_overlap(center, heading, length, width, valid)
    monkeypatch.setattr(collision, "PRUNE_MIN_BOXES", 10**9)
    full = collision.box_overlap(center, heading, length, width, valid)
    assert torch.equal(pruned, full)
    assert full.any() and full[:, 0, 1].any() and not full[:, 0, 1].all()

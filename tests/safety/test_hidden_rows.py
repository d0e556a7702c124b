"""The hidden vehicle behind a lane change (`hidden.hidden_rear_rows`) against testing every
point of every lane of every agent against every known vehicle.

The shield builds the points only for the lanes a lane change goes to and asks the screened
sight-line test for each lane's first hidden point; the reference here builds every point of
every lane, tests each against every vehicle plainly (`hides_sight_line`) and takes the first
hidden one. Which rows apply and their gaps must agree exactly, over shielded drives.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import safecav
from safecav.policies.reference import random_policy
from safecav.safety import hidden, relevant
from safecav.safety.barriers import BIG
from safecav.safety.context import as_index, ego, veh
from safecav.sim.sensing import hides_sight_line


def reference_rows(obs, st, r_lo, r_hi, lo_occ, hi_occ, same, ds):
    """(apply [G, B, A, L] bool, gap [B, A, L] [m]) of the hidden rear rows, every point tested."""
    road, geo = st.road, st.geometry
    num = road.max_lanes
    lanes = torch.arange(num)
    lane_f = lanes.to(ds.dtype)
    s_e, road_e = ego(obs, "s"), as_index(ego(obs, "road"))
    x_e, y_e = ego(obs, "x"), ego(obs, "y")
    count = int(math.ceil(st.sensor_range / hidden.HIDDEN_STEP))
    back = hidden.HIDDEN_STEP * torch.arange(1, count + 1, dtype=ds.dtype)
    s_pts = s_e[..., None, None] - back  # [B, A, 1, P]
    d_pts = road.lane_offset(lanes).to(ds.dtype).view(1, 1, -1, 1)
    px, py = road.frame(road_e[..., None, None]).cartesian(s_pts, d_pts)
    lx, ly = px - x_e[..., None, None], py - y_e[..., None, None]  # [B, A, L, P]
    s_pts = s_pts.expand(*s_e.shape, num, count)
    seen = lx * lx + ly * ly <= st.sensor_range**2
    alive = (ego(obs, "alive") > 0.5).unsqueeze(-1)
    exists = lanes.view(1, 1, -1) < road.num_lanes[road_e].unsqueeze(-1)
    target = (ego(obs, "target_lane").unsqueeze(0) + geo.delta).unsqueeze(-1)
    changing = (geo.delta != 0).unsqueeze(-1)
    mine = (lane_f >= r_lo.unsqueeze(-1)) & (lane_f <= r_hi.unsqueeze(-1))
    wanted = alive & exists & ((lane_f == target) & changing).any(0) & ~mine.squeeze(0)
    if st.vehicle_occlusion:
        ox, oy = veh(obs, "x") - x_e.unsqueeze(-1), veh(obs, "y") - y_e.unsqueeze(-1)
        margin = st.occluder_radius_factor * st.vehicle.width
        radius = st.occluder_radius_factor * veh(obs, "width") + margin
        line = torch.stack([lx, ly], -1).unsqueeze(-2)  # [B, A, L, P, 1, 2]
        occluder = torch.stack([ox, oy], -1)[:, :, None, None]  # [B, A, 1, 1, N, 2]
        hides = hides_sight_line(occluder, line, radius[:, :, None, None])
        hides = (hides & obs["known"][:, :, None, None]).any(-1)
        seen = seen & ~(hides & seen & (s_pts >= 0.0) & wanted.unsqueeze(-1))
    unseen = ~seen & (s_pts >= 0.0)
    gap = back[unseen.to(torch.uint8).argmax(-1)]  # [B, A, L]
    occupies = (lo_occ.squeeze(0).unsqueeze(-1) <= lane_f) & (
        hi_occ.squeeze(0).unsqueeze(-1) >= lane_f
    )
    nearer = same.unsqueeze(-1) & occupies & (ds.unsqueeze(-1) < 0)
    nearer = nearer & (-ds.unsqueeze(-1) < gap.unsqueeze(2))
    valid = unseen.any(-1) & ~nearer.any(2) & wanted
    return valid.unsqueeze(0) & changing & (lane_f == target), gap


def mismatches(env, monkeypatch, steps: int = 30, occlusion: bool = True) -> tuple[int, int]:
    """(rows where the shield's and the reference's hidden rows differ, rows that apply), over
    a shielded random drive; the shield's rows (`relevant.hidden_rear_rows`, whatever it is
    when called) are caught where `same_road_rows` builds them."""
    calls = []
    build = relevant.hidden_rear_rows

    def recording(obs, st, *args):
        rows = build(obs, st, *args)
        calls.append((obs, st, args, rows))
        return rows

    monkeypatch.setattr(relevant, "hidden_rear_rows", recording)
    driver = random_policy(env, 9)
    obs, info = env.reset()
    wrong = applied = 0
    for _ in range(steps):
        st = dataclasses.replace(env.shield._setting(), vehicle_occlusion=occlusion)
        calls.clear()
        relevant.same_road_rows(obs, st)
        (obs_c, st_c, args, rows) = calls[0]
        apply, gap = reference_rows(obs_c, st_c, *args)
        got = rows.pen < 0.5 * BIG
        wrong += int((got != apply).sum())
        wrong += int((apply & (rows.gap != gap.unsqueeze(0))).sum())
        applied += int(apply.sum())
        obs, _, _, _, _, info = env.step(driver(obs, info))
    return wrong, applied


@pytest.mark.parametrize(
    ("scenario", "kwargs"),
    [("highway-hard", {}), ("highway", {"comm": False}), ("intersection", {})],
)
@pytest.mark.parametrize("occlusion", [True, False], ids=["vehicles-occlude", "range-only"])
def test_hidden_rows_equal_testing_every_point(scenario, kwargs, occlusion, monkeypatch):
    env = safecav.make(scenario, num_envs=48, seed=13, shield="mask", **kwargs)
    wrong, applied = mismatches(env, monkeypatch, occlusion=occlusion)
    assert applied > 50  # lane changes with a hidden vehicle to leave room for
    assert wrong == 0, (wrong, applied)


def test_the_comparison_catches_rows_that_ignore_occlusion(monkeypatch):
    """Broken: the shield's rows built without vehicles hiding anything, against the reference
    with occlusion, differ somewhere on highway-hard."""
    env = safecav.make("highway-hard", num_envs=48, seed=13, shield="mask")
    build = relevant.hidden_rear_rows

    def blind(obs, st, *args):
        return build(obs, dataclasses.replace(st, vehicle_occlusion=False), *args)

    monkeypatch.setattr(relevant, "hidden_rear_rows", blind)
    wrong, applied = mismatches(env, monkeypatch)
    assert applied > 50 and wrong > 0, (wrong, applied)

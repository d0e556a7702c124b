"""The junction's nearest hidden point (`phantoms._first_hidden`) against testing every point.

The shield tests sight lines only where they can move the first hidden point; the reference
here tests every point of every lane against every building and every known vehicle, plainly,
and takes the first hidden one. The two must agree exactly on every lane of every agent.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import safecav
from safecav.safety import phantoms
from safecav.safety.context import as_index, ego, veh
from safecav.sim.sensing import hides_sight_line, segment_hits_boxes


def reference_first_hidden(obs, st, lanes: torch.Tensor) -> torch.Tensor:
    """Every point of every lane tested: in range, the radar's disc, buildings and vehicles
    (widened as the shield widens them), [B, A, M] long, P where none is hidden."""
    road, geo = st.road, st.geometry
    pos = torch.stack([ego(obs, "x"), ego(obs, "y")], -1)  # [B, A, 2]
    pts = geo.points.to(pos.dtype)  # [M, P, 2]
    rel = pts - pos[:, :, None, None]  # [B, A, M, P, 2]
    seen = ((rel[..., 0] ** 2 + rel[..., 1] ** 2) <= st.sensor_range**2) & geo.point_ok
    radar_seen = torch.zeros_like(seen)
    if st.comm and road.radar_position is not None and st.channel is None:
        radar = torch.tensor(road.radar_position, dtype=pos.dtype)
        in_disc = ((pts - radar) ** 2).sum(-1) <= road.radar_range**2
        served = ((pos - radar) ** 2).sum(-1) <= st.comm_range**2
        radar_seen = in_disc & served[..., None, None]
    elif st.radar_view is not None:
        edge, _ = phantoms.radar_edge_now(obs, st)
        radar_seen = geo.radar_inside & (geo.point_t <= edge.unsqueeze(-1))
    margin = st.occluder_radius_factor * st.vehicle.width if st.vehicle_occlusion else 0.0
    if road.buildings is not None and road.buildings.numel() > 0:
        boxes = road.buildings.to(pos.dtype) + torch.tensor([-margin, -margin, margin, margin])
        start = pos[:, :, None, None].expand_as(rel)
        seen = seen & ~segment_hits_boxes(start, pts.expand_as(rel), boxes)
    if st.vehicle_occlusion:
        occ = torch.stack([veh(obs, "x"), veh(obs, "y")], -1) - pos.unsqueeze(2)  # [B, A, N, 2]
        radius = st.occluder_radius_factor * veh(obs, "width") + margin
        hides = hides_sight_line(
            occ[:, :, None, None], rel.unsqueeze(-2), radius[:, :, None, None]
        )  # [B, A, M, P, N]
        seen = seen & ~(hides & obs["known"][:, :, None, None]).any(-1)
    hidden = ~(seen | radar_seen) & geo.point_ok & lanes.unsqueeze(-1)
    first = hidden.to(torch.uint8).argmax(-1)
    return torch.where(hidden.any(-1), first, geo.points.shape[1])


def crossing_lanes(obs, st) -> torch.Tensor:
    road, geo = st.road, st.geometry
    dir_e = road.direction[as_index(ego(obs, "road"))].unsqueeze(2)
    dir_m = road.direction[geo.lane_road].to(dir_e.dtype)
    return ((dir_e * dir_m).sum(-1).abs() < 0.5) & (ego(obs, "alive") > 0.5).unsqueeze(-1)


def mismatches(env, first_hidden, steps: int = 40, occlusion: bool = True) -> tuple[int, int]:
    """(lanes where `first_hidden` and the reference differ, lanes with a hidden point), over
    a shielded random drive."""
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(5)
    wrong = hidden = 0
    for _ in range(steps):
        st = dataclasses.replace(env.shield._setting(), vehicle_occlusion=occlusion)
        lanes = crossing_lanes(obs, st)
        got = first_hidden(obs, st, lanes)
        want = reference_first_hidden(obs, st, lanes)
        wrong += int((got != want).sum())
        hidden += int((want < st.geometry.points.shape[1]).sum())
        mask = env.action_mask(info)
        actions = torch.multinomial(mask.flatten(0, 1).float(), 1, generator=gen)
        obs, _, _, _, _, info = env.step(actions.view(mask.shape[:2]))
    return wrong, hidden


CASES = {
    "comm": dict(),
    "no-comm": dict(comm=False),
    "lossy-channel": dict(v2x_latency=0.3, v2x_loss=0.3),
}


@pytest.mark.parametrize("occlusion", [True, False], ids=["vehicles-occlude", "buildings-only"])
@pytest.mark.parametrize("case", list(CASES))
def test_first_hidden_point_equals_testing_every_point(case, occlusion):
    env = safecav.make("intersection", num_envs=24, seed=41, shield="mask", **CASES[case])
    wrong, hidden = mismatches(env, phantoms._first_hidden, occlusion=occlusion)
    assert hidden > 100  # the drive has lanes partly out of sight
    assert wrong == 0, (wrong, hidden)


def test_the_comparison_catches_a_screen_that_drops_the_vehicles():
    # Broken: the points behind buildings are found, but known vehicles never hide a point.
    def buildings_only(obs, st, lanes):
        return phantoms._first_hidden(obs, dataclasses.replace(st, vehicle_occlusion=False), lanes)

    env = safecav.make("intersection", num_envs=24, seed=41, shield="mask")
    wrong, hidden = mismatches(env, buildings_only)
    assert wrong > 0, hidden

"""The screened sight-line test against every point tested against every vehicle: the first
hidden point of every lane."""

from __future__ import annotations

import math

import pytest
import torch

from safecav.safety import sightlines
from safecav.safety.reductions import first_true
from safecav.safety.sightlines import first_hidden
from safecav.sim.sensing import hides_sight_line


def _lanes(gen: torch.Generator, b: int, a: int, lanes: int, points: int):
    """Points along straight lanes relative to an ego, [B, A, L, P] x and y [m]: each lane a
    random line through a random start point, points every 4 m along it."""
    start = 60.0 * (torch.rand(b, a, lanes, 1, 2, generator=gen) - 0.5)
    angle = 2 * math.pi * torch.rand(b, a, lanes, 1, generator=gen)
    step = 4.0 * torch.arange(points, dtype=torch.float32)  # [P]
    x = start[..., 0] + step * torch.cos(angle)
    y = start[..., 1] + step * torch.sin(angle)
    return x, y


def _brute_force(lx, ly, test, ox, oy, radius, known):
    line = torch.stack([lx, ly], -1).unsqueeze(-2)  # [B, A, L, P, 1, 2]
    occ = torch.stack([ox, oy], -1)[:, :, None, None]  # [B, A, 1, 1, N, 2]
    hides = known[:, :, None, None] & hides_sight_line(occ, line, radius[:, :, None, None])
    return hides.any(-1) & test


def _case(seed: int, b=64, a=3, lanes=4, points=25, n=10):
    gen = torch.Generator().manual_seed(seed)
    lx, ly = _lanes(gen, b, a, lanes, points)
    # Vehicles near the lanes, some right on the sight lines' edges: at a point of a lane
    # shifted sideways by its radius.
    ox = 120.0 * (torch.rand(b, a, n, generator=gen) - 0.5)
    oy = 120.0 * (torch.rand(b, a, n, generator=gen) - 0.5)
    radius = 0.5 + 1.5 * torch.rand(b, a, n, generator=gen)
    pick_l = torch.randint(lanes, (b, a, n), generator=gen)
    pick_p = torch.randint(points, (b, a, n), generator=gen)
    bi, ai = torch.meshgrid(torch.arange(b), torch.arange(a), indexing="ij")
    bi, ai = bi.unsqueeze(-1), ai.unsqueeze(-1)
    px, py = lx[bi, ai, pick_l, pick_p], ly[bi, ai, pick_l, pick_p]
    norm = torch.sqrt(px * px + py * py).clamp(min=1e-3)
    frac = torch.rand(b, a, n, generator=gen)  # how far along the sight line
    edge = torch.rand(b, a, n, generator=gen) < 0.3
    ox = torch.where(edge, frac * px - radius * py / norm, ox)
    oy = torch.where(edge, frac * py + radius * px / norm, oy)
    known = torch.rand(b, a, n, generator=gen) < 0.8
    test = torch.rand(b, a, lanes, points, generator=gen) < 0.7
    return lx, ly, test, ox, oy, radius, known


def _first_hidden(lx, ly, test, ox, oy, radius, known):
    """`first_hidden` on the [B, A, L, P] lanes of `_case`, each a row of its ego: [B, A, L]."""
    b, a, lanes, points = test.shape
    owner = torch.arange(b * a).repeat_interleave(lanes)
    rows = [x.reshape(-1, points) for x in (lx, ly, test)]
    egos = [x.reshape(b * a, -1) for x in (ox, oy, radius, known)]
    return first_hidden(*rows, *egos, owner).view(b, a, lanes)


@pytest.mark.parametrize("seed", range(4))
def test_screened_test_equals_every_pair(seed):
    args = _case(seed)
    got = _first_hidden(*args)
    want = first_true(_brute_force(*args))
    points = args[0].shape[-1]
    assert (want < points).any() and (want == points).any()  # the cases decide something
    assert torch.equal(got, want)


def test_a_screen_that_drops_deciding_pairs_is_caught(monkeypatch):
    """A screen tighter than the vehicles' radii loses vehicles that do hide a point."""
    args = _case(0)
    monkeypatch.setattr(sightlines, "SCREEN_MARGIN", -0.4)
    assert not torch.equal(_first_hidden(*args), first_true(_brute_force(*args)))


def test_unknown_vehicles_and_untested_points_hide_nothing():
    lx, ly, test, ox, oy, radius, known = _case(1)
    points = lx.shape[-1]
    assert (_first_hidden(lx, ly, test, ox, oy, radius, torch.zeros_like(known)) == points).all()
    assert (_first_hidden(lx, ly, torch.zeros_like(test), ox, oy, radius, known) == points).all()


def test_a_car_between_ego_and_point_hides_it_and_one_beyond_does_not():
    """Closed form: the ego at the origin, a lane along y = 10 with points every 4 m from
    x = -20; a car of radius 1 at (0, 5) hides the points whose sight line passes within 1 m of
    it, |x| 5 / sqrt(x^2 + 100) < 1, i.e. |x| < 2.04 m: only x = 0, the sixth point. A car at
    (0, 15), beyond the lane, hides none (11: past the last point)."""
    lx = (-20.0 + 4.0 * torch.arange(11, dtype=torch.float32)).view(1, -1)
    ly = torch.full_like(lx, 10.0)
    test = torch.ones_like(lx, dtype=torch.bool)
    owner = torch.zeros(1, dtype=torch.long)
    for y, want in ((5.0, 5), (15.0, 11)):
        ox, oy = torch.zeros(1, 1), torch.full((1, 1), y)
        got = first_hidden(lx, ly, test, ox, oy, torch.ones(1, 1), torch.ones(1, 1) > 0, owner)
        assert got.tolist() == [want]

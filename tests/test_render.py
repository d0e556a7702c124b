"""Renderer: PNG/GIF files are valid, show the scene, and follow the overwrite/suffix rules."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from PIL import Image, ImageSequence

import safecav
from safecav.experiments.policies import keep_lane_policy, random_policy
from safecav.experiments.render import (
    COLOR_CAV,
    COLOR_HAZARD_MARK,
    COLOR_UCV,
    HEADER_HEIGHT,
    draw_scene,
    save_gif,
    save_png,
)

DPI = 100


def _count(path, color: str, tol: int = 30) -> int:
    """Map pixels (below the title/legend band) within `tol` (per channel) of `color`."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    rgb = rgb[int(np.ceil(HEADER_HEIGHT * DPI)) + 2 :]
    target = np.array([round(255 * c) for c in to_rgb(color)])
    return int((np.abs(rgb - target) <= tol).all(-1).sum())


@pytest.mark.parametrize("name", safecav.SCENARIO_NAMES)
def test_png_shows_the_scene(tmp_path, name):
    env = safecav.make(name, num_envs=2, seed=3)
    env.reset()
    path = save_png(env, tmp_path / f"{name}.png", lane=1, dpi=DPI)
    assert path == tmp_path / f"{name}.png"
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{name}.png"]  # no temp file left
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.width > 200 and im.height > 200
    green = _count(path, COLOR_CAV)
    # Each CAV is a few hundred pixels at this scale; windshield and label cover part of it.
    assert green > 40 * env.num_agents
    assert _count(path, COLOR_UCV) > 40  # HAZV (and UCVs) are red
    assert _count(path, COLOR_HAZARD_MARK) > 10
    # The green comes from the CAVs: without them it is (nearly) gone.
    env.state.alive[1, : env.num_agents] = False
    empty = save_png(env, tmp_path / f"{name}-nocav.png", lane=1, dpi=DPI)
    assert _count(empty, COLOR_CAV) < 0.05 * green


def test_draw_scene_on_caller_axes():
    env = safecav.make("intersection", num_envs=3, seed=0)
    fig = Figure(figsize=(4, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    draw_scene(ax, env, lane=2, title="snapshot")
    assert ax.get_title(loc="left") == "snapshot"
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    assert x1 - x0 >= 120.0
    pos = env.state.pos[2][env.state.alive[2]]
    assert (pos[:, 0] > x0).all() and (pos[:, 0] < x1).all()
    assert (pos[:, 1] > y0).all() and (pos[:, 1] < y1).all()
    with pytest.raises(ValueError, match="lane"):
        draw_scene(ax, env, lane=3)


def test_gif_has_frames(tmp_path):
    env = safecav.make("highway", num_envs=2, seed=0)
    env.reset()
    path = save_gif(env, keep_lane_policy(env), tmp_path / "hw.gif", max_steps=20, dpi=40)
    with Image.open(path) as im:
        assert im.format == "GIF"
        frames = [f.copy() for f in ImageSequence.Iterator(im)]
        assert im.info.get("loop") == 0
    assert 1 < len(frames) <= 1 + 20 // 2
    assert not np.array_equal(
        np.asarray(frames[0].convert("RGB")), np.asarray(frames[-1].convert("RGB"))
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hw.gif"]


def test_gif_stops_when_the_episode_ends(tmp_path):
    env = safecav.make("highway", num_envs=1, seed=1)
    env.reset()
    save_gif(env, random_policy(env, seed=0), tmp_path / "ep.gif", every=50, dpi=30)
    # Crash, exit or horizon: the lane has just started its next episode, and no step of it ran.
    assert int(env.state.episode[0]) == 1
    assert int(env.state.step[0]) == 0


def test_overwrite_is_refused_unless_asked(tmp_path):
    env = safecav.make("highway", num_envs=1, seed=0)
    path = save_png(env, tmp_path / "a.png", dpi=60)
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite"):
        save_png(env, path, dpi=60)
    assert path.read_bytes() == before
    env.step(torch.zeros(1, env.num_agents, dtype=torch.long))
    save_png(env, path, dpi=60, overwrite=True)
    assert path.read_bytes() != before
    gif = tmp_path / "b.gif"
    gif.write_bytes(b"keep")
    with pytest.raises(FileExistsError, match="--overwrite"):
        save_gif(env, keep_lane_policy(env), gif, max_steps=2)
    assert gif.read_bytes() == b"keep"
    assert int(env.state.step[0]) == 1  # refused before running anything


def test_bad_suffix(tmp_path):
    env = safecav.make("highway", num_envs=1, seed=0)
    with pytest.raises(ValueError, match=r"\.png"):
        save_png(env, tmp_path / "a.jpg")
    with pytest.raises(ValueError, match=r"\.gif"):
        save_gif(env, keep_lane_policy(env), tmp_path / "a.png", max_steps=2)
    with pytest.raises(ValueError, match="every"):
        save_gif(env, keep_lane_policy(env), tmp_path / "a.gif", every=0)
    assert list(tmp_path.iterdir()) == []


def test_policies():
    env = safecav.make("highway", num_envs=4, seed=0)
    obs, info = env.reset()
    keep = keep_lane_policy(env)(obs, info)
    assert keep.dtype == torch.long and keep.shape == (4, env.num_agents)
    assert (keep == 0).all()
    avail = info["available_actions"].clone()
    avail[..., 4:] = False  # only keep-lane, lane changes where possible, brake
    info = {"available_actions": avail}
    first = random_policy(env, seed=5)(obs, info)
    p = random_policy(env, seed=5)
    draws = torch.stack([p(obs, info) for _ in range(200)])  # [T, B, A]
    assert torch.equal(first, draws[0])  # same seed, same first draw
    assert avail.gather(2, draws.permute(1, 2, 0)).all()  # never an unavailable action
    counts = torch.bincount(draws.flatten(), minlength=env.num_actions)
    assert (counts[4:] == 0).all() and (counts[[0, 3]] > 0.18 * draws.numel()).all()
    with pytest.raises(ValueError, match="seed"):
        random_policy(env, seed=1.5)

"""Renderer: PNG/GIF/MP4 files are valid, show the scene, and follow the overwrite/suffix rules;
videos follow the CAVs at a fixed scale."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from PIL import Image, ImageSequence

import safecav
from safecav.policies.idm_mobil import idm_mobil_policy
from safecav.policies.reference import keep_lane_policy, random_policy
from safecav.viz import video
from safecav.viz.scene import (
    COLOR_CAV,
    COLOR_HAZARD_MARK,
    COLOR_UCV,
    HEADER_HEIGHT,
    draw_scene,
    save_png,
)
from safecav.viz.video import (
    FOLLOW_VIEW_WIDTH,
    HOLD_LAST_FRAME,
    episode_frames,
    save_gif,
    save_video,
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


# --- follow camera -------------------------------------------------------------------------
def _exact_count(image: np.ndarray, color: str, dpi: float) -> int:
    """Map pixels (below the title/legend band) of exactly `color`: a car's interior, without
    its antialiased edge, whose width would depend on the scale."""
    target = np.array([round(255 * c) for c in to_rgb(color)], dtype=np.uint8)
    return int((image[int(np.ceil(HEADER_HEIGHT * dpi)) + 2 :] == target).all(-1).sum())


def _assert_fixed_scale_follow(env, frames, dpi: float) -> np.ndarray:
    """Same view size and image size in every frame, every alive CAV in view, and the CAVs'
    size in pixels steady; returns the view centres [F, 2] [m]."""
    a = env.num_agents
    size = np.array([(f.view[1] - f.view[0], f.view[3] - f.view[2]) for f in frames])
    np.testing.assert_allclose(size, np.broadcast_to(size[0], size.shape), rtol=1e-9, atol=1e-6)
    assert size[0, 0] >= FOLLOW_VIEW_WIDTH
    assert len({f.image.shape for f in frames}) == 1
    assert all(f.image.dtype == np.uint8 for f in frames)
    per_cav, fill = [], []
    for f in frames:
        alive = f.state.alive[0, :a]
        assert alive.any(), f.time
        assert not f.state.crashed[0, :a].any(), f.time  # a crash cross would hide green
        pos = f.state.pos[0, :a][alive].numpy()
        x0, x1, y0, y1 = f.view
        half_car = 2.5  # [m]: the whole car is in view, not just its centre
        assert (pos[:, 0] > x0 + half_car).all() and (pos[:, 0] < x1 - half_car).all(), f.time
        assert (pos[:, 1] > y0 + half_car).all() and (pos[:, 1] < y1 - half_car).all(), f.time
        green = _exact_count(f.image, COLOR_CAV, dpi)
        assert green > 0, f.time
        per_cav.append(green / int(alive.sum()))
        # Pixels a car's body covers at this view's scale (the axes span 99% of the figure).
        px_per_m = 0.99 * f.image.shape[1] / (x1 - x0)
        body = (f.state.length[0, :a] * f.state.width[0, :a])[alive].mean().item()
        fill.append(per_cav[-1] / (body * px_per_m**2))
    per_cav = np.array(per_cav)
    median = np.median(per_cav)
    # Sub-pixel placement and lane-change headings move a ~9 px tall car's interior by ~10%.
    assert (np.abs(per_cav - median) <= 0.2 * median).all(), per_cav.round()
    # Windshield, label and outline take about half of the body.
    assert min(fill) > 0.25 and max(fill) < 0.9, (min(fill), max(fill))
    return np.array([((f.view[0] + f.view[1]) / 2, (f.view[2] + f.view[3]) / 2) for f in frames])


def test_video_frames_follow_the_cavs_at_a_fixed_scale_on_the_highway():
    env = safecav.make("highway", num_envs=1, seed=0)
    obs, info = env.reset()
    frames = episode_frames(env, idm_mobil_policy(env), every=4, dpi=DPI, obs=obs, info=info)
    assert frames[0].time == 0.0 and frames[-1].time >= 20.0 - 1e-3  # the whole 20 s horizon
    assert [f.time for f in frames] == sorted(f.time for f in frames)
    centres = _assert_fixed_scale_follow(env, frames, DPI)
    # The CAVs drive ~400 m: the camera went with them, and the road band stayed in view.
    assert centres[-1, 0] - centres[0, 0] > 300.0
    assert np.ptp(centres[:, 1]) < 1e-6


def test_video_frames_follow_the_cavs_at_a_fixed_scale_at_the_intersection():
    env = safecav.make("intersection", num_envs=1, seed=0)
    env.reset()
    dpi = 60
    frames = episode_frames(env, keep_lane_policy(env), max_steps=120, every=4, dpi=dpi)
    assert frames[-1].time >= 12.0 - 1e-3
    centres = _assert_fixed_scale_follow(env, frames, dpi)
    # The approach shows the junction ahead; afterwards the camera follows the CAVs north.
    (cx, cy), x0, x1, y0, y1 = env.road.junction_center, *frames[0].view
    assert x0 < cx < x1 and y0 < cy < y1
    assert centres[-1, 1] - centres[0, 1] > 100.0


def test_render_checkpoint_drives_the_trained_policy_at_a_fixed_scale(tmp_path, capsys):
    from safecav.algo.config import method_config
    from safecav.experiments.cli import main
    from safecav.experiments.train import train
    from safecav.policies import trained_policy
    from safecav.protocol import TEST_SEED_BASE

    run = tmp_path / "run"
    cfg = method_config("gt-ca2c", scenario="highway", num_envs=4, total_steps=64)
    train(cfg, run, progress=False)
    out = tmp_path / "episode.gif"
    argv = ["render", "--checkpoint", str(run / "checkpoint.pt"), "--set", "horizon=6"]
    assert main([*argv, "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    with Image.open(out) as gif:
        assert gif.n_frames > 10
    assert main(["render", "--checkpoint", str(run), "--policy", "random", "--out", "x.gif"]) == 2
    assert "give one" in capsys.readouterr().err
    # The run's own settings (shield, comm) on a test seed, as the command drives it.
    env = safecav.make("highway", num_envs=1, seed=TEST_SEED_BASE, shield=cfg.shield)
    obs, info = env.reset()
    policy = trained_policy(run, env, seed=TEST_SEED_BASE)
    frames = episode_frames(env, policy, every=4, dpi=DPI, obs=obs, info=info)
    assert frames[-1].time >= 20.0 - 1e-3
    # A barely trained policy lets its CAVs spread further apart than the view is wide: the
    # scale stays, the view keeps to the middle of the group, and CAVs are in every frame.
    sizes = {(round(f.view[1] - f.view[0], 6), round(f.view[3] - f.view[2], 6)) for f in frames}
    assert len(sizes) == 1 and next(iter(sizes))[0] >= FOLLOW_VIEW_WIDTH
    a = env.num_agents
    for f in frames:
        x = f.state.pos[0, :a, 0][f.state.alive[0, :a]]
        assert x.min() <= (f.view[0] + f.view[1]) / 2 <= x.max() or len(x) == 1, f.time
        assert _exact_count(f.image, COLOR_CAV, DPI) > 0, f.time


# --- MP4 -----------------------------------------------------------------------------------
needs_ffmpeg = pytest.mark.skipif(
    video.find_ffmpeg() is None, reason="no ffmpeg on PATH and imageio-ffmpeg not installed"
)


@needs_ffmpeg
def test_mp4_holds_the_episode_frames(tmp_path):
    dpi, steps = 50, 20

    def env_and_policy():
        env = safecav.make("highway", num_envs=1, seed=0)
        env.reset()
        return env, keep_lane_policy(env)

    path = save_video(*env_and_policy(), tmp_path / "hw.mp4", max_steps=steps, dpi=dpi)
    assert path == tmp_path / "hw.mp4"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hw.mp4"]  # no temp file left
    data = path.read_bytes()
    assert data[4:8] == b"ftyp"  # an ISO media file's first box
    frames = episode_frames(*env_and_policy(), max_steps=steps, dpi=dpi)  # the same rollout
    h, w, _ = frames[0].image.shape
    raw = subprocess.run(
        [video.find_ffmpeg(), "-v", "error", "-i", str(path), "-f", "rawvideo"]
        + ["-pix_fmt", "rgb24", "pipe:1"],
        capture_output=True,
        check=True,
    ).stdout
    decoded = np.frombuffer(raw, np.uint8).reshape(-1, h + h % 2, w + w % 2, 3)[:, :h, :w]
    hold = math.ceil(HOLD_LAST_FRAME * 10.0 / 2)  # default fps 10 steps/s, every 2 steps
    assert len(decoded) == len(frames) - 1 + hold
    expected = np.stack([f.image for f in frames] + [frames[-1].image] * (hold - 1))
    error = np.abs(decoded.astype(int) - expected).mean(axis=(1, 2, 3))
    # Lossy (4:2:0 chroma), but each decoded frame is its own picture and not its neighbour.
    assert error.max() < 4.0, error
    assert np.abs(decoded[0].astype(int) - frames[-1].image).mean() > 2 * error[0]
    with pytest.raises(FileExistsError, match="overwrite"):
        save_video(*env_and_policy(), path, max_steps=2, dpi=dpi)
    assert path.read_bytes() == data
    save_video(*env_and_policy(), path, max_steps=4, dpi=dpi, overwrite=True)
    assert path.read_bytes() != data


@needs_ffmpeg
def test_mp4_without_libx264_falls_back_to_mpeg4(tmp_path, monkeypatch):
    # What an ffmpeg built without libx264 gets (the choice is made from `ffmpeg -encoders`).
    monkeypatch.setattr(video, "_codec_args", lambda exe: ("-c:v", "mpeg4", "-q:v", "3"))
    env = safecav.make("intersection", num_envs=1, seed=0)
    path = save_video(env, keep_lane_policy(env), tmp_path / "x.mp4", max_steps=4, dpi=30)
    assert path.read_bytes()[4:8] == b"ftyp"
    probe = subprocess.run(
        [video.find_ffmpeg(), "-hide_banner", "-i", str(path)], capture_output=True, text=True
    )
    assert "Video: mpeg4" in probe.stderr


def test_mp4_without_ffmpeg_is_refused_clearly(tmp_path, monkeypatch):
    monkeypatch.setattr(video, "find_ffmpeg", lambda: None)
    env = safecav.make("highway", num_envs=1, seed=0)
    with pytest.raises(ValueError) as err:
        save_video(env, keep_lane_policy(env), tmp_path / "ep.mp4", max_steps=2)
    message = str(err.value)
    for part in ("ep.mp4", "install ffmpeg", "pip install imageio-ffmpeg", ".gif"):
        assert part in message
    assert list(tmp_path.iterdir()) == []
    assert int(env.state.step[0]) == 0  # refused before running anything
    path = save_video(env, keep_lane_policy(env), tmp_path / "ep.gif", max_steps=2, dpi=30)
    with Image.open(path) as im:
        assert im.format == "GIF"


def test_find_ffmpeg_prefers_path_then_imageio_ffmpeg(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: f"/opt/bin/{name}")
    assert video.find_ffmpeg() == "/opt/bin/ffmpeg"
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails: not installed
    assert video.find_ffmpeg() is None


def test_failing_ffmpeg_leaves_no_file(tmp_path, monkeypatch):
    false = shutil.which("false")
    if false is None:
        pytest.skip("no `false` program to stand in for a broken ffmpeg")
    monkeypatch.setattr(video, "find_ffmpeg", lambda: false)
    env = safecav.make("highway", num_envs=1, seed=0)
    with pytest.raises(RuntimeError, match="ffmpeg.*ep.mp4"):
        save_video(env, keep_lane_policy(env), tmp_path / "ep.mp4", max_steps=2, dpi=30)
    assert list(tmp_path.iterdir()) == []


def test_video_bad_arguments(tmp_path):
    env = safecav.make("highway", num_envs=1, seed=0)
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        save_video(env, keep_lane_policy(env), tmp_path / "a.avi", max_steps=2)
    with pytest.raises(ValueError, match="fps"):
        save_video(env, keep_lane_policy(env), tmp_path / "a.gif", fps=0)
    with pytest.raises(ValueError, match="max_steps"):
        episode_frames(env, keep_lane_policy(env), max_steps=0)
    with pytest.raises(ValueError, match="dpi"):
        episode_frames(env, keep_lane_policy(env), max_steps=1, dpi=0)
    assert list(tmp_path.iterdir()) == []
    assert int(env.state.step[0]) == 0

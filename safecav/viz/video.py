"""Videos of one episode lane of a `BatchedEnv`: frames, GIF and MP4.

Videos (`save_video`, `episode_frames`, and PettingZoo's `render_mode="rgb_array"`) use a
follow camera: the view's size in metres is chosen once from the start scene (at least
FOLLOW_VIEW_WIDTH wide, tall enough for the road band or, at the junction, up to
FOLLOW_VIEW_MAX_HEIGHT) and never changes, so a car has the same size in pixels in every frame;
its centre follows the middle of the alive CAVs' bounding box, kept within the world's extent
where that does not push a CAV out of view. When CAVs drift further apart than the view, the
view stays at its scale and shows the middle of the group.

MP4 needs an ffmpeg binary: the one on PATH, else the one bundled with the `imageio-ffmpeg`
package (`pip install imageio-ffmpeg`). Raw RGB frames are piped to it (H.264 when the build
has libx264, else MPEG-4 part 2). Without ffmpeg `.mp4` is refused with ValueError; `.gif`
needs only Pillow. Files are written atomically and never replaced without overwrite=True.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from safecav.files import atomic_write
from safecav.sim.state import WorldState
from safecav.viz.scene import (
    MIN_VIEW_HEIGHT,
    VIEW_PAD,
    WORLD_MARGIN,
    Box,
    axes_aspect,
    check_lane,
    check_output,
    default_title,
    draw_state,
    figure,
    fit_aspect,
    scene_box,
    to_numpy,
    world_box,
)

__all__ = ["Frame", "SceneRenderer", "episode_frames", "find_ffmpeg", "save_gif", "save_video"]

FOLLOW_VIEW_WIDTH = 160.0
"""Smallest width of a video's view [m]: about 2.5 s of highway travel either side of the CAVs
at 30 m/s, with a 5 m car still ~23 px long at 100 dpi."""
FOLLOW_VIEW_MAX_HEIGHT = 160.0
"""Tallest a video's view is made for a tall world (the junction: a square view) [m]; the
highway's view is its band of road, which is lower."""
FOLLOW_KEEP_IN = 4.0
"""Least distance of an alive CAV's centre from the view's edge when the view is kept within
the world (a little over half a car length) [m]."""
HOLD_LAST_FRAME = 1.0
"""Least time a video shows its last frame, so the outcome can be read [s]."""
GIF_SUFFIXES = (".gif",)
MP4_SUFFIXES = (".mp4",)
VIDEO_SUFFIXES = GIF_SUFFIXES + MP4_SUFFIXES


def _current_obs(env) -> tuple[dict, dict]:
    # Recompute them for the state the caller's reset left, so that save_gif does not start a
    # new episode.
    return env.current()


def _terminal_state(env, info: dict, row: torch.Tensor, before: WorldState):
    """Lane state to draw for a finished episode, and a title note; row [1] indexes final_index."""
    final_state = info.get("final_state")
    if isinstance(final_state, WorldState):
        return final_state.select(row), "   (end)"
    collided = info.get("episode", {}).get("collided")
    outcome = "CAV collision" if collided is not None and bool(collided[row]) else "end"
    return before, f"   (one step before: {outcome})"


# --- follow camera and frames --------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Frame:
    """One drawn picture of an episode lane."""

    image: np.ndarray
    """The whole figure (title band and map) as RGB, [H, W, 3] uint8."""
    view: Box
    """The map's extent x0, x1, y0, y1 as drawn [m]."""
    time: float
    """Time since the episode began of the drawn state [s]."""
    state: WorldState
    """The drawn state of the lane (batch of 1)."""
    note: str = ""
    """What the title adds, e.g. that this is the episode's terminal state."""


def _cav_extent(env, state: WorldState) -> tuple[np.ndarray, np.ndarray] | None:
    """Lower and upper corners [2] of the alive CAVs of batch-1 `state` [m]; None if none is."""
    a = env.num_agents
    alive = to_numpy(state.alive[0, :a])
    if not alive.any():
        return None
    pos = to_numpy(state.pos[0, :a])[alive].astype(np.float64)
    return pos.min(0), pos.max(0)


def _follow_size(env, start: WorldState) -> tuple[float, float]:
    """Width and height [m] of the follow view of an episode that starts at batch-1 `start`."""
    wx0, wx1, wy0, wy1 = world_box(env.road)
    world = np.array([wx1 - wx0, wy1 - wy0]) + 2 * WORLD_MARGIN
    extent = _cav_extent(env, start)
    span = extent[1] - extent[0] if extent is not None else np.zeros(2)
    # Padding shows what is around the CAVs, but not beyond the world: on the highway the road
    # band, not tens of metres of verge. The CAVs themselves always fit.
    need = np.maximum(np.minimum(span + 2 * VIEW_PAD, world), span + 2 * FOLLOW_KEEP_IN)
    width = max(FOLLOW_VIEW_WIDTH, float(need[0]))
    tall = min(FOLLOW_VIEW_MAX_HEIGHT, float(world[1]))
    return width, max(MIN_VIEW_HEIGHT, tall, float(need[1]))


def _check_dpi(dpi) -> None:
    if isinstance(dpi, bool) or not isinstance(dpi, (int, float)) or not dpi > 0:
        raise ValueError(f"dpi must be a positive number [dots per inch], got {dpi!r}")


class SceneRenderer:
    """Successive states of one episode lane drawn at one fixed scale on one reused figure.

    `start` (a batch-1 WorldState, e.g. `env.state.select(torch.tensor([lane]))`) fixes the
    view's size in metres and the figure's size in pixels for good (see the module docstring);
    each `frame(state)` then centres the view on that state's alive CAVs. Used by
    `episode_frames` / `save_video` and by the PettingZoo env's `render()`.
    """

    def __init__(self, env, start: WorldState, dpi: float = 100):
        _check_dpi(dpi)
        self.env = env
        width, height = _follow_size(env, start)
        self.fig, self.ax = figure(height / width, dpi)
        # The figure's aspect is clipped to a sensible page; the view grows to fill the axes.
        box = fit_aspect((0.0, width, 0.0, height), axes_aspect(self.ax))
        self.size = (box[1] - box[0], box[3] - box[2])
        wx0, wx1, wy0, wy1 = world_box(env.road)
        self._world_lo = np.array([wx0, wy0]) - WORLD_MARGIN
        self._world_hi = np.array([wx1, wy1]) + WORLD_MARGIN
        extent = _cav_extent(env, start)
        if extent is None:
            x0, x1, y0, y1 = scene_box(env, start, 0)
            self._centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2], dtype=np.float64)
        else:
            self._centre = (extent[0] + extent[1]) / 2

    def view(self, state: WorldState) -> Box:
        """The view box [m] for batch-1 `state`: the fixed size, centred on its alive CAVs."""
        half = np.array(self.size) / 2
        extent = _cav_extent(self.env, state)
        if extent is not None:  # with none alive the view stays where it was
            self._centre = (extent[0] + extent[1]) / 2
        lo, hi = self._world_lo + half, self._world_hi - half
        # Keep to the world (road rather than verge); a view larger than the world is centred.
        c = np.where(lo <= hi, np.clip(self._centre, lo, hi), (lo + hi) / 2)
        if extent is not None:
            # ... unless that pushes a CAV out of view; CAVs spread wider than the view keep
            # the view on their middle.
            keep_lo = extent[1] - half + FOLLOW_KEEP_IN
            keep_hi = extent[0] + half - FOLLOW_KEEP_IN
            fits = keep_lo <= keep_hi
            c = np.where(fits, np.clip(c, np.minimum(keep_lo, keep_hi), keep_hi), self._centre)
        return (
            float(c[0] - half[0]),
            float(c[0] + half[0]),
            float(c[1] - half[1]),
            float(c[1] + half[1]),
        )

    def frame(self, state: WorldState, note: str = "", title: str | None = None) -> Frame:
        """Draw batch-1 `state` (title: scenario, episode, time and `note` unless given)."""
        ax = self.ax
        ax.clear()
        title = title or default_title(self.env, state, 0, note)
        draw_state(ax, self.env, state, 0, title, self.view(state))
        self.fig.canvas.draw()
        image = np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        view = (float(x0), float(x1), float(y0), float(y1))
        return Frame(image, view, float(state.time[0]), state, note)

    def close(self) -> None:
        """Drop the figure's artists (the Agg figure is in no global registry to close)."""
        self.fig.clear()


def _check_rollout(env, lane, max_steps, every, dpi) -> tuple[int, int]:
    """Checked lane and number of decision steps of a rollout."""
    _check_dpi(dpi)
    lane = check_lane(env, lane)
    horizon = env.config.horizon_steps if max_steps is None else max_steps
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}")
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    return lane, horizon


def _rollout_frames(env, policy, lane, horizon, every, dpi, obs, info) -> Iterator[Frame]:
    """Frames of a rollout, drawn as the env steps (see `episode_frames`); arguments checked."""
    if obs is None or info is None:
        obs, info = _current_obs(env)
    pick = torch.tensor([lane], device=env.device)
    start = env.state.select(pick)
    renderer = SceneRenderer(env, start, dpi)
    try:
        yield renderer.frame(start)
        for t in range(1, horizon + 1):
            before = env.state.select(pick)
            obs, _, _, _, _, info = env.step(policy(obs, info))
            final = info.get("final_index")
            if final is not None and bool((final == lane).any()):
                row = (final == lane).nonzero()[0]
                last, note = _terminal_state(env, info, row, before)
                yield renderer.frame(last, note)
                return
            if t % every == 0 or t == horizon:
                yield renderer.frame(env.state.select(pick))
    finally:
        renderer.close()


def episode_frames(
    env,
    policy,
    lane: int = 0,
    max_steps: int | None = None,
    every: int = 2,
    dpi: float = 100,
    obs: dict | None = None,
    info: dict | None = None,
) -> list[Frame]:
    """Roll out `policy` from the env's current (reset) state; the frames of lane `lane`.

    `policy(obs, info)` returns actions [B, A] long for every lane; the rollout stops when lane
    `lane`'s episode ends (it appears in info["final_index"]) or after `max_steps` decision
    steps (default: the horizon). A frame is drawn at the start, every `every` steps, and at
    the end, with the follow camera (fixed view size, see the module docstring). `obs`, `info`
    are those of the caller's reset (recomputed from env.state when omitted).

    Final frame: the env resets a finished lane inside `step`, so its terminal state is gone
    from `env.state`. The last frame is `info["final_state"]` (the finished lanes' terminal
    states, aligned with info["final_index"]) when the env provides it; otherwise it is the
    lane's state before the last step, titled with the outcome from info["episode"].
    """
    lane, horizon = _check_rollout(env, lane, max_steps, every, dpi)
    return list(_rollout_frames(env, policy, lane, horizon, every, dpi, obs, info))


# --- video files ---------------------------------------------------------------------------
def find_ffmpeg() -> str | None:
    """Path of an ffmpeg binary: the one on PATH, else imageio-ffmpeg's; None if neither."""
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:  # installed without its binary, and none elsewhere
        return None


@lru_cache(maxsize=4)
def _codec_args(ffmpeg: str) -> tuple[str, ...]:
    """Encoder options: H.264 plays everywhere; MPEG-4 part 2 is built into every ffmpeg."""
    try:
        found = subprocess.run(
            [ffmpeg, "-hide_banner", "-encoders"], capture_output=True, text=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        found = ""
    if " libx264 " in found:
        return ("-c:v", "libx264", "-preset", "medium", "-crf", "23")
    return ("-c:v", "mpeg4", "-q:v", "3")


def _frame_rate(fps: float, every: int) -> Fraction:
    """Video frames per second when each frame stands for `every` steps at `fps` steps/s."""
    return Fraction(fps / every).limit_denominator(1001)


def _hold_copies(rate: Fraction) -> int:
    """How many times the last frame is written so that it shows HOLD_LAST_FRAME or longer."""
    return max(1, math.ceil(HOLD_LAST_FRAME * rate))


def _write_gif(tmp: str, frames: Iterator[Frame], fps: float, every: int) -> None:
    images = [Image.fromarray(f.image) for f in frames]  # PIL needs them all at once
    step_ms = int(round(1000.0 * every / fps))
    durations = [step_ms] * (len(images) - 1) + [max(step_ms, int(1000 * HOLD_LAST_FRAME))]
    rest = {"save_all": True, "append_images": images[1:], "duration": durations, "loop": 0}
    images[0].save(tmp, format="GIF", **rest)


def _write_mp4(
    tmp: str, path: Path, frames: Iterator[Frame], fps: float, every: int, ffmpeg: str
) -> None:
    """Pipe raw RGB frames to ffmpeg as they are drawn, so the episode is never all in memory."""
    rate = _frame_rate(fps, every)
    first = next(frames)
    h, w, _ = first.image.shape
    cmd = [
        ffmpeg,
        *("-hide_banner", "-loglevel", "error", "-nostdin", "-y"),
        *("-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}"),
        *("-framerate", f"{rate.numerator}/{rate.denominator}", "-i", "pipe:0"),
        # yuv420p (what players expect) needs even sides.
        *("-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-pix_fmt", "yuv420p"),
        *_codec_args(ffmpeg),
        *("-movflags", "+faststart", "-f", "mp4", tmp),
    ]
    with tempfile.TemporaryFile() as err:  # a file, not a pipe: a chatty ffmpeg cannot block
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err)
        try:
            try:
                last = first
                for frame in frames:
                    proc.stdin.write(last.image.tobytes())
                    if frame.image.shape != first.image.shape:
                        raise RuntimeError(
                            f"frame size changed from {first.image.shape} to "
                            f"{frame.image.shape} while writing {path}"
                        )
                    last = frame
                for _ in range(_hold_copies(rate)):
                    proc.stdin.write(last.image.tobytes())
                proc.stdin.close()
                broken = False
            except BrokenPipeError:  # ffmpeg quit early; its message is in `err`
                broken = True
                with contextlib.suppress(BrokenPipeError):
                    proc.stdin.close()
            code = proc.wait()
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        if code != 0 or broken:
            err.seek(0)
            message = err.read().decode(errors="replace").strip()[-2000:]
            raise RuntimeError(f"ffmpeg ({ffmpeg}) failed writing {path} (exit {code}): {message}")


def save_video(
    env,
    policy,
    path: str | os.PathLike,
    lane: int = 0,
    max_steps: int | None = None,
    fps: float = 10.0,
    every: int = 2,
    overwrite: bool = False,
    dpi: float = 100,
    obs: dict | None = None,
    info: dict | None = None,
) -> Path:
    """Roll out `policy` and write lane `lane` as a video: GIF or MP4, by the suffix of `path`.

    The rollout and its frames are those of `episode_frames` (same arguments). `fps` is decision
    steps shown per second of playback (10 = real time at dt 0.1 s), so each frame lasts
    every / fps seconds; the last frame is shown for at least HOLD_LAST_FRAME. MP4 needs ffmpeg
    (see `find_ffmpeg`); without it `.mp4` raises ValueError before anything runs. Raises
    FileExistsError if `path` exists and `overwrite` is False; returns the path.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"path must end in {' or '.join(VIDEO_SUFFIXES)}, got {str(path)!r}")
    ffmpeg = None
    if suffix in MP4_SUFFIXES:
        ffmpeg = find_ffmpeg()
        if ffmpeg is None:
            raise ValueError(
                f"cannot write {str(path)!r}: MP4 needs ffmpeg, and there is none on PATH nor "
                "from imageio-ffmpeg; install ffmpeg (or `pip install imageio-ffmpeg`), "
                "or write a .gif instead"
            )
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise ValueError(f"fps must be positive [decision steps per second], got {fps!r}")
    lane, horizon = _check_rollout(env, lane, max_steps, every, dpi)
    path = check_output(path, VIDEO_SUFFIXES, overwrite)

    def write(tmp: str) -> None:
        frames = _rollout_frames(env, policy, lane, horizon, every, dpi, obs, info)
        try:
            if ffmpeg is None:
                _write_gif(tmp, frames, fps, every)
            else:
                _write_mp4(tmp, path, frames, fps, every, ffmpeg)
        finally:
            frames.close()  # releases the figure even when writing stopped early

    return atomic_write(path, write)


def save_gif(env, policy, path: str | os.PathLike, **options) -> Path:
    """`save_video` (the same options) for a path that must end in .gif (ValueError otherwise)."""
    if Path(path).suffix.lower() not in GIF_SUFFIXES:
        raise ValueError(f"path must end in {' or '.join(GIF_SUFFIXES)}, got {str(path)!r}")
    return save_video(env, policy, path, **options)

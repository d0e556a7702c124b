"""Top-down pictures of one episode lane of a `BatchedEnv`: PNG snapshots, GIF and MP4 videos.

The style follows the paper's Fig. 1: CAVs green, UCVs red, the hazard vehicle red with a
yellow triangle, crashed vehicles crossed out. Figures are `matplotlib.figure.Figure` objects
on their own Agg canvas, so rendering never touches pyplot's global backend or figure list.
Static geometry (roads, buildings) loops over the few roads; vehicles are drawn as one
collection per layer from the lane's tensors (read with `.cpu()`).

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
needs only Pillow. Every file is written to a temporary name next to its path and moved into
place, and an existing file is replaced only with overwrite=True.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar
from PIL import Image

from safecav.experiments.policies import keep_lane_policy, random_policy
from safecav.sim.road import SIGNAL_GREEN, SIGNAL_RED, SIGNAL_YELLOW
from safecav.sim.state import ROLE_CAV, ROLE_HAZV, ROLE_UCV, WorldState

__all__ = [
    "Frame",
    "SceneRenderer",
    "draw_scene",
    "episode_frames",
    "find_ffmpeg",
    "keep_lane_policy",
    "random_policy",
    "save_gif",
    "save_png",
    "save_state_png",
    "save_video",
]

COLOR_BACKGROUND = "#e9ede3"  # verge / off-road ground
COLOR_PAVEMENT = "#9a9da1"
COLOR_MARKING = "#ffffff"
COLOR_CENTER_LINE = "#f2c230"  # the line between opposing directions
COLOR_BUILDING = "#59606b"
COLOR_BUILDING_EDGE = "#3b4048"
COLOR_CAV = "#2ca02c"
COLOR_UCV = "#d62728"
COLOR_HAZV = "#d62728"
COLOR_HAZARD_MARK = "#ffd400"
COLOR_VEHICLE_EDGE = "#1a1a1a"
COLOR_WINDSHIELD = "#16222e"
COLOR_CRASH = "#000000"
COLOR_RADAR = "#1f5fbf"
COLOR_LABEL = "#ffffff"
SIGNAL_COLORS = {SIGNAL_GREEN: "#1fd14a", SIGNAL_YELLOW: "#ffc400", SIGNAL_RED: "#e8182c"}
ROLE_COLORS = {ROLE_CAV: COLOR_CAV, ROLE_UCV: COLOR_UCV, ROLE_HAZV: COLOR_HAZV}

VIEW_PAD = 30.0
"""Margin around the bounding box of the alive vehicles [m]."""
MIN_VIEW_WIDTH = 120.0
"""Smallest width of the view [m]."""
MIN_VIEW_HEIGHT = 40.0
"""Smallest height of the view [m]."""
WORLD_MARGIN = 15.0
"""How far the view may reach beyond the outermost pavement or building [m]."""
DASH_LENGTH, DASH_GAP = 3.0, 6.0
"""Painted and empty lengths of a dashed lane line [m]."""
FIGURE_WIDTH = 7.5
"""Width of saved figures [in]."""
HEADER_HEIGHT = 0.32
"""Band above the map for the title and legend [in]."""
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
PNG_SUFFIXES = (".png",)
GIF_SUFFIXES = (".gif",)
MP4_SUFFIXES = (".mp4",)
VIDEO_SUFFIXES = GIF_SUFFIXES + MP4_SUFFIXES

Box = tuple[float, float, float, float]  # xmin, xmax, ymin, ymax [m]

_LABEL_STYLE = {
    "color": COLOR_LABEL,
    "fontsize": 7,
    "fontweight": "bold",
    "ha": "center",
    "va": "center",
}
_LEGEND_STYLE = {
    "loc": "lower right",
    "bbox_to_anchor": (1.0, 1.0),
    "frameon": False,
    "fontsize": 7.5,
    "handlelength": 1.4,
    "columnspacing": 1.0,
    "borderaxespad": 0.2,
}
_SCALE_STYLE = {
    "loc": "lower left",
    "pad": 0.4,
    "borderpad": 0.6,
    "sep": 3,
    "frameon": True,
    "size_vertical": 0,
    "fontproperties": {"size": 7},
}


# --- geometry helpers ----------------------------------------------------------------------
def _check_lane(env, lane: int) -> int:
    if isinstance(lane, bool) or not isinstance(lane, int) or not 0 <= lane < env.num_envs:
        raise ValueError(f"lane must be an integer in 0..{env.num_envs - 1}, got {lane!r}")
    return lane


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _boxes(center: np.ndarray, heading: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World corners [M, P, 2] of polygons `local` [M, P, 2] given in each vehicle's frame."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    x, y = local[..., 0], local[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1) + center[:, None, :]


def _world_box(road) -> Box:
    """Bounding box of all pavement and buildings [m]."""
    w = road.lane_width
    lanes = road.num_lanes.to(torch.float32)
    ends = torch.stack([torch.zeros_like(road.length), road.length], 1)  # [R, 2]
    sides = torch.stack([torch.full_like(lanes, -w / 2), (lanes - 0.5) * w], 1)  # [R, 2]
    pts = (
        road.origin[:, None, None, :]
        + ends[:, :, None, None] * road.direction[:, None, None, :]
        + sides[:, None, :, None] * road.left_normal[:, None, None, :]
    ).reshape(-1, 2)
    if road.buildings is not None and road.buildings.numel() > 0:
        pts = torch.cat([pts, road.buildings[:, :2], road.buildings[:, 2:]], 0)
    lo, hi = _np(pts.amin(0)), _np(pts.amax(0))
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _scene_box(env, state: WorldState, lane: int) -> Box:
    """Padded bounding box of the alive vehicles of `lane` (all vehicles if none is alive).

    The box is then cut to the world's extent plus WORLD_MARGIN, so that a highway picture is
    a band along the road rather than mostly empty verge.
    """
    pos, alive = _np(state.pos[lane]), _np(state.alive[lane])
    pts = pos[alive] if alive.any() else pos
    (x0, y0), (x1, y1) = pts.min(0) - VIEW_PAD, pts.max(0) + VIEW_PAD
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hw, hh = max(x1 - x0, MIN_VIEW_WIDTH) / 2, max(y1 - y0, MIN_VIEW_HEIGHT) / 2
    wx0, wx1, wy0, wy1 = _world_box(env.road)
    m = WORLD_MARGIN
    x0, x1 = max(cx - hw, wx0 - m), min(cx + hw, wx1 + m)
    y0, y1 = max(cy - hh, wy0 - m), min(cy + hh, wy1 + m)
    if x1 <= x0 or y1 <= y0:  # vehicles outside the world: keep the uncut box
        return cx - hw, cx + hw, cy - hh, cy + hh
    return x0, x1, y0, y1


def _fit_aspect(box: Box, aspect: float) -> Box:
    """Grow `box` symmetrically until height / width equals `aspect`."""
    x0, x1, y0, y1 = box
    cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
    w, h = max(w, h / aspect), max(h, w * aspect)
    return cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2


def _axes_aspect(ax) -> float:
    """Height / width of the axes box on the figure."""
    fw, fh = ax.figure.get_size_inches()
    pos = ax.get_position()
    return float(pos.height * fh / max(pos.width * fw, 1e-9))


# --- static layers -------------------------------------------------------------------------
def _road_segments(road, r: int) -> list[tuple[float, float]]:
    """Intervals of s on road r outside the junction box, where lane lines are painted [m]."""
    length = float(road.length[r])
    if not road.has_junction or road.junction_entry_s is None:
        return [(0.0, length)]
    entry = float(road.junction_entry_s[r])
    return [(0.0, entry), (entry + 2 * road.junction_half_size, length)]


def _center_edges(origin, direction, normal, left_d) -> np.ndarray:
    """[R] bool: the road's left edge coincides with an opposing road's left edge."""
    edge = origin + left_d[:, None] * normal  # [R, 2]
    opposing = direction @ direction.T < -0.99  # [R, R]
    offset = np.abs(((edge[None, :, :] - edge[:, None, :]) * normal[:, None, :]).sum(-1))
    return (opposing & (offset < 1e-3)).any(1)


def _draw_roads(ax, road) -> None:
    w = road.lane_width
    origin, direction = _np(road.origin), _np(road.direction)
    normal, length = _np(road.left_normal), _np(road.length)
    lanes = _np(road.num_lanes)
    right_d, left_d = np.full(len(lanes), -w / 2), (lanes - 0.5) * w
    # Pavement: one rectangle per road plus the junction box.
    s_ends = np.stack([np.zeros_like(length), length], 1)  # [R, 2]
    corners = [
        origin + s_ends[:, i : i + 1] * direction + d[:, None] * normal
        for i, d in ((0, right_d), (1, right_d), (1, left_d), (0, left_d))
    ]
    polys = list(np.stack(corners, 1))
    if road.has_junction:
        (cx, cy), h = road.junction_center, road.junction_half_size
        polys.append(
            np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])
        )
    ax.add_collection(PolyCollection(polys, facecolors=COLOR_PAVEMENT, edgecolors="none", zorder=1))
    center = _center_edges(origin, direction, normal, left_d)
    solid, yellow, dashed, stops = [], [], [], []
    for r in range(len(lanes)):

        def at(s, d, r=r):
            return origin[r] + s * direction[r] + d * normal[r]

        for lo, hi in _road_segments(road, r):
            solid.append([at(lo, right_d[r]), at(hi, right_d[r])])
            (yellow if center[r] else solid).append([at(lo, left_d[r]), at(hi, left_d[r])])
            starts = np.arange(lo, hi, DASH_LENGTH + DASH_GAP)
            ends = np.minimum(starts + DASH_LENGTH, hi)
            for lane in range(1, int(lanes[r])):
                d = (lane - 0.5) * w
                dashed.extend([at(a, d), at(b, d)] for a, b in zip(starts, ends, strict=True))
        if road.has_junction and road.junction_entry_s is not None:
            s_stop = float(road.stop_line_s[r])
            stops.append([at(s_stop, right_d[r]), at(s_stop, left_d[r])])
    ax.add_collection(LineCollection(solid, colors=COLOR_MARKING, linewidths=1.1, zorder=2))
    ax.add_collection(LineCollection(dashed, colors=COLOR_MARKING, linewidths=0.9, zorder=2))
    if yellow:
        ax.add_collection(
            LineCollection(yellow, colors=COLOR_CENTER_LINE, linewidths=1.4, zorder=2)
        )
    if stops:
        ax.add_collection(LineCollection(stops, colors=COLOR_MARKING, linewidths=2.2, zorder=2))


def _draw_buildings(ax, road) -> None:
    if road.buildings is None or road.buildings.numel() == 0:
        return
    b = _np(road.buildings)  # [Q, 4]
    polys = np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [2, 3]], b[:, [0, 3]]], 1)
    style = {"edgecolors": COLOR_BUILDING_EDGE, "linewidths": 0.8, "zorder": 3}
    ax.add_collection(PolyCollection(polys, facecolors=COLOR_BUILDING, **style))


def _draw_radar(ax, road) -> None:
    if road.radar_position is None:
        return
    x, y = road.radar_position
    ax.add_patch(Circle((x, y), road.radar_range, facecolor=COLOR_RADAR, alpha=0.07, zorder=1.5))
    edge = {"edgecolor": COLOR_RADAR, "alpha": 0.55, "linestyle": (0, (4, 3)), "zorder": 3.5}
    ax.add_patch(Circle((x, y), road.radar_range, fill=False, linewidth=0.9, **edge))
    ax.plot([x], [y], marker="D", markersize=5.5, color=COLOR_RADAR, mec="white", mew=0.8, zorder=4)


def _draw_signals(ax, env, state: WorldState, lane: int) -> None:
    road = env.road
    if not road.has_junction or road.signal_group is None or road.junction_entry_s is None:
        return
    sig = _np(env.signal_state(state)[lane])  # [R]
    # The signal head stands on the kerb to the right of the stop line, off the pavement.
    d = torch.full_like(road.stop_line_s, -road.lane_width / 2 - 1.6)
    roads = torch.arange(road.num_roads, device=road.origin.device)
    where = _np(road.cartesian(road.stop_line_s, d, roads))  # [R, 2]
    colors = [SIGNAL_COLORS[int(v)] for v in sig]
    style = {"edgecolors": "#111111", "linewidths": 1.0, "zorder": 6}
    ax.scatter(where[:, 0], where[:, 1], s=46, c=colors, marker="o", **style)


# --- vehicles ------------------------------------------------------------------------------
def _draw_vehicles(ax, env, state: WorldState, lane: int) -> None:
    alive = _np(state.alive[lane])
    if not alive.any():
        return
    idx = np.nonzero(alive)[0]
    pos, heading = _np(state.pos[lane])[idx], _np(state.heading[lane])[idx]
    length, width = _np(state.length[lane])[idx], _np(state.width[lane])[idx]
    role, crashed = _np(state.role[lane])[idx], _np(state.crashed[lane])[idx]
    hl, hw = (length / 2)[:, None], (width / 2)[:, None]
    body = np.stack([np.hstack([-hl, hl, hl, -hl]), np.hstack([-hw, -hw, hw, hw])], -1)
    body_w = _boxes(pos, heading, body)
    faces = [ROLE_COLORS.get(int(r), COLOR_UCV) for r in role]
    outline = {"edgecolors": COLOR_VEHICLE_EDGE, "linewidths": 0.7}
    ax.add_collection(PolyCollection(body_w, facecolors=faces, zorder=7, **outline))
    # A windshield near the front makes the heading readable at a glance.
    xs = np.hstack([0.22 * hl, 0.50 * hl, 0.50 * hl, 0.22 * hl])
    ys = np.hstack([-0.78 * hw, -0.66 * hw, 0.66 * hw, 0.78 * hw])
    shield = _boxes(pos, heading, np.stack([xs, ys], -1))
    glass = {"facecolors": COLOR_WINDSHIELD, "edgecolors": "none", "alpha": 0.75}
    ax.add_collection(PolyCollection(shield, zorder=7.1, **glass))
    haz = role == ROLE_HAZV
    if haz.any():
        side = 1.35 * width[haz]
        # Upright on the page, like a warning sign, whatever the car's heading.
        unit = np.array([[-0.5, -np.sqrt(3) / 6], [0.5, -np.sqrt(3) / 6], [0.0, np.sqrt(3) / 3]])
        tri = side[:, None, None] * unit + pos[haz][:, None, :]  # [H, 3, 2]
        ax.add_collection(PolyCollection(tri, facecolors=COLOR_HAZARD_MARK, zorder=7.5, **outline))
    if crashed.any():
        grow = _boxes(pos[crashed], heading[crashed], 1.15 * body[crashed])
        cross = np.concatenate([grow[:, [0, 2]], grow[:, [1, 3]]], 0)
        ax.add_collection(LineCollection(cross, colors=COLOR_CRASH, linewidths=2.0, zorder=8))
    # Text artists have no batched form; there are only A (a handful of) CAV labels.
    # Labels sit on the rear half so that the windshield stays visible.
    at = pos - (0.22 * length)[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    for j in np.nonzero((role == ROLE_CAV) & (idx < env.num_agents))[0]:
        ax.text(*at[j], str(int(idx[j])), zorder=9, **_LABEL_STYLE)


def _legend(ax, env, state: WorldState, lane: int) -> None:
    roles = set(_np(state.role[lane]).tolist())
    edge = COLOR_VEHICLE_EDGE
    entries: list[tuple[object, str]] = [(Patch(fc=COLOR_CAV, ec=edge), "CAV")]
    if ROLE_UCV in roles:
        entries.append((Patch(fc=COLOR_UCV, ec=edge), "UCV"))
    if ROLE_HAZV in roles:
        mark = Line2D([], [], marker="^", ls="", ms=6, mfc=COLOR_HAZARD_MARK, mec=edge)
        entries.append(((Patch(fc=COLOR_HAZV, ec=edge), mark), "HAZV"))
    if bool(state.crashed[lane].any()):
        cross = Line2D([], [], marker="x", ls="", ms=7, mew=2, color=COLOR_CRASH)
        entries.append((cross, "crashed"))
    if env.road.radar_position is not None:
        entries.append(
            (Line2D([], [], marker="D", ls="", ms=5, color=COLOR_RADAR, mec="white"), "radar")
        )
    handles, labels = zip(*entries, strict=True)
    tuples = {tuple: HandlerTuple(ndivide=None, pad=0.0)}
    ax.legend(handles, labels, ncol=len(entries), handler_map=tuples, **_LEGEND_STYLE)


def _scale_bar(ax, width: float) -> None:
    target = width * 0.15
    length = max((v for v in (5, 10, 20, 50, 100, 200, 500) if v <= target), default=5)
    bar = AnchoredSizeBar(ax.transData, length, f"{length} m", **_SCALE_STYLE)
    bar.patch.set(facecolor="white", alpha=0.85, edgecolor="none")
    bar.set_zorder(10)
    ax.add_artist(bar)


# --- public drawing ------------------------------------------------------------------------
def _draw_state(ax, env, state: WorldState, lane: int, title: str | None, view=None) -> Box:
    """Draw episode `lane` of `state` on `ax`; returns the view box actually used."""
    box = _fit_aspect(view if view is not None else _scene_box(env, state, lane), _axes_aspect(ax))
    ax.set_facecolor(COLOR_BACKGROUND)
    _draw_roads(ax, env.road)
    _draw_buildings(ax, env.road)
    _draw_radar(ax, env.road)
    _draw_signals(ax, env, state, lane)
    _draw_vehicles(ax, env, state, lane)
    ax.set_xlim(box[0], box[1])
    ax.set_ylim(box[2], box[3])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set(color="#555555", linewidth=0.8)
    _scale_bar(ax, box[1] - box[0])
    _legend(ax, env, state, lane)
    if title:
        ax.set_title(title, loc="left", fontsize=9, pad=4)
    return box


def draw_scene(ax, env, lane: int = 0, title: str | None = None) -> None:
    """Top-down picture of episode lane `lane` of `env` (a BatchedEnv) on matplotlib `ax`."""
    _draw_state(ax, env, env.state, _check_lane(env, lane), title)


def _default_title(env, state: WorldState, lane: int, note: str = "") -> str:
    t = float(state.time[lane])
    a = env.num_agents
    text = f"{env.scenario.name}   episode {int(state.episode[lane])}   t = {t:.1f} s"
    if bool(state.crashed[lane, :a].any()):
        text += "   CAV collision"
    return text + note


def _figure(aspect: float, dpi: int) -> tuple[Figure, object]:
    """A figure on its own Agg canvas with one map axes of height/width `aspect` under a header."""
    aspect = float(np.clip(aspect, 0.3, 1.3))
    map_h = FIGURE_WIDTH * aspect
    fig = Figure(figsize=(FIGURE_WIDTH, map_h + HEADER_HEIGHT), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    total = map_h + HEADER_HEIGHT
    ax = fig.add_axes(
        (0.005, 0.005 * FIGURE_WIDTH / total, 0.99, (map_h - 0.01 * FIGURE_WIDTH) / total)
    )
    return fig, ax


def _box_aspect(box: Box) -> float:
    return (box[3] - box[2]) / (box[1] - box[0])


# --- files ---------------------------------------------------------------------------------
def _check_output(path: str | os.PathLike, suffixes: tuple[str, ...], overwrite: bool) -> Path:
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"path must end in {' or '.join(suffixes)}, got {str(path)!r}")
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"{path} already exists; pass overwrite=True (CLI flag --overwrite) to replace it"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _atomic_write(path: Path, write: Callable[[str], None]) -> Path:
    """Run `write(tmp)` on a temporary file next to `path`, then move it into place."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a figure is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def save_png(env, path, lane: int = 0, overwrite: bool = False, dpi: int = 120, title=None) -> Path:
    """Write the current scene of episode lane `lane` as a PNG; returns the path.

    `title` defaults to scenario, episode and time. Raises FileExistsError if `path`
    exists and `overwrite` is False, ValueError for a suffix other than .png.
    """
    return save_state_png(env, env.state, path, _check_lane(env, lane), overwrite, dpi, title)


def save_state_png(
    env, state: WorldState, path, lane: int = 0, overwrite: bool = False, dpi: int = 120, title=None
) -> Path:
    """Write lane `lane` of `state` (a WorldState of `env`'s scenario, e.g. the terminal
    states in info["final_state"]) as a PNG; as `save_png` otherwise."""
    path = _check_output(path, PNG_SUFFIXES, overwrite)
    if isinstance(lane, bool) or not isinstance(lane, int) or not 0 <= lane < state.time.shape[0]:
        raise ValueError(f"lane must be an integer in 0..{state.time.shape[0] - 1}, got {lane!r}")
    box = _scene_box(env, state, lane)
    fig, ax = _figure(_box_aspect(box), dpi)
    _draw_state(ax, env, state, lane, title or _default_title(env, state, lane), box)
    return _atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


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
    alive = _np(state.alive[0, :a])
    if not alive.any():
        return None
    pos = _np(state.pos[0, :a])[alive].astype(np.float64)
    return pos.min(0), pos.max(0)


def _follow_size(env, start: WorldState) -> tuple[float, float]:
    """Width and height [m] of the follow view of an episode that starts at batch-1 `start`."""
    wx0, wx1, wy0, wy1 = _world_box(env.road)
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
        self.fig, self.ax = _figure(height / width, dpi)
        # The figure's aspect is clipped to a sensible page; the view grows to fill the axes.
        box = _fit_aspect((0.0, width, 0.0, height), _axes_aspect(self.ax))
        self.size = (box[1] - box[0], box[3] - box[2])
        wx0, wx1, wy0, wy1 = _world_box(env.road)
        self._world_lo = np.array([wx0, wy0]) - WORLD_MARGIN
        self._world_hi = np.array([wx1, wy1]) + WORLD_MARGIN
        extent = _cav_extent(env, start)
        if extent is None:
            x0, x1, y0, y1 = _scene_box(env, start, 0)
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
        title = title or _default_title(self.env, state, 0, note)
        _draw_state(ax, self.env, state, 0, title, self.view(state))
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
    lane = _check_lane(env, lane)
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
    path = _check_output(path, VIDEO_SUFFIXES, overwrite)

    def write(tmp: str) -> None:
        frames = _rollout_frames(env, policy, lane, horizon, every, dpi, obs, info)
        try:
            if ffmpeg is None:
                _write_gif(tmp, frames, fps, every)
            else:
                _write_mp4(tmp, path, frames, fps, every, ffmpeg)
        finally:
            frames.close()  # releases the figure even when writing stopped early

    return _atomic_write(path, write)


def save_gif(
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
    """`save_video` for a path that must end in .gif (ValueError otherwise)."""
    if Path(path).suffix.lower() not in GIF_SUFFIXES:
        raise ValueError(f"path must end in {' or '.join(GIF_SUFFIXES)}, got {str(path)!r}")
    return save_video(env, policy, path, lane, max_steps, fps, every, overwrite, dpi, obs, info)

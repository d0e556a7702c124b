"""Top-down pictures of one episode lane of a `BatchedEnv`: the drawing, and PNG snapshots.

The style follows the paper's Fig. 1: CAVs green, UCVs red, the hazard vehicle red with a
yellow triangle, crashed vehicles crossed out. Figures are `matplotlib.figure.Figure` objects
on their own Agg canvas, so rendering never touches pyplot's global backend or figure list.
Static geometry (roads, buildings) loops over the few roads; vehicles are drawn as one
collection per layer from the lane's tensors (read with `.cpu()`). Every file is written to a
temporary name next to its path and moved into place, and an existing file is replaced only
with overwrite=True. Videos: `safecav.viz.video`.
"""

from __future__ import annotations

import os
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

from safecav.files import atomic_write
from safecav.sim.road import SIGNAL_GREEN, SIGNAL_RED, SIGNAL_YELLOW
from safecav.sim.state import ROLE_CAV, ROLE_HAZV, ROLE_UCV, WorldState

__all__ = ["draw_scene", "save_png", "save_state_png"]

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
PNG_SUFFIXES = (".png",)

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
def check_lane(env, lane: int) -> int:
    if isinstance(lane, bool) or not isinstance(lane, int) or not 0 <= lane < env.num_envs:
        raise ValueError(f"lane must be an integer in 0..{env.num_envs - 1}, got {lane!r}")
    return lane


def to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _boxes(center: np.ndarray, heading: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World corners [M, P, 2] of polygons `local` [M, P, 2] given in each vehicle's frame."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    x, y = local[..., 0], local[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1) + center[:, None, :]


def world_box(road) -> Box:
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
    lo, hi = to_numpy(pts.amin(0)), to_numpy(pts.amax(0))
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def scene_box(env, state: WorldState, lane: int) -> Box:
    """Padded bounding box of the alive vehicles of `lane` (all vehicles if none is alive).

    The box is then cut to the world's extent plus WORLD_MARGIN, so that a highway picture is
    a band along the road rather than mostly empty verge.
    """
    pos, alive = to_numpy(state.pos[lane]), to_numpy(state.alive[lane])
    pts = pos[alive] if alive.any() else pos
    (x0, y0), (x1, y1) = pts.min(0) - VIEW_PAD, pts.max(0) + VIEW_PAD
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hw, hh = max(x1 - x0, MIN_VIEW_WIDTH) / 2, max(y1 - y0, MIN_VIEW_HEIGHT) / 2
    wx0, wx1, wy0, wy1 = world_box(env.road)
    m = WORLD_MARGIN
    x0, x1 = max(cx - hw, wx0 - m), min(cx + hw, wx1 + m)
    y0, y1 = max(cy - hh, wy0 - m), min(cy + hh, wy1 + m)
    if x1 <= x0 or y1 <= y0:  # vehicles outside the world: keep the uncut box
        return cx - hw, cx + hw, cy - hh, cy + hh
    return x0, x1, y0, y1


def fit_aspect(box: Box, aspect: float) -> Box:
    """Grow `box` symmetrically until height / width equals `aspect`."""
    x0, x1, y0, y1 = box
    cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
    w, h = max(w, h / aspect), max(h, w * aspect)
    return cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2


def axes_aspect(ax) -> float:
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
    origin, direction = to_numpy(road.origin), to_numpy(road.direction)
    normal, length = to_numpy(road.left_normal), to_numpy(road.length)
    lanes = to_numpy(road.num_lanes)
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
    b = to_numpy(road.buildings)  # [Q, 4]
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
    sig = to_numpy(env.signal_state(state)[lane])  # [R]
    # The signal head stands on the kerb to the right of the stop line, off the pavement.
    d = torch.full_like(road.stop_line_s, -road.lane_width / 2 - 1.6)
    roads = torch.arange(road.num_roads, device=road.origin.device)
    where = to_numpy(road.cartesian(road.stop_line_s, d, roads))  # [R, 2]
    colors = [SIGNAL_COLORS[int(v)] for v in sig]
    style = {"edgecolors": "#111111", "linewidths": 1.0, "zorder": 6}
    ax.scatter(where[:, 0], where[:, 1], s=46, c=colors, marker="o", **style)


# --- vehicles ------------------------------------------------------------------------------
def _draw_vehicles(ax, env, state: WorldState, lane: int) -> None:
    alive = to_numpy(state.alive[lane])
    if not alive.any():
        return
    idx = np.nonzero(alive)[0]
    pos, heading = to_numpy(state.pos[lane])[idx], to_numpy(state.heading[lane])[idx]
    length, width = to_numpy(state.length[lane])[idx], to_numpy(state.width[lane])[idx]
    role, crashed = to_numpy(state.role[lane])[idx], to_numpy(state.crashed[lane])[idx]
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
    roles = set(to_numpy(state.role[lane]).tolist())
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
def draw_state(ax, env, state: WorldState, lane: int, title: str | None, view=None) -> Box:
    """Draw episode `lane` of `state` on `ax`; returns the view box actually used."""
    box = fit_aspect(view if view is not None else scene_box(env, state, lane), axes_aspect(ax))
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
    draw_state(ax, env, env.state, check_lane(env, lane), title)


def default_title(env, state: WorldState, lane: int, note: str = "") -> str:
    t = float(state.time[lane])
    a = env.num_agents
    text = f"{env.scenario.name}   episode {int(state.episode[lane])}   t = {t:.1f} s"
    if bool(state.crashed[lane, :a].any()):
        text += "   CAV collision"
    return text + note


def figure(aspect: float, dpi: int) -> tuple[Figure, object]:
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
def check_output(path: str | os.PathLike, suffixes: tuple[str, ...], overwrite: bool) -> Path:
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"path must end in {' or '.join(suffixes)}, got {str(path)!r}")
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"{path} already exists; pass overwrite=True (CLI flag --overwrite) to replace it"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def save_png(env, path, lane: int = 0, overwrite: bool = False, dpi: int = 120, title=None) -> Path:
    """Write the current scene of episode lane `lane` as a PNG; returns the path.

    `title` defaults to scenario, episode and time. Raises FileExistsError if `path`
    exists and `overwrite` is False, ValueError for a suffix other than .png.
    """
    return save_state_png(env, env.state, path, check_lane(env, lane), overwrite, dpi, title)


def save_state_png(
    env, state: WorldState, path, lane: int = 0, overwrite: bool = False, dpi: int = 120, title=None
) -> Path:
    """Write lane `lane` of `state` (a WorldState of `env`'s scenario, e.g. the terminal
    states in info["final_state"]) as a PNG; as `save_png` otherwise."""
    path = check_output(path, PNG_SUFFIXES, overwrite)
    if isinstance(lane, bool) or not isinstance(lane, int) or not 0 <= lane < state.time.shape[0]:
        raise ValueError(f"lane must be an integer in 0..{state.time.shape[0] - 1}, got {lane!r}")
    box = scene_box(env, state, lane)
    fig, ax = figure(_box_aspect(box), dpi)
    draw_state(ax, env, state, lane, title or default_title(env, state, lane), box)
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))

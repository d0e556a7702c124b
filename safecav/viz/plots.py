"""Shared pieces of the project's charts (harness figures, `safecav compare`): one colour per
method and policy, a figure on its own Agg canvas (never pyplot's global state), and an atomic
PNG writer."""

from __future__ import annotations

from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from safecav.files import atomic_write

COLOR_FREE, COLOR_COLLISION = "#2ca02c", "#d62728"
"""Markers of collision-free and colliding episodes."""
METHOD_COLORS = {
    "gt-ca2c": "#1f77b4",
    "fc-ca2c": "#ff7f0e",
    "gt-ca2c-noss": "#9467bd",
    "gt-cppo": "#2ca02c",
    "fc-cppo": "#8c564b",
    "idm-mobil": "#7f7f7f",
    "random": "#bcbd22",
    "keep-lane": "#17becf",
    "planner": "#d62728",
}
"""Colour of every method and reference policy, the same in every chart."""


def new_figure(width: float, height: float) -> Figure:
    """A white figure of `width` x `height` [inch] at 120 dpi on its own canvas."""
    fig = Figure(figsize=(width, height), dpi=120, facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: Path) -> str:
    """Write `fig` as a PNG at `path` atomically (folders made as needed); returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", bbox_inches="tight"))
    return str(path)


__all__ = ["COLOR_COLLISION", "COLOR_FREE", "METHOD_COLORS", "new_figure", "save_figure"]

"""The paper's published Tables I and II, and which of the harness's rows each one compares with.

The numbers are transcribed from Tables I and II of the paper this project implements,
"Spatial-Temporal-Aware Safe Multi-Agent Reinforcement Learning of Connected Autonomous
Vehicles in Challenging Scenarios" (Zhang, Han, Wang and Miao; docs/design.md). Each entry is
(collision-free rate, mean episode return) as printed there. Returns come from CARLA with the
paper's own reward and horizon, so only the rates and the ordering of methods compare with
this simulator's numbers (docs/results.md).
"""

from __future__ import annotations

from typing import NamedTuple


class PaperCell(NamedTuple):
    """One published entry."""

    collision_free: float
    """Collision-free rate, 0-1 (the paper prints a percentage)."""
    mean_return: float
    """Mean episode return in the paper's reward units (CARLA; not this simulator's)."""


PAPER_TABLE1: dict[tuple[str, str], PaperCell] = {
    ("intersection", "gt-ca2c-noss"): PaperCell(0.21, 430.8),
    ("intersection", "fc-ca2c"): PaperCell(0.93, 572.8),
    ("intersection", "gt-ca2c"): PaperCell(0.96, 624.8),
    ("highway", "gt-ca2c-noss"): PaperCell(0.00, 166.4),
    ("highway", "fc-ca2c"): PaperCell(0.91, 920.1),
    ("highway", "gt-ca2c"): PaperCell(0.95, 955.6),
}
"""The paper's Table I (training), by (scenario, method)."""

PAPER_TABLE2: dict[tuple[str, str], PaperCell] = {
    ("intersection", "gt-ca2c-noss"): PaperCell(0.20, 444.8),
    ("intersection", "fc-ca2c"): PaperCell(0.86, 579.6),
    ("intersection", "gt-ca2c"): PaperCell(0.94, 586.8),
    ("highway", "gt-ca2c-noss"): PaperCell(0.02, 185.3),
    ("highway", "fc-ca2c"): PaperCell(0.90, 922.6),
    ("highway", "gt-ca2c"): PaperCell(0.90, 926.7),
    ("highway-hard", "gt-ca2c-noss"): PaperCell(0.00, 108.6),
    ("highway-hard", "fc-ca2c"): PaperCell(0.70, 706.4),
    ("highway-hard", "gt-ca2c"): PaperCell(0.78, 724.3),
    ("intersection-nocomm", "gt-ca2c-noss"): PaperCell(0.20, 432.3),
    ("intersection-nocomm", "fc-ca2c"): PaperCell(0.44, 473.7),
    ("intersection-nocomm", "gt-ca2c"): PaperCell(0.44, 513.9),
    ("highway-hard-nocomm", "gt-ca2c-noss"): PaperCell(0.00, 110.8),
    ("highway-hard-nocomm", "fc-ca2c"): PaperCell(0.46, 567.5),
    ("highway-hard-nocomm", "gt-ca2c"): PaperCell(0.48, 565.6),
}
"""The paper's Table II (testing), by (test row, method). Its rows without communication ran
the paper's own shield; this project's harness tests them with both shield presets, so each
maps to two rows here (`PAPER_ROW_MATCHES`)."""

PAPER_ROW_MATCHES: dict[str, tuple[str, ...]] = {
    "intersection": ("intersection",),
    "highway": ("highway",),
    "highway-hard": ("highway-hard",),
    "intersection-nocomm": ("intersection-nocomm-paper", "intersection-nocomm"),
    "highway-hard-nocomm": ("highway-hard-nocomm-paper", "highway-hard-nocomm"),
}
"""The harness's test rows (`reproduce.TEST_ROWS`) that each paper row compares with: the
same shield as the paper's first, this project's after it."""

"""The paper's published Tables I and II, and the pairing of a harness run's cells with them.

The numbers are transcribed from Tables I and II of the paper this project implements,
"Spatial-Temporal-Aware Safe Multi-Agent Reinforcement Learning of Connected Autonomous
Vehicles in Challenging Scenarios" (Zhang, Han, Wang and Miao; docs/design.md). Each entry is
(collision-free rate, mean episode return) as printed there. Returns come from CARLA with the
paper's own reward and horizon, so only the rates and the ordering of methods compare with
this simulator's numbers (docs/results.md).
"""

from __future__ import annotations

from typing import Any, NamedTuple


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


def _here(cell: dict[str, Any]) -> dict[str, Any]:
    return {
        "collision_free_rate": cell["collision_free_rate"],
        "collision_free_lo": cell["collision_free_lo"],
        "collision_free_hi": cell["collision_free_hi"],
        "mean_return": cell["mean_return"],
        "return_lo": cell["return_lo"],
        "return_hi": cell["return_hi"],
        "episodes": cell["episodes"],
        "seeds": cell["seeds"],
    }


def comparison(table1: list[dict[str, Any]], table2: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every published cell whose method this run trained, next to this run's cell(s).

    Table I pairs by (scenario, method); Table II by the rows of `PAPER_ROW_MATCHES`, one
    line per matching row this run has (a method without a shield has no paper-preset row).
    """
    out: list[dict[str, Any]] = []
    t1 = {(c["scenario"], c["method"]): c for c in table1}
    for (scenario, method), paper in PAPER_TABLE1.items():
        if (scenario, method) in t1:
            out.append(
                {
                    "table": "I",
                    "paper_row": scenario,
                    "row": scenario,
                    "policy": method,
                    "paper": paper._asdict(),
                    **_here(t1[(scenario, method)]),
                }
            )
    t2 = {(c["row"], c["policy"]): c for c in table2}
    for (paper_row, method), paper in PAPER_TABLE2.items():
        for row in PAPER_ROW_MATCHES[paper_row]:
            if (row, method) in t2:
                cell = t2[(row, method)]
                out.append(
                    {
                        "table": "II",
                        "paper_row": paper_row,
                        "row": row,
                        "policy": method,
                        "shield_preset": cell["shield_preset"],
                        "shield": cell["shield"],
                        "paper": paper._asdict(),
                        **_here(cell),
                    }
                )
    return out

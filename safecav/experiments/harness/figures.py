"""Figures of the harness (PNG): the paper's Fig. 4a return scatter, Fig. 4b collision-free
bars and Fig. 3's learning curves with seed bands (the scenario snapshots of Figs. 1 and 3 are
in harness/snapshots.py).

Figures use matplotlib's object API on their own Agg canvas (never pyplot's global state,
safecav/viz/plots.py) and are written atomically; each carries its title, axis labels with
units and a legend, so that it reads without the text.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from safecav.algo.runs import METRICS_FILE
from safecav.experiments.harness.protocol import TRAIN_SCENARIOS
from safecav.viz.plots import COLOR_COLLISION, COLOR_FREE, METHOD_COLORS, new_figure, save_figure


def return_scatter(graph, results, path: Path, row: str = "intersection") -> str:
    """Fig. 4a: every test episode's return on `row`, per policy, collision-free vs collision."""
    policies: list[str] = []
    for j in graph:
        if j.kind == "eval" and j.spec["row"] == row and j.spec["policy"] not in policies:
            policies.append(j.spec["policy"])
    fig = new_figure(max(6.0, 1.2 + 1.1 * len(policies)), 4.2)
    ax = fig.add_subplot()
    rng = np.random.default_rng(0)  # jitter only, for legibility
    shown = {False: False, True: False}
    for x, policy in enumerate(policies):
        for j in graph:
            if j.kind != "eval" or j.spec["row"] != row or j.spec["policy"] != policy:
                continue
            res = results[j.id]
            ret = np.asarray(res["returns"])
            hit = np.asarray(res["collided"], dtype=bool)
            jitter = x + rng.uniform(-0.3, 0.3, ret.size)
            for collided, color, marker in ((False, COLOR_FREE, "o"), (True, COLOR_COLLISION, "x")):
                m = hit == collided
                label = None
                if m.any() and not shown[collided]:
                    label = "collision" if collided else "collision-free"
                    shown[collided] = True
                ax.scatter(jitter[m], ret[m], s=9, c=color, marker=marker, alpha=0.6, label=label)
    ax.set_xticks(range(len(policies)), policies, rotation=20)
    ax.set_ylabel("episode return [team speed m/s, summed over steps]")
    ax.set_title(f"{row}: return of every test episode", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def normal_bars(table2: list[dict[str, Any]], path: Path) -> str:
    """Fig. 4b: collision-free rate with its 95% Wilson interval on the -normal scenarios."""
    rows = ["intersection-normal", "highway-normal"]
    policies = list(dict.fromkeys(c["policy"] for c in table2 if c["row"] in rows))
    fig = new_figure(7.0, 3.8)
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(policies))
    labelled: set[str] = set()
    for i, policy in enumerate(policies):
        for x, row in enumerate(rows):
            cell = next((c for c in table2 if c["row"] == row and c["policy"] == policy), None)
            if cell is None:
                continue
            rate = cell["collision_free_rate"]
            # Clamped at 0: the Wilson bound of a rate of 1 can round to just below 1.
            err = [
                [max(0.0, rate - cell["collision_free_lo"])],
                [max(0.0, cell["collision_free_hi"] - rate)],
            ]
            where = x + (i - (len(policies) - 1) / 2) * width
            ax.bar(
                where,
                rate,
                width,
                yerr=err,
                capsize=3,
                color=METHOD_COLORS.get(policy, "#333333"),
                label=None if policy in labelled else policy,
            )
            labelled.add(policy)
            ax.text(where, 0.02, f"{rate:.2f}", ha="center", va="bottom", fontsize=7, color="white")
    ax.set_xticks(range(len(rows)), rows)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("collision-free rate (95% Wilson interval)")
    ax.set_title("Scenarios without a hazard vehicle: collision-free test episodes", fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), fontsize=8, ncol=len(policies))
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def _curve(run: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    with (run / METRICS_FILE).open(newline="", encoding="utf-8") as f:
        rows = [r for r in csv.DictReader(f) if r[key]]
    return np.array([float(r["step"]) for r in rows]), np.array([float(r[key]) for r in rows])


def learning_curves(cfg, graph, root: Path, path: Path) -> str:
    """Fig. 3's curves: training return and collision-free rate per cycle, mean over seeds
    with the band from the lowest to the highest seed (smoothed over 5 cycles)."""
    keys = (
        ("charts/return", "training return per episode"),
        ("charts/collision_free_rate", "collision-free rate of training episodes"),
    )
    fig = new_figure(11.0, 7.0)
    axes = fig.subplots(2, len(TRAIN_SCENARIOS), squeeze=False)
    fig.subplots_adjust(hspace=0.3)
    for col, scenario in enumerate(TRAIN_SCENARIOS):
        for row, (key, label) in enumerate(keys):
            ax = axes[row][col]
            for method in cfg.methods:
                runs = [
                    root / j.folder
                    for j in graph
                    if j.kind == "train"
                    and j.spec["config"]["method"] == method
                    and j.spec["config"]["scenario"] == scenario
                ]
                curves = [_curve(r, key) for r in runs]
                n = min(len(c[1]) for c in curves)
                if n == 0:
                    continue
                steps = curves[0][0][:n]
                ys = np.stack([_smooth(c[1][:n]) for c in curves])
                color = METHOD_COLORS.get(method)
                ax.plot(steps, ys.mean(0), color=color, label=f"{method} (seeds: {len(runs)})")
                if len(runs) > 1:
                    ax.fill_between(steps, ys.min(0), ys.max(0), color=color, alpha=0.2)
            ax.set_title(f"{scenario}: {label}", fontsize=10)
            if row == len(keys) - 1:
                ax.set_xlabel("environment transitions")
            ax.grid(alpha=0.3)
            if key == "charts/collision_free_rate":
                ax.set_ylim(-0.02, 1.02)
            if row == 0 and col == 0:
                ax.legend(fontsize=8)
    fig.suptitle("Learning curves: mean over training seeds, band = min-max over seeds")
    return save_figure(fig, path)


def _smooth(y: np.ndarray, k: int = 5) -> np.ndarray:
    if y.size < k:
        return y
    kernel = np.ones(k) / k
    padded = np.concatenate([np.full(k - 1, y[0]), y])
    return np.convolve(padded, kernel, mode="valid")


def make_figures(cfg, graph, results, root: Path, table2) -> dict[str, str]:
    """Every harness figure into root/figures; returns name -> path."""
    out = root / "figures"
    figs = {"learning_curves": learning_curves(cfg, graph, root, out / "learning_curves.png")}
    if any(c["row"] == "intersection" for c in table2):
        figs["return_scatter_intersection"] = return_scatter(
            graph, results, out / "return_scatter_intersection.png"
        )
    figs["collision_free_normal"] = normal_bars(table2, out / "collision_free_normal.png")
    return {k: str(Path(v).relative_to(root)) for k, v in figs.items()}


__all__ = ["make_figures"]

"""Figures of the harness (PNG): the paper's Fig. 4a return scatter, Fig. 4b collision-free
bars, Fig. 3's learning curves with seed bands, and scenario snapshots (Figs. 1 and 3) drawn
by `safecav.viz.scene`.

Figures use matplotlib's object API on their own Agg canvas (never pyplot's global state) and
are written atomically; each carries its title, axis labels with units and a legend, so that
it reads without the text.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from safecav.experiments.train import METRICS_FILE

COLOR_FREE, COLOR_COLLISION = "#2ca02c", "#d62728"
METHOD_COLORS = {
    "gt-ca2c": "#1f77b4",
    "fc-ca2c": "#ff7f0e",
    "gt-ca2c-noss": "#9467bd",
    "idm-mobil": "#7f7f7f",
    "random": "#bcbd22",
    "keep-lane": "#17becf",
}


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=120, facecolor="white")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> str:
    from safecav.viz.scene import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", bbox_inches="tight"))
    return str(path)


def return_scatter(graph, results, path: Path, row: str = "intersection") -> str:
    """Fig. 4a: every test episode's return on `row`, per policy, collision-free vs collision."""
    policies: list[str] = []
    for j in graph:
        if j.kind == "eval" and j.spec["row"] == row and j.spec["policy"] not in policies:
            policies.append(j.spec["policy"])
    fig = _figure(max(6.0, 1.2 + 1.1 * len(policies)), 4.2)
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
    return _save(fig, path)


def normal_bars(table2: list[dict[str, Any]], path: Path) -> str:
    """Fig. 4b: collision-free rate with its 95% Wilson interval on the -normal scenarios."""
    rows = ["intersection-normal", "highway-normal"]
    policies = list(dict.fromkeys(c["policy"] for c in table2 if c["row"] in rows))
    fig = _figure(7.0, 3.8)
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
    return _save(fig, path)


def _curve(run: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    with (run / METRICS_FILE).open(newline="", encoding="utf-8") as f:
        rows = [r for r in csv.DictReader(f) if r[key]]
    return np.array([float(r["step"]) for r in rows]), np.array([float(r[key]) for r in rows])


def learning_curves(cfg, graph, root: Path, path: Path) -> str:
    """Fig. 3's curves: training return and collision-free rate per cycle, mean over seeds
    with the band from the lowest to the highest seed (smoothed over 5 cycles)."""
    from safecav.experiments.reproduce import TRAIN_SCENARIOS

    keys = (
        ("charts/return", "training return per episode"),
        ("charts/collision_free_rate", "collision-free rate of training episodes"),
    )
    fig = _figure(11.0, 7.0)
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
    return _save(fig, path)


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


# --- scenario snapshots -----------------------------------------------------------------------
def _find_episode(env, policy, want_collision: bool, max_steps: int):
    """(terminal state of the first episode that ends with / without a CAV collision, time)
    or None within `max_steps` steps of all lanes."""
    obs, info = env.reset()
    for _ in range(max_steps):
        obs, _, _, _, _, info = env.step(policy(obs, info))
        if "final_index" not in info:
            continue
        collided = info["episode"]["collided"].bool().cpu()
        hits = (collided == want_collision).nonzero().flatten()
        if hits.numel():
            row = hits[:1].to(info["final_index"].device)
            return info["final_state"].select(row)
    return None


def scenario_snapshots(spec: dict[str, Any], root: Path, folder: Path) -> dict[str, Any]:
    """Initial scene; end of a collision-free episode of the learned policy (with its shield);
    end of a colliding episode of the unshielded one. Returns name -> file (None: not found)."""
    import torch

    import safecav
    from safecav.experiments.train import read_config, trained_policy
    from safecav.viz.scene import save_png, save_state_png

    scenario, seed, n = spec["scenario"], spec["seed"], spec["num_envs"]
    files: dict[str, Any] = {}
    env = safecav.make(scenario, num_envs=1, seed=seed, shield="mask", **spec["env"])
    env.reset()
    title = f"{scenario}: initial scene (test seed {seed})"
    files["initial"] = str(save_png(env, folder / "initial.png", title=title).relative_to(root))
    cases = [("success", spec["learned"], False)]
    if spec["unshielded"]:
        cases.append(("failure", spec["unshielded"], True))
    for name, run, collide in cases:
        cfg = read_config(root / run)
        env = safecav.make(
            scenario, num_envs=n, seed=seed, comm=cfg.comm, shield=cfg.shield, **spec["env"]
        )
        policy = trained_policy(root / run, env, seed=seed)
        with torch.no_grad():
            state = _find_episode(env, policy, collide, 2 * env.config.horizon_steps)
        if state is None:
            files[name] = None
            continue
        outcome = "CAV collision" if collide else "collision-free end"
        shield = "no shield" if cfg.shield == "off" else f"{cfg.shield} shield"
        t = float(state.time[0])
        title = f"{scenario}: {cfg.method} ({shield}), {outcome} at t = {t:.1f} s"
        path = save_state_png(env, state, folder / f"{name}.png", title=title)
        files[name] = str(path.relative_to(root))
    return files


__all__ = ["make_figures", "scenario_snapshots"]

"""`safecav compare RUN [RUN ...]`: training runs side by side, seeds of one experiment pooled.

Runs whose configs differ only by `seed` (and the settings in `NOT_EXPERIMENT`, which do not
change what is learned) form one group. For every group the command prints a Markdown table:
the runs and their seeds, the environment steps reached, and the mean of return,
collision-free rate, cost return and lambda over the last `TAIL` of each run's cycles, as the
mean across the group's runs with a 95% Student t interval across seeds. With `--out` it also
draws the learning curves of `--metric`: per group the mean across seeds of a trailing moving
average, with the 95% interval across seeds as a band.
"""

from __future__ import annotations

import io
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from safecav.algo.config import method_config
from safecav.algo.runs import METRIC_KEYS, METRICS_FILE, Run, read_run
from safecav.config import ConfigError
from safecav.experiments.stats import mean_interval, mean_text, rate_text
from safecav.files import atomic_write_bytes
from safecav.viz.plots import METHOD_COLORS, new_figure

"""The header of metrics.csv as `train.train` writes it."""

TABLE_METRICS = (
    "charts/return",
    "charts/collision_free_rate",
    "charts/cost_return",
    "charts/lambda",
)
"""Metrics of the table, in its column order."""

TAIL = 0.1
"""Share of each run's last cycles the table averages (at least one cycle)."""

SMOOTH_CYCLES = 5
"""Cycles of the trailing moving average of the learning curves."""

NOT_EXPERIMENT = ("seed", "threads", "device", "checkpoint_every", "checkpoint_minutes")
"""TrainConfig fields that do not make two runs different experiments: the seed is what a
group pools over; torch threads, the device and how often checkpoints are written change how
fast a run goes, not what it learns. (A name TrainConfig lacks filters nothing.)"""

DEFAULT_METRIC = "charts/return"


@dataclass
class Group:
    key: str
    runs: list[Run]
    label: str = ""


# --- groups -----------------------------------------------------------------------------------
def _experiment(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in NOT_EXPERIMENT}


def _flat(config: dict[str, Any]) -> dict[str, Any]:
    """The config with its dict fields (env, model) spread into "env.KEY" entries, so that a
    label can name the one override in which two groups differ."""
    out: dict[str, Any] = {}
    for k, v in config.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": vv for kk, vv in v.items()})
        else:
            out[k] = v
    return out


def _describe(name: str, value: Any) -> str:
    if isinstance(value, bool):
        return name if value else f"no {name}"
    return f"{name}={value if isinstance(value, str) else json.dumps(value)}"


def _deviations(config: dict[str, Any]) -> dict[str, Any]:
    """The fields (env / model keys spread) in which `config` departs from its method's
    preset: what a label needs to say beyond the method name."""
    preset = _flat(
        _experiment(asdict(method_config(config["method"], scenario=config["scenario"])))
    )
    flat = _flat(_experiment(config))
    return {k: v for k, v in flat.items() if k not in preset or preset[k] != v}


def group_runs(runs: list[Run]) -> list[Group]:
    """Runs grouped by their config without `NOT_EXPERIMENT`, in the order given, each group's
    runs by seed. A label is "scenario / method", then each setting that departs from the
    method's preset in a way the groups do not share ("no comm", "env.KEY=VALUE"), then the
    seed count; settings all groups share (e.g. a shorter total_steps) are left out."""
    seen: dict[Path, Path] = {}
    for run in runs:
        real = run.folder.resolve()
        if real in seen:
            raise ConfigError(f"{run.folder} is given twice (as {seen[real]} too)")
        seen[real] = run.folder
    groups: dict[str, Group] = {}
    for run in runs:
        key = json.dumps(_experiment(run.config), sort_keys=True)
        groups.setdefault(key, Group(key, [])).runs.append(run)
    for g in groups.values():
        g.runs.sort(key=lambda r: r.config["seed"])
        for a, b in zip(g.runs, g.runs[1:], strict=False):
            if a.config["seed"] == b.config["seed"]:
                # Two copies of one experiment and seed would count as two seeds and narrow
                # the interval without any new evidence.
                raise ConfigError(
                    f"{a.folder} and {b.folder} are the same experiment with the same seed "
                    f"{a.config['seed']}; give one of them"
                )
    devs = [_deviations(g.runs[0].config) for g in groups.values()]
    names = list(dict.fromkeys(k for d in devs for k in d if k not in ("scenario", "method")))
    # A setting that every group departs from the preset in the same way tells none apart.
    shown = [k for k in names if len({json.dumps(d.get(k), sort_keys=True) for d in devs}) > 1]
    for g, dev in zip(groups.values(), devs, strict=True):
        cfg = g.runs[0].config
        extra = "".join(f", {_describe(k, dev[k])}" for k in shown if k in dev)
        n = len(g.runs)
        g.label = f"{cfg['scenario']} / {cfg['method']}{extra} ({n} seed{'s' if n > 1 else ''})"
    return list(groups.values())


# --- the table --------------------------------------------------------------------------------
def tail_cycles(n: int) -> int:
    """Cycles in the last `TAIL` of `n` cycles, at least one (as tables.training_tail)."""
    return max(1, math.ceil(TAIL * n))


def _run_tail_mean(run: Run, metric: str) -> float | None:
    """Mean of the non-empty cells of `metric` over the run's last cycles; None without any."""
    k = tail_cycles(len(run.steps))
    vals, has = run.values[metric][-k:], run.present[metric][-k:]
    return float(vals[has].mean()) if has.any() else None


def _across_seeds(per_seed: list[float | None], metric: str) -> dict[str, Any]:
    have = [v for v in per_seed if v is not None]
    cell: dict[str, Any] = {
        "mean": None,
        "lo": None,
        "hi": None,
        "seeds": len(have),
        "per_seed": per_seed,
    }
    if not have:
        return cell
    mean, lo, hi = mean_interval(torch.tensor(have, dtype=torch.float64))
    cell["mean"] = mean
    if len(have) >= 2:
        if metric == "charts/collision_free_rate":
            # The t interval of a few seeds' rates can reach past 0 or 1, where no rate lies.
            lo, hi = max(0.0, lo), min(1.0, hi)
        cell["lo"], cell["hi"] = lo, hi
    return cell


def summarize(groups: list[Group]) -> list[dict[str, Any]]:
    """One JSON-ready dict per group (see `compare_main` for its fields)."""
    out = []
    for g in groups:
        cfg = g.runs[0].config
        reached = [int(r.steps[-1]) for r in g.runs]
        out.append(
            {
                "label": g.label,
                "scenario": cfg["scenario"],
                "method": cfg["method"],
                "config": _experiment(cfg),
                "runs": [str(r.folder) for r in g.runs],
                "seeds": [r.config["seed"] for r in g.runs],
                "steps": reached,
                "steps_reached": min(reached),
                "cycles": [len(r.steps) for r in g.runs],
                "tail_cycles": [tail_cycles(len(r.steps)) for r in g.runs],
                "metrics": {
                    m: _across_seeds([_run_tail_mean(r, m) for r in g.runs], m)
                    for m in TABLE_METRICS
                },
            }
        )
    return out


def _general_text(mean: float, interval: tuple[float, float]) -> str:
    lo, hi = interval
    return f"{mean:.3g} ({lo:.3g}-{hi:.3g})"


_CELL_TEXT = {
    "charts/return": (mean_text, "{:.0f}"),
    "charts/collision_free_rate": (rate_text, "{:.3f}"),
    "charts/cost_return": (_general_text, "{:.3g}"),
    "charts/lambda": (_general_text, "{:.3g}"),
}


def _cell_text(metric: str, cell: dict[str, Any], runs: int) -> str:
    if cell["mean"] is None:
        return "no value"
    with_interval, alone = _CELL_TEXT[metric]
    text = (
        with_interval(cell["mean"], (cell["lo"], cell["hi"]))
        if cell["lo"] is not None
        else alone.format(cell["mean"])
    )
    if cell["seeds"] < runs:
        text += f" [{cell['seeds']} of {runs} seeds]"
    return text


def table_markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| runs | seeds | environment steps | return (95% CI) | collision-free rate (95% CI) "
        "| cost return (95% CI) | lambda (95% CI) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for c in rows:
        n = len(c["seeds"])
        seeds = f"{n} ({', '.join(map(str, c['seeds']))})"
        if n == 1:
            seeds += ", no interval"
        lo, hi = min(c["steps"]), max(c["steps"])
        steps = str(lo) if lo == hi else f"{lo}-{hi}"
        cells = " | ".join(_cell_text(m, c["metrics"][m], n) for m in TABLE_METRICS)
        lines.append(f"| {c['label']} | {seeds} | {steps} | {cells} |")
    return "\n".join(lines) + "\n"


# --- the learning curves ----------------------------------------------------------------------
def _trailing_mean(values: np.ndarray, present: np.ndarray, k: int) -> np.ndarray:
    """Mean of the non-empty cells among the last `k` cycles at every cycle, NaN where all
    `k` are empty: empty cells are skipped, not averaged in as 0."""
    v = np.where(present, values, 0.0)
    sums = np.convolve(v, np.ones(k))[: v.size]
    counts = np.convolve(present.astype(float), np.ones(k))[: v.size]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def group_curve(g: Group, metric: str) -> dict[str, np.ndarray]:
    """Steps, mean across seeds, interval bounds (NaN where fewer than 2 seeds have a value)
    and seed count of `metric` for group `g`, over the cycles all its runs have reached.
    Cycles where no run has a value are left out, so the line joins its neighbours."""
    n = min(len(r.steps) for r in g.runs)
    steps = g.runs[0].steps[:n]
    for r in g.runs[1:]:
        if not np.array_equal(r.steps[:n], steps):
            at = int(np.nonzero(r.steps[:n] != steps)[0][0])
            raise ConfigError(
                f"{r.folder / METRICS_FILE} reaches step {int(r.steps[at])} at its cycle row "
                f"{at + 1}, {g.runs[0].folder / METRICS_FILE} step {int(steps[at])}: runs of one "
                f"config should share their steps"
            )
    ys = np.stack(
        [_trailing_mean(r.values[metric][:n], r.present[metric][:n], SMOOTH_CYCLES) for r in g.runs]
    )
    have = ~np.isnan(ys)
    keep = have.any(0)
    mean = np.full(n, np.nan)
    lo = np.full(n, np.nan)
    hi = np.full(n, np.nan)
    for i in np.nonzero(keep)[0]:
        m, a, b = mean_interval(torch.from_numpy(ys[have[:, i], i]))
        mean[i] = m
        if have[:, i].sum() >= 2:
            lo[i], hi[i] = a, b
    if metric == "charts/collision_free_rate":
        lo, hi = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)  # as in the table
    return {
        "steps": steps[keep],
        "mean": mean[keep],
        "lo": lo[keep],
        "hi": hi[keep],
        "seeds": have.sum(0)[keep],
    }


def plot_curves(groups: list[Group], metric: str) -> bytes:
    """The learning curves of `metric` as PNG bytes."""
    fig = new_figure(8.0, 4.8)
    ax = fig.add_subplot()
    methods = [g.runs[0].config["method"] for g in groups]
    # The project's method colours only while they tell the groups apart.
    by_method = len(set(methods)) == len(methods) and all(m in METHOD_COLORS for m in methods)
    band_labelled = False
    for i, g in enumerate(groups):
        c = group_curve(g, metric)
        color = METHOD_COLORS[methods[i]] if by_method else f"C{i % 10}"
        ax.plot(c["steps"], c["mean"], color=color, label=g.label)
        band = ~np.isnan(c["lo"])
        if band.any():
            label = None if band_labelled else "95% interval across seeds"
            band_labelled = True
            ax.fill_between(
                c["steps"],
                c["lo"],
                c["hi"],
                where=band,
                color=color,
                alpha=0.2,
                linewidth=0,
                label=label,
            )
    ax.set_xlabel("environment transitions (metrics.csv step)")
    ax.set_ylabel(f"{metric}, trailing mean over {SMOOTH_CYCLES} cycles")
    if metric == "charts/collision_free_rate":
        ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Learning curves: {metric}, mean over training seeds", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def write_png(path: Path, data: bytes, overwrite: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        atomic_write_bytes(path, data, overwrite=overwrite)
    except FileExistsError:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it") from None
    os.chmod(path, 0o644)  # mkstemp creates 0600; a figure is meant to be shared


# --- the command ------------------------------------------------------------------------------
def add_compare_parser(sub) -> None:
    """`safecav compare` options (the CLI's subparsers `sub`)."""
    cp = sub.add_parser(
        "compare",
        help="table and learning curves of training runs, seeds of one config pooled",
    )
    cp.add_argument("runs", nargs="+", metavar="RUN", help="run folders of `safecav train`")
    cp.add_argument("--out", default=None, help="FILE.png: also draw the learning curves")
    cp.add_argument(
        "--metric",
        default=None,
        help=f"metrics.csv column of the curves (default {DEFAULT_METRIC}; needs --out)",
    )
    cp.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    cp.add_argument("--json", action="store_true", help="print one JSON object")


def _check_options(args) -> str:
    metric = DEFAULT_METRIC if args.metric is None else args.metric
    if metric not in METRIC_KEYS:
        raise ConfigError(
            f"--metric must be one of the metrics.csv columns {', '.join(METRIC_KEYS)}; "
            f"got {metric!r}"
        )
    if args.out is None:
        for option, given in (
            ("--metric", args.metric is not None),
            ("--overwrite", args.overwrite),
        ):
            if given:
                raise ConfigError(f"{option} needs --out FILE.png (it is about the plot)")
    elif not args.out.lower().endswith(".png"):
        raise ConfigError(f"--out must end in .png, got {args.out!r}")
    elif Path(args.out).exists() and not args.overwrite:
        # Checked before the runs are read, so a refusal costs nothing; the write itself
        # refuses too (a file may appear meanwhile).
        raise FileExistsError(f"{args.out} exists; pass --overwrite to replace it")
    return metric


def _json_ready(value: Any) -> Any:
    """NaN and infinities as null: they are not JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_ready(v) for v in value]
    return value


def compare_main(args) -> int:
    """Run `safecav compare`: print the table (or with --json one object with "tail",
    "groups" and "figure"; every group has label, scenario, method, config, runs, seeds,
    steps (reached per run), steps_reached (their minimum), cycles, tail_cycles and metrics:
    per table metric mean, lo, hi (null for fewer than 2 seeds), seeds and per_seed), and
    draw the learning curves into --out."""
    metric = _check_options(args)
    runs = [read_run(folder) for folder in args.runs]
    groups = group_runs(runs)
    rows = summarize(groups)
    figure = None
    if args.out is not None:
        write_png(Path(args.out), plot_curves(groups, metric), args.overwrite)
        figure = args.out
    notes = [
        f"{r.folder / METRICS_FILE}: its last line is unfinished (the run is writing it); left out"
        for r in runs
        if r.unfinished_row
    ]
    if args.json:
        report = {
            "tail": {"share": TAIL, "at_least_cycles": 1},
            "groups": rows,
            "figure": figure,
            "smoothing_cycles": SMOOTH_CYCLES if figure else None,
            "metric": metric if figure else None,
            "notes": notes,
        }
        print(json.dumps(_json_ready(report), allow_nan=False))
        return 0
    print(
        f"Last {TAIL:.0%} of each run's cycles (at least one): mean over the cycles with a "
        "value, then the mean across seeds with its 95% Student t interval across seeds"
    )
    print()
    print(table_markdown(rows), end="")
    for note in notes:
        print(f"note: {note}")
    if figure:
        print(f"wrote {figure} ({metric}, trailing mean over {SMOOTH_CYCLES} cycles)")
    return 0


__all__ = ["add_compare_parser", "compare_main", "group_runs", "read_run", "summarize"]

"""Tables I and II of the harness (Markdown and CSV), results.json and the paper-preset budget.

Every cell pools the training seeds: the collision-free rate is the share of collision-free
episodes over all seeds' episodes with its 95% Wilson interval, the mean return has its
Student t interval over the same episodes; the spread across seeds is given next to it (the
per-seed rates and mean returns, and their range).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import torch

from safecav.algo.runs import METRICS_FILE
from safecav.experiments.harness.figures import make_figures
from safecav.experiments.harness.paper import PAPER_ROW_MATCHES, PAPER_TABLE1, PAPER_TABLE2
from safecav.experiments.harness.protocol import (
    TEST_ROWS,
    build_jobs,
    harness_dict,
    preset_config,
    table_policies,
)
from safecav.experiments.stats import (
    gap_share,
    mean_interval,
    mean_text,
    rate_text,
    wilson_interval,
)
from safecav.files import atomic_write_bytes

CELL_COLUMNS = (
    "seeds",
    "episodes",
    "collision_free_rate",
    "collision_free_lo",
    "collision_free_hi",
    "mean_return",
    "return_lo",
    "return_hi",
    "seed_collision_free",
    "seed_return",
)
"""Columns of every cell (see `_cell`), after the columns that name it."""
TABLE1_COLUMNS = ("scenario", "method", *CELL_COLUMNS)
TABLE2_COLUMNS = ("row", "scenario", "comm", "shield_preset", "policy", "shield", *CELL_COLUMNS)


def _cell(free: int, n: int, returns: list[float], per_seed: list[tuple[float, float]]):
    lo, hi = wilson_interval(free, n)
    mean, rlo, rhi = mean_interval(torch.tensor(returns, dtype=torch.float64))
    return {
        "seeds": len(per_seed),
        "episodes": n,
        "collision_free_rate": free / n if n else math.nan,
        "collision_free_lo": lo,
        "collision_free_hi": hi,
        "mean_return": mean,
        "return_lo": rlo,
        "return_hi": rhi,
        "seed_collision_free": [round(r, 4) for r, _ in per_seed],
        "seed_return": [round(m, 1) for _, m in per_seed],
    }


def training_tail(run: Path, tail: float) -> tuple[int, int, list[float], list[float]]:
    """(collision-free episodes, episodes, per-cycle returns, episode weights) of the last
    `tail` of the cycles in run/metrics.csv (cycles that finished no episode are skipped)."""
    with (run / METRICS_FILE).open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    keep = rows[len(rows) - max(1, math.ceil(tail * len(rows))) :]
    free = n = 0
    returns, weights = [], []
    for r in keep:
        if not r["charts/episodes"]:
            continue
        e = round(float(r["charts/episodes"]))
        free += round(float(r["charts/collision_free_rate"]) * e)
        n += e
        returns.append(float(r["charts/return"]))
        weights.append(float(e))
    return free, n, returns, weights


def table1(cfg, graph, root: Path) -> list[dict[str, Any]]:
    """Training results: the last `train_tail` of the cycles of every run, pooled over seeds.
    The return interval is over the per-cycle mean returns of those cycles."""
    out = []
    trains = [j for j in graph if j.kind == "train"]
    keys = sorted({(j.spec["config"]["scenario"], j.spec["config"]["method"]) for j in trains})
    order = {m: i for i, m in enumerate(cfg.methods)}
    for scenario, method in sorted(keys, key=lambda k: (k[0], order[k[1]])):
        free = n = 0
        cycle_returns: list[float] = []
        per_seed = []
        for job in trains:
            c = job.spec["config"]
            if (c["scenario"], c["method"]) != (scenario, method):
                continue
            f, e, rets, weights = training_tail(root / job.folder, cfg.train_tail)
            free, n = free + f, n + e
            cycle_returns += rets
            mean = sum(r * w for r, w in zip(rets, weights, strict=True)) / max(sum(weights), 1)
            per_seed.append((f / e if e else math.nan, mean))
        cell = _cell(free, n, cycle_returns, per_seed)
        out.append({"scenario": scenario, "method": method, **cell})
    return out


def table2(cfg, graph, results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Test results per (row, policy), pooled over training seeds (same test episodes)."""
    evals = [j for j in graph if j.kind == "eval"]
    policies = table_policies(cfg)
    out = []
    for row in TEST_ROWS:
        for policy in policies:
            cells = [
                results[j.id]
                for j in evals
                if j.spec["row"] == row.name and j.spec["policy"] == policy
            ]
            if not cells:
                continue
            free = n = 0
            returns: list[float] = []
            per_seed = []
            for res in cells:
                collided = res["collided"]
                f = sum(1 for c in collided if not c)
                free, n = free + f, n + len(collided)
                returns += res["returns"]
                per_seed.append((f / len(collided), sum(res["returns"]) / len(res["returns"])))
            out.append(
                {
                    "row": row.name,
                    "scenario": row.scenario,
                    "comm": row.comm,
                    "shield_preset": row.shield_preset,
                    "policy": policy,
                    "shield": cells[0]["shield"],
                    **_cell(free, n, returns, per_seed),
                }
            )
    return out


def first_episodes(episodes: int, num_envs: int, lanes: int) -> list[int]:
    """Where episode 0 of lanes 0 .. `lanes`-1 sits in the returns of a cell of `episodes`
    episodes on `num_envs` lanes (run_episodes orders them by lane, then episode; lane i runs
    episodes // num_envs episodes, one more for the first episodes % num_envs lanes)."""
    share, extra = divmod(episodes, num_envs)
    return [i * share + min(i, extra) for i in range(lanes)]


def _paired_returns(cells, results, policy: str, seeds: list[int]) -> list[float] | None:
    """The returns of `policy`'s cells (`cells`: (policy, training seed) -> job) on the
    episodes of the planner's cells of `seeds`, seed after seed; None if a cell is missing."""
    returns: list[float] = []
    for seed in seeds:
        job = cells.get((policy, seed))
        if job is None:
            return None
        n = cells["planner", seed].spec["episodes"]
        at = first_episodes(job.spec["episodes"], job.spec["num_envs"], n)
        returns += [results[job.id]["returns"][i] for i in at]
    return returns


def ceiling(cfg, graph, results: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Every policy of a row with planner cells, on the planner's episodes: its mean return
    there, IDM-MOBIL's and the planner's, and its share of the IDM-MOBIL-to-planner gap. The
    planner's cells hold episode 0 of the first lanes, so the episodes pair one to one across
    cells of the same test seed, and the seeds pool."""
    evals = [j for j in graph if j.kind == "eval"]
    out = []
    for row in TEST_ROWS:
        cells = {
            (j.spec["policy"], j.spec["training_seed"]): j
            for j in evals
            if j.spec["row"] == row.name
        }
        seeds = sorted(s for p, s in cells if p == "planner")
        if not seeds or "idm-mobil" not in cfg.baselines:
            continue
        planner = _paired_returns(cells, results, "planner", seeds)
        idm = _paired_returns(cells, results, "idm-mobil", seeds)
        if idm is None:  # a harness not finished yet (`reproduce.write_partial`)
            continue
        top, base = sum(planner) / len(planner), sum(idm) / len(idm)
        for policy in table_policies(cfg):
            returns = _paired_returns(cells, results, policy, seeds)
            if returns is None:
                continue
            mean = sum(returns) / len(returns)
            out.append(
                {
                    "row": row.name,
                    "policy": policy,
                    "episodes": len(returns),
                    "mean_return": mean,
                    "over_idm_mobil": mean / base - 1.0,
                    "share_of_gap": gap_share(mean, base, top),
                    "idm_mobil_return": base,
                    "planner_return": top,
                }
            )
    return out


def ceiling_markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| test | policy | episodes | mean return on the planner's episodes | vs IDM-MOBIL "
        "| share of the IDM-MOBIL-to-planner gap |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for c in rows:
        share = c["share_of_gap"]
        lines.append(
            f"| {c['row']} | {c['policy']} | {c['episodes']} | {c['mean_return']:.0f} "
            f"| {c['over_idm_mobil']:+.1%} | {'-' if math.isnan(share) else f'{share:.0%}'} |"
        )
    return "\n".join(lines) + "\n"


# --- formatting -------------------------------------------------------------------------------
def _rate(c: dict[str, Any]) -> str:
    return rate_text(c["collision_free_rate"], (c["collision_free_lo"], c["collision_free_hi"]))


def _ret(c: dict[str, Any]) -> str:
    return mean_text(c["mean_return"], (c["return_lo"], c["return_hi"]))


def _seeds(c: dict[str, Any]) -> str:
    rates, rets = c["seed_collision_free"], c["seed_return"]
    if len(rates) < 2:
        return "-"
    return f"{min(rates):.3f}-{max(rates):.3f} / {min(rets):.0f}-{max(rets):.0f}"


def table1_markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| scenario | method | seeds | episodes | collision-free (95% CI) | mean return (95% CI) "
        "| across seeds: collision-free / return |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for c in rows:
        lines.append(
            f"| {c['scenario']} | {c['method']} | {c['seeds']} | {c['episodes']} | {_rate(c)} "
            f"| {_ret(c)} | {_seeds(c)} |"
        )
    return "\n".join(lines) + "\n"


def table2_markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| test | comm | shield preset | policy | shield | episodes | collision-free (95% CI) "
        "| mean return (95% CI) | across seeds: collision-free / return |",
        "| --- | --- | --- | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for c in rows:
        comm = "on" if c["comm"] else "off"
        lines.append(
            f"| {c['scenario']} | {comm} | {c['shield_preset']} | {c['policy']} | {c['shield']} "
            f"| {c['episodes']} | {_rate(c)} | {_ret(c)} | {_seeds(c)} |"
        )
    return "\n".join(lines) + "\n"


def comparison(rows1: list[dict[str, Any]], rows2: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every cell of `paper.PAPER_TABLE1`/`PAPER_TABLE2` whose method this run trained, next to
    this run's cell(s) of Table I (`rows1`) and Table II (`rows2`).

    Table I pairs by (scenario, method); Table II by the rows of `PAPER_ROW_MATCHES`, one
    line per matching row this run has (a method without a shield has no paper-preset row).
    """
    out: list[dict[str, Any]] = []
    t1 = {(c["scenario"], c["method"]): c for c in rows1}
    for (scenario, method), paper in PAPER_TABLE1.items():
        if (scenario, method) in t1:
            out.append(
                {
                    "table": "I",
                    "paper_row": scenario,
                    "row": scenario,
                    "policy": method,
                    "paper": paper._asdict(),
                    **{k: t1[(scenario, method)][k] for k in CELL_COLUMNS},
                }
            )
    t2 = {(c["row"], c["policy"]): c for c in rows2}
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
                        **{k: cell[k] for k in CELL_COLUMNS},
                    }
                )
    return out


def comparison_markdown(rows: list[dict[str, Any]]) -> str:
    """The side-by-side of `comparison` as a Markdown table."""
    lines = [
        "| table | paper's row | method | paper: collision-free; return | here: row "
        "| here: collision-free (95% CI) | here: mean return (95% CI) |",
        "| --- | --- | --- | ---: | --- | ---: | ---: |",
    ]
    for c in rows:
        paper = c["paper"]
        if c["table"] == "I":
            row = c["row"]
        elif c["shield"] == "off":
            row = f"{c['row']} (no shield)"
        else:
            row = f"{c['row']} ({c['shield_preset']} shield)"
        lines.append(
            f"| {c['table']} | {c['paper_row']} | {c['policy']} "
            f"| {paper['collision_free']:.0%}; {paper['mean_return']:.1f} | {row} "
            f"| {_rate(c)} | {_ret(c)} |"
        )
    return "\n".join(lines) + "\n"


def to_csv(rows: list[dict[str, Any]], columns: tuple[str, ...]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(columns)
    for c in rows:
        w.writerow([" ".join(map(str, c[k])) if isinstance(c[k], list) else c[k] for k in columns])
    return buf.getvalue()


# --- the paper preset's budget from measured rates ---------------------------------------------
def _rate_key(job) -> str:
    """What an eval cell's time per episode is pooled by: its row and "learned" for a trained
    run, its row and the driver for a baseline (the planner costs 30-150x IDM-MOBIL)."""
    return f"{job.spec['row']}@{'learned' if job.spec['run'] else job.spec['policy']}"


def measured_rates(graph, results) -> dict[str, Any]:
    """Seconds per training transition by (method, scenario) and per test episode by
    (row, learned or baseline), from the jobs of this folder (as timed on this machine)."""
    train: dict[str, list[float]] = {}
    test: dict[str, list[float]] = {}
    for job in graph:
        res = results[job.id]
        if job.kind == "train" and res.get("cycles_this_call"):
            c = job.spec["config"]
            share = res["cycles_this_call"] / max(res["cycles"], 1)
            train.setdefault(f"{c['method']}@{c['scenario']}", []).append(
                res["seconds"] / (share * res["steps"])
            )
        elif job.kind == "eval":
            test.setdefault(_rate_key(job), []).append(res["seconds"] / job.spec["episodes"])
    mean = {k: sum(v) / len(v) for k, v in train.items()}
    return {
        "train_seconds_per_transition": mean,
        "test_seconds_per_episode": {k: sum(v) / len(v) for k, v in test.items()},
    }


def paper_budget(rates: dict[str, Any]) -> dict[str, Any] | None:
    """Predicted wall time of the paper preset (one job at a time) from `rates`."""
    paper = preset_config("paper")
    train = test = 0.0
    per_t, per_e = rates["train_seconds_per_transition"], rates["test_seconds_per_episode"]
    for job in build_jobs(paper):
        if job.kind == "train":
            c = job.spec["config"]
            key = f"{c['method']}@{c['scenario']}"
            if key not in per_t:
                return None
            train += per_t[key] * c["total_steps"]
        elif job.kind == "eval":
            key = _rate_key(job)
            if key not in per_e:
                return None
            test += per_e[key] * job.spec["episodes"]
    return {
        "train_hours": train / 3600,
        "test_hours": test / 3600,
        "total_hours": (train + test) / 3600,
        "train_steps_per_run": paper.train_steps,
        "training_runs": len([j for j in build_jobs(paper) if j.kind == "train"]),
    }


# --- the report -------------------------------------------------------------------------------
def write_report(cfg, graph, results, root: Path, wall_seconds: float) -> dict[str, Any]:
    """Tables (Markdown, CSV), the side-by-side with the paper's tables, figures and
    results.json into `root`; returns results.json."""
    t1, t2 = table1(cfg, graph, root), table2(cfg, graph, results)
    side_by_side = comparison(t1, t2)
    ceiling_rows = ceiling(cfg, graph, results)
    files = {
        "table1.md": table1_markdown(t1),
        "table1.csv": to_csv(t1, TABLE1_COLUMNS),
        "table2.md": table2_markdown(t2),
        "table2.csv": to_csv(t2, TABLE2_COLUMNS),
        "paper_comparison.md": comparison_markdown(side_by_side),
    }
    if ceiling_rows:
        files["ceiling.md"] = ceiling_markdown(ceiling_rows)
    for name, text in files.items():
        atomic_write_bytes(root / name, text.encode())
    figures = make_figures(cfg, graph, results, root, t2)
    rates = measured_rates(graph, results)
    report = {
        "harness": harness_dict(cfg),
        "test_rows": [r.__dict__ for r in TEST_ROWS],
        "table1": t1,
        "table2": t2,
        "paper_comparison": side_by_side,
        "ceiling": ceiling_rows,
        "figures": figures,
        "snapshots": {j.id: results[j.id].get("files", {}) for j in graph if j.kind == "snapshot"},
        "wall_seconds_this_call": wall_seconds,
        "job_seconds": {j.id: results[j.id]["seconds"] for j in graph},
        "measured_rates": rates,
        "paper_budget_estimate": paper_budget(rates),
        "jobs": {j.id: {"kind": j.kind, "folder": j.folder, "spec": j.spec} for j in graph},
    }
    atomic_write_bytes(root / "results.json", json.dumps(report, indent=1).encode())
    return report

"""The price of safety: what the shield costs each driver, per scenario and communication.

Per scenario x communication (on / off) x driver (IDM-MOBIL, random, aggressive) x mode, on
held-out episodes:

- `shield`: the shield as `safecav evaluate` runs it (mask mode, preset safecav, defaults);
- `shield-50m`: the same with the 50 m sensing of earlier versions (`sensor_range=50`);
- `paper`: the paper's shield preset (`shield_preset="paper"`);
- `perfect`: no shield, and every agent knows every vehicle exactly (`perfect_sensing=True`):
  what the driver does when nothing limits it, collisions included.

Each cell reports the collision-free rate and the mean return (95% intervals), the share of
agent-steps a CAV stands (< 0.5 m/s; CAV 0 apart), the emergency share, and the safe-set exits
per 1000 agent-steps: steps, onsets (an exit that did not continue one of the step before),
the avoidable ones (some control of the ego would have kept the broken row) and the exits by
row kind.

Run: python -m benchmarks.studies.price_of_safety [--episodes 300] [--label after]
     [--workers N] [--out DIR]; then the table and plot of docs/price_of_safety.md and the
     section "price_of_safety" of docs/benchmarks/price-of-safety.md are written from every
     cell of --jsonl.

Every cell is a "call" job of the harness's job engine (safecav/experiments/harness/jobs.py;
the function `cell`) in --out (default runs/price_of_safety), run by --workers processes: its
result.json is written last and atomically, and a later call reuses it, so a run can be cut
and continued. --jsonl (default benchmarks/results/price_of_safety.jsonl, the repository's
record, keyed by label, scenario, comm, driver and mode) holds the cells measured before, which
are not run again, and receives every new one (appended). The label `before` holds the figures
of the version before the shield's liveness work (commit d409abf), measured by this script on
that commit.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import torch

import safecav
from benchmarks.common import (
    FIGURES,
    RESULTS,
    ROOT,
    call_job,
    page,
    read_jsonl,
    record_results,
    run_cells,
    save_figure,
    write_section,
)
from safecav.experiments.harness.jobs import Job
from safecav.experiments.stats import mean_interval, wilson_interval
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE
from safecav.sim.features import EGO

JSONL = RESULTS / "price_of_safety.jsonl"
PAGE = ROOT / "docs" / "price_of_safety.md"
"""The summary page: one table and one plot."""
FIGURE = FIGURES / "price_of_safety.png"

DRIVERS = ("idm-mobil", "random", "aggressive")
MODES = {
    "shield": {"shield": "mask"},
    "shield-50m": {"shield": "mask", "sensor_range": 50.0},
    "paper": {"shield": "mask", "shield_preset": "paper"},
    "perfect": {"shield": "off", "perfect_sensing": True},
}
"""Keyword arguments of `safecav.make` per mode (see the module doc)."""
MEASURED_BY = (
    "`python -m benchmarks.studies.price_of_safety --label after` (and `... --label before --modes "
    "shield paper` on commit d409abf)"
)
"""How the cells of the reports were measured (the reports are written from the file)."""
STANDING_SPEED = 0.5
"""A CAV below this speed stands [m/s]."""


def run_cell(env, policy, episodes: int) -> dict:
    """`episodes` episodes over the env's lanes (each lane's quota fixed before running, as in
    `safecav.experiments.evaluate.run_episodes`), with the per-step counts the episode metrics
    do not carry: standing agent-steps and exit onsets."""
    b, a = env.num_envs, env.num_agents
    quota = torch.full((b,), episodes // b, dtype=torch.long)
    quota[: episodes % b] += 1
    done = torch.zeros(b, dtype=torch.long)
    names = ("standing", "standing0", "steps0", "onsets", "avoidable", "avoidable_onsets")
    running = {k: torch.zeros(b) for k in names}
    kinds_running = None
    prev_exit = torch.zeros(b, a, dtype=torch.bool)
    prev_avoid = torch.zeros(b, a, dtype=torch.bool)
    rows: dict[str, list[torch.Tensor]] = {}
    obs, info = env.reset()
    while bool((done < quota).any()):
        actions = policy(obs, info)
        alive = obs["ego"][..., EGO["alive"]] > 0.5
        standing = (obs["ego"][..., EGO["speed"]] < STANDING_SPEED) & alive
        running["standing"] += standing.sum(1)
        running["standing0"] += standing[:, 0]
        running["steps0"] += alive[:, 0]
        obs, _, _, _, _, info = env.step(actions)
        exits = info["safe_set_exits"] & alive
        running["onsets"] += (exits & ~prev_exit).sum(1)
        avoid = info.get("avoidable_exits")
        if avoid is not None:
            avoid = avoid & alive
            running["avoidable"] += avoid.sum(1)
            running["avoidable_onsets"] += (avoid & ~prev_avoid).sum(1)
            prev_avoid = avoid
            kinds = (info["exit_kinds"] & alive.unsqueeze(-1)).sum(1).float()  # [B, R]
            kinds_running = kinds if kinds_running is None else kinds_running + kinds
        prev_exit = exits
        if "episode" not in info:
            continue
        ep = info["episode"]
        lanes = ep["lane"]
        keep = done[lanes] < quota[lanes]
        done.index_add_(0, lanes[keep], torch.ones_like(lanes[keep]))
        for key in ("collided", "return", "agent_steps", "safe_set_exits", "emergency_stops"):
            rows.setdefault(key, []).append(ep[key][keep].float())
        for key, value in running.items():
            rows.setdefault(key, []).append(value[lanes][keep])
            value[lanes] = 0.0
        if kinds_running is not None:
            rows.setdefault("kinds", []).append(kinds_running[lanes][keep])
            kinds_running[lanes] = 0.0
        prev_exit[lanes] = False
        prev_avoid[lanes] = False
    m = {k: torch.cat(v) for k, v in rows.items()}
    n = int(m["collided"].numel())
    free = int((m["collided"] < 0.5).sum())
    mean, lo, hi = mean_interval(m["return"])
    steps = float(m["agent_steps"].sum())

    def per_1000(key: str) -> float | None:
        return 1000.0 * float(m[key].sum()) / steps if key in m else None

    out = {
        "episodes": n,
        "collision_free_rate": free / n,
        "collision_free_ci": list(wilson_interval(free, n)),
        "mean_return": mean,
        "return_ci": [lo, hi],
        "agent_steps": steps,
        "standing_share": float(m["standing"].sum()) / steps,
        "standing_share_cav0": float(m["standing0"].sum()) / max(float(m["steps0"].sum()), 1.0),
        "emergency_share": float(m["emergency_stops"].sum()) / steps,
    }
    if env.shield is not None:
        out["exit_steps_per_1000"] = per_1000("safe_set_exits")
        out["exit_onsets_per_1000"] = per_1000("onsets")
        if "kinds" in m:
            out["avoidable_steps_per_1000"] = per_1000("avoidable")
            out["avoidable_onsets_per_1000"] = per_1000("avoidable_onsets")
            labels = env.shield.exit_kind_labels()
            per_kind = m["kinds"].sum(0)
            out["exit_kinds_per_1000"] = {
                label: 1000.0 * float(c) / steps for label, c in zip(labels, per_kind, strict=True)
            }
    return out


def cell(
    scenario: str,
    comm: bool,
    driver: str,
    mode: str,
    seed: int,
    episodes: int,
    num_envs: int,
    label: str,
    folder: Path,
) -> dict:
    """One cell, run as a "call" job (`cell_job`; it writes nothing into `folder`): `episodes`
    held-out episodes of `driver` on `scenario` in `mode`; returns the cell's jsonl record
    ("seconds": the episodes' time, the env's construction not counted)."""
    env = safecav.make(
        scenario, num_envs=min(num_envs, episodes), seed=seed, comm=comm, **MODES[mode]
    )
    start = time.perf_counter()
    result = run_cell(env, make_policy(driver, env, seed), episodes)
    return {
        "label": label,
        "scenario": scenario,
        "comm": comm,
        "driver": driver,
        "mode": mode,
        "seed": seed,
        **result,
        "seconds": time.perf_counter() - start,
    }


def cell_job(
    label: str,
    scenario: str,
    comm: bool,
    driver: str,
    mode: str,
    seed: int,
    episodes: int,
    num_envs: int,
) -> Job:
    """The job of one cell; its id and folder name the label (made a file name), scenario,
    communication, driver, mode, episodes and seed."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", label).strip("-.") or "-"
    folder = f"{slug}/{scenario}/comm-{'on' if comm else 'off'}/{driver}/{mode}-e{episodes}-s{seed}"
    return call_job(
        f"pos-{folder.replace('/', '-')}",
        folder,
        "benchmarks.studies.price_of_safety:cell",
        scenario=scenario,
        comm=comm,
        driver=driver,
        mode=mode,
        seed=seed,
        episodes=episodes,
        num_envs=num_envs,
        label=label,
    )


def _fmt_rate(r: dict) -> str:
    lo, _ = r["collision_free_ci"]
    return f"{r['collision_free_rate']:.3f} (>= {lo:.3f})"


def _fmt_ret(r: dict | None) -> str:
    if r is None:
        return "-"
    lo, hi = r["return_ci"]
    return f"{r['mean_return']:.0f} ({lo:.0f}-{hi:.0f})"


def _opt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _key(r: dict) -> tuple:
    return (r["label"], r["scenario"], r["comm"], r["driver"], r["mode"])


def write_reports(records: list[dict], args) -> None:
    """docs/price_of_safety.md (one table, one plot) and the full grid of
    docs/benchmarks/price-of-safety.md."""
    cells = {_key(r): r for r in records}
    order = {n: i for i, n in enumerate(safecav.SCENARIO_NAMES)}
    groups = sorted(
        {(r["scenario"], r["comm"]) for r in records}, key=lambda g: (order[g[0]], not g[1])
    )
    labels = sorted({r["label"] for r in records}, key=lambda x: (x != "before", x))
    _plot(cells, groups, labels)
    lines = [
        f"Measured by {MEASURED_BY}; {_episodes_text(records)}. Mean return (95% "
        "interval); collision-free rates as the rate and the lower end of its 95% Wilson "
        "interval.",
        "",
        "![price of safety](figures/price_of_safety.png)",
        "",
        "| scenario | comm | driver | shield, before | shield, now | shield, 50 m sensing | "
        "paper preset | its collision-free | no shield, perfect knowledge | its "
        "collision-free |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    now = [x for x in labels if x != "before"]
    now_label = now[-1] if now else "before"
    for scenario, comm in groups:
        for driver in ("idm-mobil", "random"):

            def get(label, mode, scenario=scenario, comm=comm, driver=driver):
                return cells.get((label, scenario, comm, driver, mode))

            perfect = get(now_label, "perfect") or get("before", "perfect")
            paper = get(now_label, "paper")
            if not any([get("before", "shield"), get(now_label, "shield"), perfect]):
                continue
            lines.append(
                f"| {scenario} | {'on' if comm else 'off'} | {driver} | "
                f"{_fmt_ret(get('before', 'shield'))} | {_fmt_ret(get(now_label, 'shield'))} | "
                f"{_fmt_ret(get(now_label, 'shield-50m'))} | {_fmt_ret(paper)} | "
                f"{_fmt_rate(paper) if paper else '-'} | {_fmt_ret(perfect)} | "
                f"{_fmt_rate(perfect) if perfect else '-'} |"
            )
    write_section("price_of_safety_table", "\n".join(lines), PAGE)
    body = [
        f"Measured by {MEASURED_BY} (held-out episodes; {_episodes_text(records)}). "
        "Standing: share of agent-steps below 0.5 m/s (CAV 0 alone in brackets). Exits per "
        "1000 agent-steps: steps / onsets, and of them avoidable (some control of the ego "
        "would have kept the broken row; `-`: not measured by that version). Emergency: share "
        "of agent-steps with no safe action.",
        "",
        "| label | scenario | comm | driver | mode | collision-free | return | standing | "
        "emergency | exits steps / onsets | avoidable steps / onsets |",
        "| --- | --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    mode_order = {m: i for i, m in enumerate(MODES)}
    driver_order = {d: i for i, d in enumerate(DRIVERS)}
    for r in sorted(
        records,
        key=lambda r: (
            order[r["scenario"]],
            not r["comm"],
            driver_order[r["driver"]],
            mode_order[r["mode"]],
            r["label"] != "before",
        ),
    ):
        exits = "-"
        if r.get("exit_steps_per_1000") is not None:
            exits = f"{r['exit_steps_per_1000']:.2f} / {r['exit_onsets_per_1000']:.2f}"
        avoid = "-"
        if r.get("avoidable_steps_per_1000") is not None:
            avoid = f"{r['avoidable_steps_per_1000']:.2f} / {r['avoidable_onsets_per_1000']:.2f}"
        body.append(
            f"| {r['label']} | {r['scenario']} | {'on' if r['comm'] else 'off'} | "
            f"{r['driver']} | {r['mode']} | {_fmt_rate(r)} | {_fmt_ret(r)} | "
            f"{r['standing_share']:.3f} ({r['standing_share_cav0']:.3f}) | "
            f"{r['emergency_share']:.3f} | {exits} | {avoid} |"
        )
    kinds = [r for r in records if r.get("exit_kinds_per_1000") and r["mode"] == "shield"]
    if kinds:
        names = list(kinds[0]["exit_kinds_per_1000"])
        body += [
            "",
            "Exits by the kind of row broken, per 1000 agent-steps (mode shield, the latest "
            "label; an exit may break rows of several kinds):",
            "",
            "| scenario | comm | driver | " + " | ".join(names) + " |",
            "| --- | --- | --- | " + " | ".join("---:" for _ in names) + " |",
        ]
        for r in sorted(kinds, key=lambda r: (order[r["scenario"]], not r["comm"], r["driver"])):
            if r["label"] != now_label:
                continue
            values = " | ".join(f"{v:.2f}" for v in r["exit_kinds_per_1000"].values())
            body.append(
                f"| {r['scenario']} | {'on' if r['comm'] else 'off'} | {r['driver']} | {values} |"
            )
    write_section("price_of_safety", "\n".join(body), page("price-of-safety"))


def _episodes_text(records: list[dict]) -> str:
    episodes = sorted({r["episodes"] for r in records})
    seeds = sorted({r["seed"] for r in records})
    return (
        f"{', '.join(map(str, episodes))} episodes per cell, test seed {', '.join(map(str, seeds))}"
    )


def _plot(cells: dict, groups: list, labels: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    now = [x for x in labels if x != "before"]
    now_label = now[-1] if now else "before"
    series = [
        ("shield, before", "before", "shield", "#bbbbbb"),
        ("shield, now", now_label, "shield", "#1f77b4"),
        ("paper preset", now_label, "paper", "#ff7f0e"),
        ("no shield, perfect knowledge", now_label, "perfect", "#2ca02c"),
    ]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), sharey=True)
    width = 0.8 / len(series)
    for ax, driver in zip(axes, ("idm-mobil", "random"), strict=True):
        for i, (name, label, mode, color) in enumerate(series):
            xs, ys, errs, notes = [], [], [], []
            for g, (scenario, comm) in enumerate(groups):
                r = cells.get((label, scenario, comm, driver, mode))
                if r is None and mode == "perfect":
                    r = cells.get(("before", scenario, comm, driver, mode))
                if r is None:
                    continue
                xs.append(g + (i - (len(series) - 1) / 2) * width)
                ys.append(r["mean_return"])
                lo, hi = r["return_ci"]
                errs.append([[r["mean_return"] - lo], [hi - r["mean_return"]]])
                notes.append(r["collision_free_rate"])
            if not xs:
                continue
            err = [[e[0][0] for e in errs], [e[1][0] for e in errs]]
            ax.bar(xs, ys, width, yerr=err, color=color, label=name, capsize=2)
            if mode == "perfect":
                for x, y, rate in zip(xs, ys, notes, strict=True):
                    ax.text(x, y, f"{rate:.2f}", ha="center", va="bottom", fontsize=6, rotation=90)
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels(
            [f"{s}\n{'comm' if c else 'no comm'}" for s, c in groups], fontsize=7, rotation=30
        )
        ax.set_title(f"{driver} (numbers: collision-free rate without the shield)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("mean return (95% CI)")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    save_figure(fig, FIGURE)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seed", type=int, default=TEST_SEED_BASE, help="a test seed (held out)")
    ap.add_argument("--num-envs", type=int, default=300)
    ap.add_argument("--label", default="after", help="which version the cells measure")
    ap.add_argument("--scenarios", nargs="+", default=list(safecav.SCENARIO_NAMES))
    ap.add_argument("--comm", nargs="+", default=["on", "off"], choices=["on", "off"])
    ap.add_argument("--drivers", nargs="+", default=list(DRIVERS), choices=DRIVERS)
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    ap.add_argument("--jsonl", default=str(JSONL), help="cells measured before; new ones appended")
    ap.add_argument("--out", default=str(ROOT / "runs" / "price_of_safety"), help="job folder")
    ap.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    ap.add_argument("--write-only", action="store_true", help="write the reports, run nothing")
    ap.add_argument("--no-write", action="store_true", help="run cells, write no report")
    args = ap.parse_args(argv)
    if args.seed < TEST_SEED_BASE:
        ap.error(f"--seed must be a test seed (>= {TEST_SEED_BASE}); training seeds lie below")
    path = Path(args.jsonl)
    records = read_jsonl(path)
    have = {_key(r) for r in records}
    jobs = []
    for scenario in args.scenarios:
        for comm in (c == "on" for c in args.comm):
            for driver in args.drivers:
                for mode in args.modes:
                    if (args.label, scenario, comm, driver, mode) not in have:
                        jobs.append(
                            cell_job(
                                args.label,
                                scenario,
                                comm,
                                driver,
                                mode,
                                args.seed,
                                args.episodes,
                                args.num_envs,
                            )
                        )
    results = run_cells(jobs, Path(args.out), workers=args.workers, run=not args.write_only)
    for r in record_results(jobs, results, path):
        records.append(r)
        print(
            f"{r['label']} {r['scenario']} comm={'on' if r['comm'] else 'off'} {r['driver']} "
            f"{r['mode']}: free {r['collision_free_rate']:.3f} return "
            f"{r['mean_return']:.0f} standing {r['standing_share']:.3f} "
            f"exits {_opt(r.get('exit_steps_per_1000'))}/"
            f"{_opt(r.get('exit_onsets_per_1000'))} avoidable "
            f"{_opt(r.get('avoidable_steps_per_1000'))} ({r['seconds']:.0f} s)",
            flush=True,
        )
    if not args.no_write and records:
        write_reports(records, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

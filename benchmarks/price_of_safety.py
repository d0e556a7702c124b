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

With --red-light: what the shield's trust in a car waiting at its red light risks, against a
runner that starts from standstill (section "red_light_risk").

Run: python benchmarks/price_of_safety.py [--episodes 300] [--label after]; every finished
cell goes to --jsonl (default benchmarks/results/price_of_safety.jsonl, keyed by label), so a
run can be split over processes (disjoint --scenarios) and resumed; then the table and plot of
docs/price_of_safety.md and the section "price_of_safety" of docs/benchmarks.md are written
from every cell of the file. The label `before` holds the figures of the version before the
shield's liveness work (commit d409abf), measured by this script on that commit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

import safecav  # noqa: E402
from safecav.algo.cmaa2c import TEST_SEED_BASE  # noqa: E402
from safecav.experiments.idm_mobil import idm_mobil_policy  # noqa: E402
from safecav.experiments.policies import aggressive_policy, random_policy  # noqa: E402
from safecav.experiments.stats import mean_interval, wilson_interval  # noqa: E402
from safecav.sim.observation import EGO  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
JSONL = ROOT / "benchmarks" / "results" / "price_of_safety.jsonl"
PAGE = ROOT / "docs" / "price_of_safety.md"
FIGURE = ROOT / "docs" / "figures" / "price_of_safety.png"

DRIVERS = ("idm-mobil", "random", "aggressive")
MODES = {
    "shield": {"shield": "mask"},
    "shield-50m": {"shield": "mask", "sensor_range": 50.0},
    "paper": {"shield": "mask", "shield_preset": "paper"},
    "perfect": {"shield": "off", "perfect_sensing": True},
}
"""Keyword arguments of `safecav.make` per mode (see the module doc)."""
MEASURED_BY = (
    "`python benchmarks/price_of_safety.py --label after` (and `... --label before --modes "
    "shield paper` on commit d409abf)"
)
"""How the cells of the reports were measured (the reports are written from the file)."""
STANDING_SPEED = 0.5
"""A CAV below this speed stands [m/s]."""


def _driver(name: str, env, seed: int):
    if name == "idm-mobil":
        return idm_mobil_policy(env)
    if name == "aggressive":
        return aggressive_policy(env, seed)
    return random_policy(env, seed)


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


def _cell(scenario: str, comm: bool, driver: str, mode: str, args) -> dict:
    env = safecav.make(
        scenario,
        num_envs=min(args.num_envs, args.episodes),
        seed=args.seed,
        comm=comm,
        **MODES[mode],
    )
    start = time.perf_counter()
    result = run_cell(env, _driver(driver, env, args.seed), args.episodes)
    return {
        "label": args.label,
        "scenario": scenario,
        "comm": comm,
        "driver": driver,
        "mode": mode,
        "seed": args.seed,
        **result,
        "seconds": time.perf_counter() - start,
    }


def _load(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _append(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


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
    """docs/price_of_safety.md (one table, one plot) and docs/benchmarks.md's full grid."""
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
    write_section("price_of_safety", "\n".join(body))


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
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".price_of_safety.", suffix=".png", dir=FIGURE.parent)
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, FIGURE)


RED_LIGHT_JSONL = ROOT / "benchmarks" / "results" / "red_light_risk.jsonl"


def red_light(args) -> int:
    """What trusting a car that waits at its red light risks: the intersection with the
    red-light runner starting as the scenario spawns it (approaching, never stopping) or from
    standstill at its stop line (`hazard_start`), under this project's shield (which trusts a
    car standing at red to stay, `trust_red_stop`) and the strict preset (which does not), per
    communication and driver; section "red_light_risk"."""
    path = Path(args.jsonl if args.jsonl != str(JSONL) else RED_LIGHT_JSONL)
    records = _load(path)
    have = {(r["preset"], r["hazard_start"], r["comm"], r["driver"]) for r in records}
    for preset in ("safecav", "strict"):
        for start in ("moving", "standstill"):
            for comm in (c == "on" for c in args.comm):
                for driver in args.drivers:
                    if args.write_only or (preset, start, comm, driver) in have:
                        continue
                    env = safecav.make(
                        "intersection",
                        num_envs=min(args.num_envs, args.episodes),
                        seed=args.seed,
                        comm=comm,
                        shield="mask",
                        shield_preset=preset,
                        hazard_start=start,
                    )
                    t0 = time.perf_counter()
                    r = run_cell(env, _driver(driver, env, args.seed), args.episodes)
                    r.update(
                        preset=preset,
                        hazard_start=start,
                        comm=comm,
                        driver=driver,
                        seed=args.seed,
                        seconds=time.perf_counter() - t0,
                    )
                    records.append(r)
                    _append(path, r)
                    print(
                        f"{preset} {start} comm={'on' if comm else 'off'} {driver}: free "
                        f"{r['collision_free_rate']:.3f} return {r['mean_return']:.0f}",
                        flush=True,
                    )
    if args.no_write or not records:
        return 0
    lines = [
        "Measured by `python benchmarks/price_of_safety.py --red-light` "
        f"({_episodes_text(records)}): the intersection, its "
        "red-light runner approaching (`hazard_start=moving`, the scenario's) or starting from "
        "standstill at its stop line (`hazard_start=standstill`, timed to reach its target "
        "CAV), with the shield trusting a car that stands at its red light to stay (preset "
        "safecav) or not (preset strict). The trust is the one assumption a runner from "
        "standstill breaks: 0.3-3% of such episodes collide under the safecav preset, none "
        "under the strict one, which costs 30-84% of the intersection's return.",
        "",
        "| preset | runner starts | comm | driver | collision-free | return |",
        "| --- | --- | --- | --- | ---: | ---: |",
    ]
    order = {d: i for i, d in enumerate(DRIVERS)}
    for r in sorted(
        records,
        key=lambda r: (r["preset"], r["hazard_start"], not r["comm"], order[r["driver"]]),
    ):
        lines.append(
            f"| {r['preset']} | {r['hazard_start']} | {'on' if r['comm'] else 'off'} | "
            f"{r['driver']} | {_fmt_rate(r)} | {_fmt_ret(r)} |"
        )
    write_section("red_light_risk", "\n".join(lines))
    return 0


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
    ap.add_argument("--jsonl", default=str(JSONL))
    ap.add_argument("--write-only", action="store_true", help="write the reports, run nothing")
    ap.add_argument("--no-write", action="store_true", help="run cells, write no report")
    ap.add_argument(
        "--red-light",
        action="store_true",
        help="what trusting a car waiting at red risks (section red_light_risk)",
    )
    args = ap.parse_args(argv)
    if args.seed < TEST_SEED_BASE:
        ap.error(f"--seed must be a test seed (>= {TEST_SEED_BASE}); training seeds lie below")
    if args.red_light:
        return red_light(args)
    path = Path(args.jsonl)
    records = _load(path)
    have = {_key(r) for r in records}
    todo = [] if args.write_only else args.scenarios
    for scenario in todo:
        for comm in (c == "on" for c in args.comm):
            for driver in args.drivers:
                for mode in args.modes:
                    key = (args.label, scenario, comm, driver, mode)
                    if key in have:
                        continue
                    r = _cell(scenario, comm, driver, mode, args)
                    records.append(r)
                    _append(path, r)
                    print(
                        f"{args.label} {scenario} comm={'on' if comm else 'off'} {driver} "
                        f"{mode}: free {r['collision_free_rate']:.3f} return "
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

"""Robustness of the shielded stack to the V2X channel: collision-free rate (Wilson 95%), mean
return (t 95%) and safe-set exits per 1000 agent-steps, per policy, scenario and channel cell.

Run: python -m benchmarks.studies.v2x_robustness [--episodes 500]
     [--policies random idm-mobil NAME=RUN_DIR ...] [--jsonl FILE]; writes the section
     "v2x_robustness" of docs/benchmarks/v2x-robustness.md and a plot of return against loss
     and latency per policy (docs/figures/v2x_robustness.png). The channel's cost per step is
     benchmarks/timing/v2x_overhead.py.

Cells: the perfect channel, loss {0.1, 0.3, 0.5, 1.0} (iid), latency {0.1, 0.3, 0.5 s}, bursty
loss 0.3, distance-dependent loss, noise (1 m, 0.5 m/s), each injected fault, and
`comm=False`. A policy is `random` (uniform over the safe set), `idm-mobil` (IDM + MOBIL through
the shield) or NAME=RUN_DIR (a trained run, evaluated with its own shield and on the
scenario it was trained on). Episodes use test seeds (TEST_SEED_BASE + 11).

Every cell is an evaluation job of the harness's job engine (safecav/experiments/harness/jobs.py) in
--out: its result.json is written last and atomically, and a later call reuses it, so a run can
be cut and continued. --jsonl FILE holds cells measured before (read) and receives every new
one (appended), so the repository keeps one file (benchmarks/results/v2x_robustness.jsonl).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from benchmarks.common import (
    FIGURES,
    ROOT,
    append_jsonl,
    eval_spec,
    page,
    read_jsonl,
    run_cells,
    save_figure,
    write_section,
)
from safecav.experiments.harness.jobs import Job
from safecav.experiments.stats import mean_text, rate_text
from safecav.protocol import TEST_SEED_BASE

CELLS: dict[str, dict] = {
    "perfect": {},
    "loss 0.1": {"v2x_loss": 0.1},
    "loss 0.3": {"v2x_loss": 0.3},
    "loss 0.5": {"v2x_loss": 0.5},
    "loss 1.0": {"v2x_loss": 1.0},
    "latency 0.1 s": {"v2x_latency": 0.1},
    "latency 0.3 s": {"v2x_latency": 0.3},
    "latency 0.5 s": {"v2x_latency": 0.5},
    "loss 0.3 + latency 0.3 s": {"v2x_loss": 0.3, "v2x_latency": 0.3},
    "bursty 0.3": {"v2x_loss": 0.3, "v2x_loss_model": "bursty"},
    "distance": {"v2x_loss_model": "distance"},
    "noise 1 m, 0.5 m/s": {"v2x_position_noise": 1.0, "v2x_speed_noise": 0.5},
    "shifted sender 10 m": {"v2x_fault": "shifted-position"},
    "silent sender": {"v2x_fault": "silent-sender", "v2x_fault_onset": 2.0},
    "silent radar": {"v2x_fault": "silent-radar", "v2x_fault_onset": 2.0},
    "no comm": None,
}
"""Channel cells: the v2x_* overrides of each (None: comm=False)."""
SEED = TEST_SEED_BASE + 11


def cell_job(scenario: str, policy: str, cell: str, episodes: int, num_envs: int) -> Job:
    """The evaluation job of one cell; `policy` is a driver's name or NAME=RUN_DIR."""
    overrides = CELLS[cell]
    name, _, run = policy.partition("=")
    spec = eval_spec(
        scenario,
        name,
        SEED,
        episodes,
        num_envs,
        comm=overrides is not None,
        env=overrides,
        run=str(Path(run).resolve()) if run else None,
    )
    slug = re.sub(r"[^a-z0-9.]+", "-", cell.lower()).strip("-")
    folder = f"{scenario}/{name}/{slug}-e{episodes}"
    return Job(f"v2x-{folder.replace('/', '-')}", "eval", folder, spec)


def row_of(job: Job, cell: str, result: dict) -> dict:
    """The table's record of a finished cell (the fields the jsonl cache has always had)."""
    return {
        **result["summary"],
        "scenario": job.spec["scenario"],
        "policy": job.spec["policy"],
        "cell": cell,
        "wall_s": result["seconds"],
    }


def _key(row: dict) -> tuple:
    return (row["scenario"], row["policy"], row["cell"], row["episodes"])


def _fmt(row: dict) -> str:
    return (
        f"{rate_text(row['collision_free_rate'], row['collision_free_ci'])} / "
        f"{mean_text(row['mean_return'], row['return_ci'])} / "
        f"{row['safe_set_exits_per_1000_steps']:.1f}"
    )


def section(rows: list[dict], command: str) -> str:
    lines = [
        f"Measured by `{command}` (mask mode, the safecav shield preset; test seeds from "
        f"{SEED}). Each cell: collision-free rate (Wilson 95%) / mean return (95%) / "
        "safe-set exits per 1000 agent-steps.",
        "",
    ]
    for scenario in sorted({r["scenario"] for r in rows}):
        mine = [r for r in rows if r["scenario"] == scenario]
        policies = list(dict.fromkeys(r["policy"] for r in mine))
        episodes = sorted({r["episodes"] for r in mine})
        lines += [
            f"### {scenario} ({'/'.join(map(str, episodes))} episodes per cell)",
            "",
            "| channel | " + " | ".join(policies) + " |",
            "| --- | " + " | ".join("---" for _ in policies) + " |",
        ]
        for cell in CELLS:
            found = {r["policy"]: r for r in mine if r["cell"] == cell}
            if not found:
                continue
            cols = [_fmt(found[p]) if p in found else "-" for p in policies]
            lines.append(f"| {cell} | " + " | ".join(cols) + " |")
        lines.append("")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({r["scenario"] for r in rows})
    fig, axes = plt.subplots(len(scenarios), 2, figsize=(10, 3.6 * len(scenarios)), squeeze=False)
    sweeps = {
        "loss (iid)": ([0.0, 0.1, 0.3, 0.5, 1.0], ["perfect", "loss 0.1", "loss 0.3", "loss 0.5",
                                                     "loss 1.0"]),
        "latency [s]": ([0.0, 0.1, 0.3, 0.5], ["perfect", "latency 0.1 s", "latency 0.3 s",
                                               "latency 0.5 s"]),
    }  # fmt: skip
    for i, scenario in enumerate(scenarios):
        mine = [r for r in rows if r["scenario"] == scenario]
        for j, (label, (xs, cells)) in enumerate(sweeps.items()):
            ax = axes[i][j]
            for policy in dict.fromkeys(r["policy"] for r in mine):
                found = {r["cell"]: r for r in mine if r["policy"] == policy}
                pts = [(x, found[c]) for x, c in zip(xs, cells, strict=True) if c in found]
                if not pts:
                    continue
                x = [p[0] for p in pts]
                y = [p[1]["mean_return"] for p in pts]
                lo = [p[1]["return_ci"][0] for p in pts]
                hi = [p[1]["return_ci"][1] for p in pts]
                (line,) = ax.plot(x, y, marker="o", label=policy)
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2)
                if "no comm" in found:
                    ax.axhline(found["no comm"]["mean_return"], color=line.get_color(), ls=":")
            ax.set_xlabel(label)
            ax.set_ylabel("mean episode return")
            ax.set_title(f"{scenario} (dotted: no communication)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--num-envs", type=int, default=250)
    ap.add_argument("--scenarios", nargs="+", default=["intersection", "highway"])
    ap.add_argument("--policies", nargs="+", default=["random", "idm-mobil"])
    ap.add_argument("--cells", nargs="+", default=list(CELLS), choices=list(CELLS))
    ap.add_argument("--out", default=str(ROOT / "runs" / "v2x_robustness"), help="job folder")
    ap.add_argument("--jsonl", default=None, help="cells measured before; new ones appended")
    ap.add_argument("--write-only", action="store_true", help="write from what is done")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--command", default=None, help="the command to cite in the docs")
    args = ap.parse_args(argv)
    done = read_jsonl(args.jsonl) if args.jsonl else []
    have = {_key(r) for r in done}
    cells = {}
    for scenario in args.scenarios:
        for policy in args.policies:
            for cell in args.cells:
                job = cell_job(scenario, policy, cell, args.episodes, args.num_envs)
                if _key({**job.spec, "cell": cell}) not in have:
                    cells[job.id] = (job, cell)
    root = Path(args.out)
    jobs = [job for job, _ in cells.values()]
    results = run_cells(jobs, root, run=not args.write_only)
    for job_id, result in results.items():
        job, cell = cells[job_id]
        row = row_of(job, cell, result)
        print(f"{row['scenario']:13s} {row['policy']:12s} {cell:26s} {_fmt(row)}", flush=True)
        done.append(row)
        if args.jsonl:
            append_jsonl(args.jsonl, row)
    if not args.no_write and done:
        command = args.command or "python -m benchmarks.studies.v2x_robustness " + " ".join(
            sys.argv[1:] if argv is None else argv
        )
        write_section("v2x_robustness", section(done, command), page("v2x-robustness"))
        plot(done, FIGURES / "v2x_robustness.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Robustness of the shielded stack to the V2X channel: collision-free rate (Wilson 95%), mean
return (t 95%) and safe-set exits per 1000 agent-steps, per policy, scenario and channel cell.

Run: python benchmarks/v2x_robustness.py [--episodes 500] [--policies random idm-mobil RUN...]
     [--jsonl FILE]; writes docs/benchmarks.md's section "v2x_robustness" and a plot of return
     against loss and latency per policy (docs/figures/v2x_robustness.png).

Cells: the perfect channel, loss {0.1, 0.3, 0.5, 1.0} (iid), latency {0.1, 0.3, 0.5 s}, bursty
loss 0.3, distance-dependent loss, noise (1 m, 0.5 m/s), each injected fault, and
`comm=False`. A policy is `random` (uniform over the safe set), `idm-mobil` (IDM + MOBIL through
the shield) or NAME=RUN_DIR (a trained run, evaluated with its own shield and on the
scenario it was trained on). Episodes use test seeds (TEST_SEED_BASE + 11). --jsonl keeps
finished cells, so a run can be cut and continued, or split over processes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import command_line, write_section  # noqa: E402

import safecav  # noqa: E402
from safecav.algo.cmaa2c import TEST_SEED_BASE  # noqa: E402
from safecav.experiments.evaluate import run_episodes  # noqa: E402
from safecav.experiments.policies import random_policy  # noqa: E402
from safecav.experiments.stats import mean_text, rate_text  # noqa: E402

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


def policy_for(name: str, env, seed: int):
    if name == "random":
        return random_policy(env, seed)
    if name == "idm-mobil":
        from safecav.experiments.idm_mobil import idm_mobil_policy

        return idm_mobil_policy(env)
    from safecav.experiments.train import trained_policy

    return trained_policy(name.split("=", 1)[1], env, seed=seed)


def run_cell(scenario: str, policy: str, cell: str, episodes: int, num_envs: int) -> dict:
    overrides = CELLS[cell]
    env = safecav.make(
        scenario,
        num_envs=min(num_envs, episodes),
        seed=SEED,
        comm=overrides is not None,
        shield="mask",
        **(overrides or {}),
    )
    start = time.perf_counter()
    result = run_episodes(env, policy_for(policy, env, SEED), episodes, progress=False)
    out = result.summary()
    out.update(
        scenario=scenario,
        policy=policy.split("=", 1)[0],
        cell=cell,
        wall_s=time.perf_counter() - start,
    )
    return out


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)


def overhead(batch: int, steps: int, repeats: int, compile: bool = False) -> dict:
    """Step time [ms] of `highway-hard` at `batch` without a shield, perfect channel beside an
    impaired one (loss 0.3, latency 0.3 s, noise), interleaved so that both see the same load;
    eager or compiled (`safecav.make(..., compile=True)`, warmed up before timing)."""
    import torch

    torch.set_num_threads(1)  # on a loaded 2-core machine one thread is the steadier
    impaired = dict(v2x_loss=0.3, v2x_latency=0.3, v2x_position_noise=1.0, v2x_speed_noise=0.5)
    common = dict(num_envs=batch, seed=SEED, compile=compile)
    envs = {
        "perfect": safecav.make("highway-hard", **common),
        "impaired": safecav.make("highway-hard", **common, **impaired),
    }
    best = {name: float("inf") for name in envs}
    act = torch.zeros(batch, envs["perfect"].num_agents, dtype=torch.long)
    for env in envs.values():
        env.reset()
        for _ in range(3 if compile else 0):  # compilation, then a warm graph
            env.step(act)
    for _ in range(repeats):
        for name, env in envs.items():
            start = time.perf_counter()
            for _ in range(steps):
                env.step(act)
            best[name] = min(best[name], 1000 * (time.perf_counter() - start) / steps)
    return {**best, "added": best["impaired"] / best["perfect"] - 1.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--num-envs", type=int, default=250)
    ap.add_argument("--scenarios", nargs="+", default=["intersection", "highway"])
    ap.add_argument("--policies", nargs="+", default=["random", "idm-mobil"])
    ap.add_argument("--cells", nargs="+", default=list(CELLS), choices=list(CELLS))
    ap.add_argument("--jsonl", default=None, help="append finished cells here, reuse them")
    ap.add_argument("--write-only", action="store_true", help="write from --jsonl, run nothing")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--command", default=None, help="the command to cite in the docs")
    ap.add_argument(
        "--overhead", action="store_true", help="time the channel's cost per step, run nothing else"
    )
    ap.add_argument(
        "--modes",
        type=lambda text: text.split(","),
        default=["eager", "compiled"],
        help="with --overhead: eager, compiled or both (comma-separated)",
    )
    ap.add_argument("--note", default="", help="with --overhead: load / machine note")
    args = ap.parse_args(argv)
    if args.overhead:
        lines = []
        for mode in args.modes:
            res = overhead(batch=512, steps=10, repeats=7, compile=mode == "compiled")
            lines.append(
                f"- {mode}: perfect channel {res['perfect']:.1f} ms per step, impaired channel "
                f"{res['impaired']:.1f} ms per step: the channel adds "
                f"{100 * res['added']:.0f}% (goal: under 15%)."
            )
            print(lines[-1], flush=True)
        body = "\n".join(
            [
                f"Measured by `{command_line()}`: `highway-hard`, B = 512, no shield, 1 thread, "
                "best of 7 x 10 steps, perfect and impaired channel (loss 0.3, latency 0.3 s, "
                "noise 1 m / 0.5 m/s) interleaved" + (f"; {args.note}" if args.note else "") + ".",
                "",
                *lines,
            ]
        )
        if not args.no_write:
            write_section("v2x_overhead", body)
        return 0
    done: list[dict] = []
    if args.jsonl and Path(args.jsonl).exists():
        done = [json.loads(line) for line in Path(args.jsonl).read_text().splitlines() if line]
    have = {(r["scenario"], r["policy"], r["cell"], r["episodes"]) for r in done}
    if not args.write_only:
        for scenario in args.scenarios:
            for policy in args.policies:
                for cell in args.cells:
                    key = (scenario, policy.split("=", 1)[0], cell, args.episodes)
                    if key in have:
                        continue
                    row = run_cell(scenario, policy, cell, args.episodes, args.num_envs)
                    print(f"{scenario:13s} {row['policy']:12s} {cell:26s} {_fmt(row)}", flush=True)
                    done.append(row)
                    if args.jsonl:
                        with open(args.jsonl, "a") as f:
                            f.write(json.dumps(row) + "\n")
    if not args.no_write and done:
        command = args.command or "python benchmarks/v2x_robustness.py " + " ".join(
            sys.argv[1:] if argv is None else argv
        )
        write_section("v2x_robustness", section(done, command))
        plot(done, Path(__file__).resolve().parents[1] / "docs" / "figures" / "v2x_robustness.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

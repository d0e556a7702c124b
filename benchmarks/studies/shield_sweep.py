"""Choose the shield's constants c1, c2, D, gamma by evidence: a random policy behind the shield.

For each configuration, a random policy samples uniformly among the shield's safe actions
(emergency stop where none is left; mask mode: the env applies the action's nominal control)
in `highway-normal`, `intersection-normal`, `highway` and `intersection`, with communication,
and the first `--episodes / --batch` episodes of every batch lane are scored (so short, crashing
episodes are not over-represented). Reported per scenario: the collision-free rate, the mean
episode return, the share of steps in emergency stop, and how often the chosen action's nominal
control violated a barrier row although its QP was feasible (mask mode's known gap; the shield's
`nominal_safe` closes it).

The sweep varies one constant at a time around the defaults (one-at-a-time design); a
configuration qualifies when it meets the issue's goals (100% collision-free on both -normal
scenarios, >= 99% on highway, >= 97% on intersection); the choice is the qualifying cell with
the best mean return (normalised per scenario by the best cell), among the cells without any
collision when there are such (safety first: a cell that only just meets the goals sits closer
to the edge than a few hundred episodes can resolve). The chosen
defaults are then run again with more episodes, with comm off, with `nominal_safe` as the mask,
and without the shield.

    python -m benchmarks.studies.shield_sweep          # full sweep, writes its page
    python -m benchmarks.studies.shield_sweep --quick  # smoke run, prints only

Every (configuration, scenario) cell and every run of the defaults is a "call" job of the
harness's job engine in --out (default runs/shield_sweep): its result.json is written last and
atomically and a later call reuses it, so a sweep can be cut, continued or spread over
--workers processes. Its page is docs/benchmarks/shield-sweep.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import time
from pathlib import Path

import torch

import safecav
from benchmarks.common import (
    ROOT,
    call_job,
    load_average,
    machine_line,
    page,
    run_cells,
    utc_now,
    write_section,
)
from safecav.experiments.harness.jobs import Job
from safecav.safety import Shield, ShieldConfig

SECTION = "shield_sweep"
SCENARIOS = ("highway-normal", "intersection-normal", "highway", "intersection")
GOALS = {"highway-normal": 1.0, "intersection-normal": 1.0, "highway": 0.99, "intersection": 0.97}
AXES = {
    "c1": (0.1, 0.25, 0.5, 1.0),
    "c2": (0.5, 1.0, 1.5),
    "buffer": (0.5, 1.0, 2.0, 4.0),
    "gamma": (0.5, 1.0, 2.0, 5.0, 10.0),
}


def run(
    name: str,
    config: ShieldConfig | None,
    episodes: int,
    batch: int,
    seed: int,
    comm: bool = True,
    mask: str = "safe",
) -> dict[str, float]:
    """Random policy among the safe actions (`mask`: safe, nominal_safe or none: available)."""
    env = safecav.make(name, num_envs=batch, seed=seed, comm=comm)
    shield = Shield.of_env(env, config or ShieldConfig())
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(seed)
    per_lane = max(1, episodes // batch)
    done = torch.zeros(batch, dtype=torch.long)
    collided, returns = [], []
    steps = emergencies = chosen = nominal_bad = 0
    t0 = time.perf_counter()
    while bool((done < per_lane).any()):
        avail = info["available_actions"]
        res = shield.solve(obs, avail)
        allowed = {"safe": res.safe, "nominal_safe": res.nominal_safe, "none": avail}[mask]
        score = torch.rand(allowed.shape, generator=gen).masked_fill(~allowed, -1.0)
        stop = ~allowed.any(-1)
        act = torch.where(stop, env.emergency_stop, score.argmax(-1))
        alive = obs["ego"][..., 16] > 0.5
        picked = act.clamp(max=env.num_actions - 1).unsqueeze(-1)
        ok = res.nominal_safe.gather(-1, picked).squeeze(-1)
        feas = res.feasible.gather(-1, picked).squeeze(-1)
        live = alive & ~stop
        chosen += int(live.sum())
        nominal_bad += int((live & feas & ~ok).sum())
        emergencies += int((alive & stop).sum())
        steps += int(alive.sum())
        obs, _, _, _, _, info = env.step(act)
        if "episode" in info:
            ep = info["episode"]
            keep = ep["episode"] < per_lane
            done[ep["lane"]] += 1
            collided.append(ep["collided"][keep])
            returns.append(ep["return"][keep])
    coll = torch.cat(collided)
    return {
        "episodes": int(coll.numel()),
        "free": 1.0 - coll.float().mean().item(),
        "return": torch.cat(returns).mean().item(),
        "emergency": emergencies / max(steps, 1),
        "nominal_violation": nominal_bad / max(chosen, 1),
        "seconds": time.perf_counter() - t0,
    }


def cell(
    scenario: str,
    config: dict | None,
    episodes: int,
    batch: int,
    seed: int,
    comm: bool,
    mask: str,
    folder: Path,
) -> dict[str, float]:
    """`run` as a "call" job (`config`: the ShieldConfig's fields, None: the defaults)."""
    torch.set_num_threads(1)  # small ops on 2 shared cores: one intra-op thread is fastest
    cfg = None if config is None else ShieldConfig(**config)
    return run(scenario, cfg, episodes, batch, seed, comm=comm, mask=mask)


def cell_job(
    group: str,
    scenario: str,
    config: ShieldConfig | None,
    episodes: int,
    batch: int,
    seed: int,
    comm: bool = True,
    mask: str = "safe",
) -> Job:
    """The job of one cell; `group` names it (a configuration's label or a variant's)."""
    slug = re.sub(r"[^A-Za-z0-9.=]+", "-", group).strip("-")
    folder = f"{slug}/{scenario}-e{episodes}-b{batch}-s{seed}"
    return call_job(
        f"sweep-{folder.replace('/', '-')}",
        folder,
        "benchmarks.studies.shield_sweep:cell",
        scenario=scenario,
        config=None if config is None else dataclasses.asdict(config),
        episodes=episodes,
        batch=batch,
        seed=seed,
        comm=comm,
        mask=mask,
    )


def qualifies(rows: dict[str, dict[str, float]]) -> bool:
    return all(rows[s]["free"] >= GOALS[s] - 1e-12 for s in SCENARIOS)


def cells(base: ShieldConfig) -> list[ShieldConfig]:
    out = [base]
    for field, values in AXES.items():
        for value in values:
            cfg = dataclasses.replace(base, **{field: value})
            if cfg != base:
                out.append(cfg)
    return out


def label(cfg: ShieldConfig) -> str:
    return f"c1={cfg.c1:g} s, c2={cfg.c2:g}, D={cfg.buffer:g} m, gamma={cfg.gamma:g}/s"


def table(results: list[tuple[str, dict[str, dict[str, float]]]], keys=SCENARIOS) -> str:
    head = "| configuration | " + " | ".join(f"{s} free / return" for s in keys) + " | goals |"
    sep = "| --- | " + " | ".join("---:" for _ in keys) + " | :---: |"
    lines = [head, sep]
    for name, rows in results:
        cols = [f"{rows[s]['free']:.1%} / {rows[s]['return']:.0f}" for s in keys]
        ok = "yes" if qualifies(rows) else "no"
        lines.append(f"| {name} | " + " | ".join(cols) + f" | {ok} |")
    return "\n".join(lines)


def detail(rows: dict[str, dict[str, float]]) -> str:
    lines = [
        "| scenario | episodes | collision-free | mean return | emergency steps | nominal "
        "violates a row | wall s |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for s, r in rows.items():
        lines.append(
            f"| {s} | {r['episodes']} | {r['free']:.1%} | {r['return']:.0f} | "
            f"{r['emergency']:.2%} | {r['nominal_violation']:.2%} | {r['seconds']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=256, help="episodes per cell and scenario")
    ap.add_argument("--final-episodes", type=int, default=1024, help="episodes for the choice")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="tiny run, prints only")
    ap.add_argument("--out", default=str(ROOT / "runs" / "shield_sweep"), help="job folder")
    ap.add_argument("--workers", type=int, default=1, help="cells run at once")
    args = ap.parse_args()
    torch.set_num_threads(1)  # small ops on 2 shared cores: one intra-op thread is fastest
    if args.quick:
        args.episodes, args.final_episodes, args.batch = 16, 16, 16
    load0 = load_average()
    started = utc_now()
    grid = cells(ShieldConfig()) if not args.quick else [ShieldConfig()]
    final_seed = args.seed + 100
    variants_of = {
        "defaults": {},
        "defaults, mask = nominal_safe": {"mask": "nominal_safe"},
        "defaults, comm off": {"comm": False},
        "no shield (random among available)": {"mask": "none"},
    }
    grid_jobs = {
        (label(cfg), s): cell_job(label(cfg), s, cfg, args.episodes, args.batch, args.seed)
        for cfg in grid
        for s in SCENARIOS
    }
    final_jobs = {
        (name, s): cell_job(name, s, None, args.final_episodes, args.batch, final_seed, **kw)
        for name, kw in variants_of.items()
        for s in SCENARIOS
    }
    done = run_cells(
        [*grid_jobs.values(), *final_jobs.values()], Path(args.out), workers=args.workers
    )
    results = [
        (label(cfg), {s: done[grid_jobs[label(cfg), s].id]["value"] for s in SCENARIOS})
        for cfg in grid
    ]
    for row in results:
        print(table([row]).splitlines()[-1], flush=True)
    good = [(n, r) for n, r in results if qualifies(r)]
    best_ret = {s: max(r[s]["return"] for _, r in results) for s in SCENARIOS}

    def score(rows):
        return sum(rows[s]["return"] / best_ret[s] for s in SCENARIOS) / len(SCENARIOS)

    # Safety first: among the cells without any collision (if there are), the best return;
    # a cell that merely meets the goals sits closer to the edge than the sweep can resolve.
    spotless = [(n, r) for n, r in good if all(r[s]["free"] == 1.0 for s in SCENARIOS)]
    pool = spotless or good
    choice = max(pool, key=lambda nr: score(nr[1]))[0] if pool else None
    default = label(ShieldConfig())
    by_variant = {
        name: {s: done[final_jobs[name, s].id]["value"] for s in SCENARIOS} for name in variants_of
    }
    final = by_variant.pop("defaults")
    variants = by_variant
    load1 = load_average()
    body = "\n".join(
        [
            "## Shield constants sweep",
            "",
            f"Command: `python -m benchmarks.studies.shield_sweep`; run {started}, 1 intra-op "
            f"thread. {machine_line(load0, load1)}",
            "",
            "Random policy uniform among the shield's safe actions, emergency stop where none; "
            "mask mode (the env applies the action's nominal control); communication on; first "
            f"{max(1, args.episodes // args.batch)} episode(s) of each of {args.batch} lanes, "
            f"seed {args.seed}. One constant varied at a time around the defaults. Goals: "
            "100% collision-free on both -normal scenarios, >= 99% highway, >= 97% intersection.",
            "",
            table(results),
            "",
            "Choice (best mean return, normalised per scenario, among the qualifying cells "
            f"without any collision): {choice}. "
            f"Defaults in `ShieldConfig`: {default}.",
            "",
            f"Defaults, {args.final_episodes} episodes per scenario (seed {final_seed}):",
            "",
            detail(final),
            "",
        ]
        + sum(([f"{name}:", "", detail(rows), ""] for name, rows in variants.items()), [])
        + [
            "`nominal violates a row`: share of chosen actions whose QP was feasible but whose "
            "nominal control (what mask mode applies) broke a barrier row; the margins c1 v and "
            "D absorbed them here. `nominal_safe` as the mask removes them (compare its table)."
        ]
    )
    print(body)
    if not args.quick:
        write_section(SECTION, body, page("shield-sweep"))


if __name__ == "__main__":
    main()

"""Safety goals of the shield: a random policy sampling among the shield's safe actions, with
communication, over >= 1000 seeded episodes per scenario, next to the same policy unshielded.

Run: python -m benchmarks.studies.shield_safety [--episodes 1000]; writes the section
"shield_safety" of docs/benchmarks/shield-safety.md.
With --grid: every scenario x communication on/off x shield preset (safecav, paper) x policy
(shielded random, aggressive), mask mode, with safe-set exits per 1000 agent-steps and the
emergency share (section "shield_grid"): each cell is an evaluation job of the harness's job
engine in --out, reused by a later call, and --jsonl FILE keeps the cells, so a grid can run
in several processes (disjoint --scenarios) and be written from the file at the end.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import safecav
from benchmarks.common import (
    ROOT,
    append_jsonl,
    eval_spec,
    page,
    read_jsonl,
    run_cells,
    write_section,
)
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.harness.jobs import Job
from safecav.experiments.overrides import parse_item
from safecav.experiments.stats import mean_text, rate_text
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE
from safecav.safety.exits import EXIT_TOL, row_shortfalls
from safecav.sim.state import ROLE_NAMES

PAGE = page("shield-safety")
GOALS = {"highway-normal": 1.0, "intersection-normal": 1.0, "highway": 0.99, "intersection": 0.97}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    # Test seeds start at TEST_SEED_BASE (training seeds lie below it); the figures recorded
    # in docs/benchmarks/shield-safety.md name the seed they were run with.
    ap.add_argument("--seed", type=int, default=TEST_SEED_BASE + 7)
    ap.add_argument("--num-envs", type=int, default=250)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--grid", action="store_true", help="scenarios x comm x preset, with exits")
    ap.add_argument(
        "--scenarios",
        nargs="+",
        default=list(safecav.SCENARIO_NAMES),
        help="NAME or NAME:KEY=VALUE,... (scenario and shield overrides)",
    )
    ap.add_argument("--presets", nargs="+", default=["safecav", "strict", "paper"])
    ap.add_argument(
        "--policies",
        nargs="+",
        default=["random", "aggressive"],
        choices=["random", "aggressive", "idm-mobil"],
    )
    ap.add_argument("--jsonl", default=None, help="grid cells measured before; new ones appended")
    ap.add_argument("--out", default=str(ROOT / "runs" / "shield_grid"), help="job folder")
    ap.add_argument(
        "--write-only", action="store_true", help="write the section from what is done, run nothing"
    )
    ap.add_argument("--exits-breakdown", action="store_true", help="where exits come from")
    ap.add_argument("--steps", type=int, default=300, help="steps of --exits-breakdown")
    ap.add_argument("--no-comm", action="store_true", help="--exits-breakdown without comm")
    args = ap.parse_args(argv)
    if args.grid:
        return grid(args)
    if args.exits_breakdown:
        return exits_breakdown(args)
    lines = [
        "Measured by `python -m benchmarks.studies.shield_safety "
        f"--episodes {args.episodes} --seed "
        f"{args.seed}`: random policy over the safe set (emergency stop where it is empty), "
        "communication on, default ShieldConfig; the same policy over the available actions "
        "without the shield for comparison (same episodes).",
        "",
        "| scenario | shield | collision-free rate (95% CI) | mean return (95% CI) | goal |",
        "| --- | --- | ---: | ---: | --- |",
    ]
    for name, goal in GOALS.items():
        for shield in ("mask", "filter", "off"):
            env = safecav.make(name, num_envs=args.num_envs, seed=args.seed, shield=shield)
            s = run_episodes(env, make_policy("random", env, args.seed), args.episodes).summary()
            lo, hi = s["collision_free_ci"]
            rlo, rhi = s["return_ci"]
            verdict = ""
            if shield == "mask":
                verdict = (
                    f">= {goal:.0%}: {'met' if s['collision_free_rate'] >= goal else 'not met'}"
                )
            lines.append(
                f"| {name} | {shield} | {s['collision_free_rate']:.4f} ({lo:.4f}-{hi:.4f}) | "
                f"{s['mean_return']:.0f} ({rlo:.0f}-{rhi:.0f}) | {verdict} |"
            )
            print(lines[-1], flush=True)
    body = "\n".join(lines)
    if not args.no_write:
        write_section("shield_safety", body, PAGE)
    return 0


def _spec(spec: str) -> tuple[str, dict]:
    """'intersection:hazard_start=standstill,trust_red_stop=false' -> name and overrides (JSON
    values, else strings)."""
    name, _, rest = spec.partition(":")
    return name, dict(parse_item(item) for item in filter(None, rest.split(",")))


def grid_job(spec: str, comm: bool, preset: str, policy: str, args) -> Job:
    """The evaluation job of one grid cell (mask mode) in the harness's job engine."""
    name, overrides = _spec(spec)
    job_spec = eval_spec(
        name,
        policy,
        args.seed,
        args.episodes,
        args.num_envs,
        comm=comm,
        shield_preset=preset,
        env=overrides,
    )
    slug = re.sub(r"[^a-z0-9.=]+", "-", spec.lower())
    folder = f"{slug}/{'comm' if comm else 'nocomm'}-{preset}-{policy}-e{args.episodes}"
    return Job(f"grid-{folder.replace('/', '-')}", "eval", folder, job_spec)


def _row(r: dict) -> str:
    return (
        f"| {r['scenario']} | {'on' if r['comm'] else 'off'} | {r['preset']} | {r['policy']} | "
        f"{rate_text(r['collision_free_rate'], r['collision_free_ci'])} | "
        f"{mean_text(r['mean_return'], r['return_ci'])} | "
        f"{r['safe_set_exits_per_1000_steps']:.1f} | {r['emergency_share']:.3f} |"
    )


def grid(args: argparse.Namespace) -> int:
    """Cells scenario x comm x preset x policy, each an evaluation job in --out (reused by a
    later call, so a grid can be split over processes and resumed); --jsonl holds cells
    measured before and receives the new ones, and the section is written from them all."""
    done = read_jsonl(args.jsonl) if args.jsonl else []
    have = {(r["scenario"], r["comm"], r["preset"], r["policy"], r["episodes"]) for r in done}
    cells = {}
    for spec in args.scenarios:
        for comm in (True, False):
            for preset in args.presets:
                for policy in args.policies:
                    if (spec, comm, preset, policy, args.episodes) not in have:
                        job = grid_job(spec, comm, preset, policy, args)
                        cells[job.id] = (job, spec, comm, preset, policy)
    root = Path(args.out)
    jobs = [c[0] for c in cells.values()]
    results = run_cells(jobs, root, run=not args.write_only)
    for job_id, result in results.items():
        _, spec, comm, preset, policy = cells[job_id]
        r = {"scenario": spec, "comm": comm, "preset": preset, "policy": policy}
        r.update(result["summary"], episodes=args.episodes)
        print(_row(r), flush=True)
        done.append(r)
        if args.jsonl:
            append_jsonl(args.jsonl, r)
    if args.no_write:
        return 0
    order = {n: i for i, n in enumerate(safecav.SCENARIO_NAMES)}
    done.sort(
        key=lambda r: (
            order[_spec(r["scenario"])[0]],
            r["scenario"],
            not r["comm"],
            r["preset"],
            r["policy"],
        )
    )
    episodes = sorted({r["episodes"] for r in done})
    lines = [
        "Measured by `python -m benchmarks.studies.shield_safety --grid "
        f"--episodes {args.episodes} "
        f"--seed {args.seed}` ({', '.join(map(str, episodes))} held-out episodes per cell; "
        "the cells with scenario overrides or the idm-mobil policy by the same command with "
        "`--scenarios NAME:KEY=VALUE` / `--policies idm-mobil` and `--jsonl`): shielded "
        "random, aggressive (`safecav evaluate --policy aggressive`: a lane change whenever one "
        "is safe, else the strongest throttle) and IDM-MOBIL policies, mask mode. Exits: "
        "agent-steps whose next state breaks a barrier row of the executed action (others at "
        "the rows' worst case), per 1000 agent-steps; emergency: share of agent-steps with no "
        "safe action.",
        "",
        "| scenario | comm | preset | policy | collision-free (95% CI) | mean return (95% CI) | "
        "exits / 1000 | emergency |",
        "| --- | --- | --- | --- | ---: | ---: | ---: | ---: |",
        *(_row(r) for r in done),
    ]
    write_section("shield_grid", "\n".join(lines), PAGE)
    return 0


def exits_breakdown(args: argparse.Namespace) -> int:
    """Where safe-set exits come from: per block (vehicle in front / behind) and by the other
    vehicle's role, for the shielded random policy (prints only)."""

    name, overrides = _spec(args.scenarios[0])
    env = safecav.make(
        name,
        num_envs=args.num_envs,
        seed=args.seed,
        shield="mask",
        comm=not args.no_comm,
        **overrides,
    )
    shield, n, a, p = env.shield, env.num_vehicles, env.num_agents, env.shield.params
    policy = make_policy("random", env, args.seed)
    obs, info = env.reset()
    counts: dict[str, int] = {}
    steps = 0
    for _ in range(args.steps):
        res = info["shield"]
        act = policy(obs, info)
        old = env.state.clone()
        obs, _, _, _, _, info = env.step(act)
        new = env.state
        alive = old.alive[:, :a]
        steps += int(alive.sum())
        travel = (new.s - old.s)[:, :a]
        v_next = new.speed[:, :a]
        roles = old.role.unsqueeze(1).expand(-1, a, -1)
        for block, rows in zip(("front", "rear"), res.rows, strict=True):
            short = row_shortfalls(rows, shield.action_group[act], res.speed, travel, v_next, p)
            broke = (short > EXIT_TOL) & alive.unsqueeze(-1)
            key = f"{block}: any row"
            counts[key] = counts.get(key, 0) + int(broke.any(-1).sum())
            for code, role in ROLE_NAMES.items():
                hit = (broke[..., :n] & (roles == code)).any(-1)
                key = f"{block}: a {role} on the ego's road"
                counts[key] = counts.get(key, 0) + int(hit.sum())
            key = f"{block}: other rows (crossing, assumed vehicles)"
            counts[key] = counts.get(key, 0) + int(broke[..., n:].any(-1).sum())
    print(f"{args.scenarios[0]}, comm {'off' if args.no_comm else 'on'}: {steps} agent-steps")
    for key, value in counts.items():
        print(f"  exits, {key}: {value} ({1000 * value / steps:.1f} per 1000)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

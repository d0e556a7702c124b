"""Safety goals of the shield: a random policy sampling among the shield's safe actions, with
communication, over >= 1000 seeded episodes per scenario, next to the same policy unshielded.

Run: python benchmarks/shield_safety.py [--episodes 1000]; writes docs/benchmarks.md's section.
With --grid: every scenario x communication on/off x shield preset (safecav, paper), shielded
random policy in mask mode, with safe-set exits per 1000 agent-steps and the emergency share
(section "shield_grid").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

import safecav  # noqa: E402
from safecav.experiments.evaluate import run_episodes  # noqa: E402
from safecav.experiments.policies import random_policy  # noqa: E402

GOALS = {"highway-normal": 1.0, "intersection-normal": 1.0, "highway": 0.99, "intersection": 0.97}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--num-envs", type=int, default=250)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--grid", action="store_true", help="scenarios x comm x preset, with exits")
    args = ap.parse_args(argv)
    if args.grid:
        return grid(args)
    lines = [
        f"Measured by `python benchmarks/shield_safety.py --episodes {args.episodes} --seed "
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
            s = run_episodes(env, random_policy(env, args.seed), args.episodes).summary()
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
        write_section("shield_safety", body)
    return 0


def grid(args: argparse.Namespace) -> int:
    lines = [
        f"Measured by `python benchmarks/shield_safety.py --grid --episodes {args.episodes} "
        f"--seed {args.seed}`: random policy over the safe set, mask mode. Exits: agent-steps "
        "whose next state breaks a barrier row of the executed action (others at the rows' worst "
        "case), per 1000 agent-steps; emergency: share of agent-steps with no safe action.",
        "",
        "| scenario | comm | preset | collision-free (95% CI) | mean return (95% CI) | "
        "exits / 1000 | emergency |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for name in safecav.SCENARIO_NAMES:
        for comm in (True, False):
            for preset in ("safecav", "paper"):
                env = safecav.make(
                    name,
                    num_envs=min(args.num_envs, args.episodes),
                    seed=args.seed,
                    comm=comm,
                    shield="mask",
                    shield_preset=preset,
                )
                s = run_episodes(env, random_policy(env, args.seed), args.episodes).summary()
                lo, hi = s["collision_free_ci"]
                rlo, rhi = s["return_ci"]
                lines.append(
                    f"| {name} | {'on' if comm else 'off'} | {preset} | "
                    f"{s['collision_free_rate']:.3f} ({lo:.3f}-{hi:.3f}) | "
                    f"{s['mean_return']:.0f} ({rlo:.0f}-{rhi:.0f}) | "
                    f"{s['safe_set_exits_per_1000_steps']:.1f} | {s['emergency_share']:.3f} |"
                )
                print(lines[-1], flush=True)
    if not args.no_write:
        write_section("shield_grid", "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where a distance constraint could bind: the per-step cost (distance to the closest vehicle)
of the reference drivers with the shield on and off, split by whether the episode collided.

Run: python -m benchmarks.studies.cost_levels [--episodes 200]
Writes the section "cost_levels" of docs/benchmarks/constraint.md. The constraint's zeta [m]
(CMAA2C's normalised discounted mean distance) is chosen against these levels.
"""

from __future__ import annotations

import argparse
import sys

import torch

import safecav
from benchmarks.common import page, write_section
from safecav.experiments.evaluate import run_episodes
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for scenario in ("highway", "intersection"):
        for shield in ("mask", "off"):
            for name in ("random", "keep-lane", "idm-mobil"):
                env = safecav.make(
                    scenario, num_envs=min(100, args.episodes), seed=TEST_SEED_BASE, shield=shield
                )
                policy = make_policy(name, env, 0)
                r = run_episodes(env, policy, args.episodes, progress=False)
                cost = r.metrics["mean_cost"]

                def part(mask: torch.Tensor, cost: torch.Tensor = cost) -> str:
                    return f"{float(cost[mask].mean()):.1f}" if bool(mask.any()) else "-"

                rows.append(
                    f"| {scenario} | {shield} | {name} | {1 - float(r.collided.float().mean()):.3f}"
                    f" | {float(r.returns.mean()):.0f} | {float(cost.mean()):.1f} | "
                    f"{part(~r.collided)} | {part(r.collided)} |"
                )
                print(rows[-1], flush=True)
    body = "\n".join(
        [
            "## Cost levels of the reference drivers",
            "",
            f"Measured by `python -m benchmarks.studies.cost_levels --episodes {args.episodes}`: "
            f"{args.episodes} test episodes (seed {TEST_SEED_BASE}) per row; cost: the mean "
            "over an episode's steps of the per-step cost (distance to the closest other CAV "
            "or known vehicle [m]), averaged over episodes, over all of them and split by "
            "whether the episode collided.",
            "",
            "| scenario | shield | driver | collision-free | mean return | cost [m] | "
            "cost, collision-free episodes [m] | cost, colliding episodes [m] |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
            *rows,
        ]
    )
    print(body)
    if not args.no_write:
        write_section("cost_levels", body, page("constraint"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

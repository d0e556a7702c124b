"""How a trained policy drives against IDM-MOBIL on the same held-out episodes.

Prints, for each policy: the mean CAV speed [m/s], the mean step reward and step cost (the
distance the CMAA2C constraint bounds [m]) over every agent-step, and the share of each
action among its decisions (EMERGENCY_STOP is the shield's fallback). Both policies run
with the mask shield, communication on, on the same test seed. docs/results.md ("Goals")
reads it for the highway gap between gt-ca2c and IDM-MOBIL:

    python -m benchmarks.studies.policy_profile \
        --run benchmarks/results/reproduce-paper/runs/highway-gt-ca2c-s0
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

import safecav
from safecav.algo.runs import read_config
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE


def profile(env, policy, steps: int) -> dict[str, object]:
    """Mean speed, step reward, step cost and action shares of `policy` over `steps` steps."""
    names = [*env.action_names, "EMERGENCY_STOP"]  # env.emergency_stop is the last index
    obs, info = env.reset()
    counts = torch.zeros(len(names), dtype=torch.long)
    speed = reward = cost = 0.0
    a = env.num_agents
    for _ in range(steps):
        actions = policy(obs, info)
        counts += torch.bincount(actions.flatten(), minlength=len(names))
        obs, r, c, _, _, info = env.step(actions)
        speed += float(env.state.speed[:, :a].mean())
        reward += float(r.mean())
        cost += float(c.mean())
    order = counts.argsort(descending=True, stable=True).tolist()
    shares = {names[i]: round(int(counts[i]) / int(counts.sum()), 3) for i in order if counts[i]}
    return {
        "speed": speed / steps,
        "reward": reward / steps,
        "cost": cost / steps,
        "actions": shares,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="run folder of a trained policy")
    ap.add_argument("--num-envs", type=int, default=32, help="parallel test episodes")
    ap.add_argument("--steps", type=int, default=200, help="steps of the batch")
    ap.add_argument("--seed", type=int, default=TEST_SEED_BASE, help="test seed")
    args = ap.parse_args(argv)
    if args.num_envs < 1 or args.steps < 1:
        ap.error("--num-envs and --steps must be positive")
    if args.seed < TEST_SEED_BASE:
        ap.error(
            f"--seed must be a test seed (at least {TEST_SEED_BASE}; training seeds lie below)"
        )
    torch.set_num_threads(1)
    run = Path(args.run)
    scenario = read_config(run).scenario

    def env():
        return safecav.make(
            scenario, num_envs=args.num_envs, seed=args.seed, shield="mask", comm=True
        )

    for name, policy, checkpoint in (
        (f"trained ({run.name})", None, run),
        ("idm-mobil", "idm-mobil", None),
    ):
        e = env()
        p = profile(e, make_policy(policy, e, 0, checkpoint=checkpoint), args.steps)
        print(
            f"{name}: mean CAV speed {p['speed']:.2f} m/s, step reward {p['reward']:.3f}, "
            f"step cost {p['cost']:.2f} m"
        )
        print(f"  action shares: {p['actions']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

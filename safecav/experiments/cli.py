"""The `safecav` command line: evaluate built-in policies, render scenes."""

from __future__ import annotations

import argparse
import json
import sys

from safecav.config import ConfigError
from safecav.scenarios import SCENARIO_NAMES

POLICIES = ("random", "keep-lane")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="safecav", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="collision-free rate and mean return of a policy")
    ev.add_argument("--scenario", required=True, choices=SCENARIO_NAMES)
    ev.add_argument("--policy", default="random", choices=POLICIES)
    ev.add_argument("--episodes", type=_positive_int, default=100)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--num-envs", type=_positive_int, default=64, help="parallel episodes")
    ev.add_argument("--no-comm", action="store_true", help="own sensing only (no V2X)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")

    rd = sub.add_parser("render", help="top-down PNG of a scene or GIF of an episode")
    rd.add_argument("--scenario", required=True, choices=SCENARIO_NAMES)
    rd.add_argument("--seed", type=int, default=0)
    rd.add_argument("--out", required=True, help="FILE.png (initial scene) or FILE.gif (episode)")
    rd.add_argument("--policy", default="keep-lane", choices=POLICIES)
    rd.add_argument("--no-comm", action="store_true")
    rd.add_argument("--overwrite", action="store_true", help="replace an existing file")
    return p


def _policy(name: str, env, seed: int):
    from safecav.experiments.policies import keep_lane_policy, random_policy

    return keep_lane_policy(env) if name == "keep-lane" else random_policy(env, seed)


def _evaluate(args: argparse.Namespace) -> int:
    import safecav
    from safecav.experiments.evaluate import run_episodes

    num_envs = min(args.num_envs, args.episodes)
    env = safecav.make(args.scenario, num_envs=num_envs, seed=args.seed, comm=not args.no_comm)
    result = run_episodes(env, _policy(args.policy, env, args.seed), args.episodes)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        lo, hi = summary["collision_free_ci"]
        rlo, rhi = summary["return_ci"]
        comm = "off" if args.no_comm else "on"
        print(
            f"scenario {args.scenario}, policy {args.policy}, communication {comm}, "
            f"{summary['episodes']} episodes (seed {args.seed})"
        )
        print(
            f"collision-free rate {summary['collision_free_rate']:.3f} "
            f"(95% Wilson interval {lo:.3f}-{hi:.3f})"
        )
        print(f"mean return {summary['mean_return']:.1f} (95% interval {rlo:.1f}-{rhi:.1f})")
    return 0


def _render(args: argparse.Namespace) -> int:
    import safecav
    from safecav.experiments.render import save_gif, save_png

    env = safecav.make(args.scenario, num_envs=1, seed=args.seed, comm=not args.no_comm)
    env.reset()
    out = args.out
    if out.lower().endswith(".png"):
        path = save_png(env, out, overwrite=args.overwrite)
    elif out.lower().endswith(".gif"):
        path = save_gif(env, _policy(args.policy, env, args.seed), out, overwrite=args.overwrite)
    else:
        raise ConfigError(f"--out must end in .png or .gif, got {out!r}")
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "evaluate":
            return _evaluate(args)
        if args.command == "render":
            return _render(args)
    except (ConfigError, FileExistsError, ValueError) as err:
        print(f"safecav: error: {err}", file=sys.stderr)
        return 2
    return 1


if __name__ == "__main__":
    sys.exit(main())

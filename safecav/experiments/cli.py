"""The `safecav` command line: train, evaluate, render, reproduce, compare."""

from __future__ import annotations

import argparse
import sys

from safecav.algo.config import METHODS
from safecav.config import ConfigError
from safecav.experiments.commands import (
    evaluate_command,
    render_command,
    train_command,
)
from safecav.experiments.compare import add_compare_parser, compare_main
from safecav.experiments.harness.jobs import HarnessInterrupted
from safecav.experiments.harness.reproduce import add_reproduce_parser
from safecav.experiments.harness.reproduce import main as reproduce_main
from safecav.experiments.overrides import add_set_option
from safecav.experiments.train import TrainingInterrupted
from safecav.policies import policy_names
from safecav.protocol import TEST_SEED_BASE
from safecav.runtime import freeze_long_lived_objects, keep_freed_memory
from safecav.safety import SHIELD_MODES, SHIELD_PRESETS
from safecav.scenarios import scenario_names


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def add_threads_option(parser: argparse.ArgumentParser, default_help: str) -> None:
    """--threads, on every command: torch threads of this process (results do not depend on
    them; fewer than the cores is faster when other processes keep the cores busy)."""
    parser.add_argument(
        "--threads", type=_positive_int, default=None, help=f"torch CPU threads ({default_help})"
    )


def _run_options(parser: argparse.ArgumentParser) -> None:
    """--comm / --no-comm and --shield of a command that can drive a trained run (their
    defaults come from the run with --checkpoint)."""
    parser.add_argument(
        "--no-comm", dest="comm", action="store_false", default=None, help="own sensing only"
    )
    parser.add_argument(
        "--comm", dest="comm", action="store_true", help="V2X on (default: the run's)"
    )
    parser.add_argument(
        "--shield",
        default=None,
        choices=SHIELD_MODES,
        help="CBF-QP safety shield mode (default: the run's with --checkpoint, else off)",
    )


def _sample_option(parser: argparse.ArgumentParser) -> None:
    """--sample of a command that can drive a trained run."""
    parser.add_argument(
        "--sample",
        action="store_true",
        help="a trained policy samples from its distribution over the safe set, draws seeded "
        "by --seed (default: its most likely safe action)",
    )


def _env_options(parser: argparse.ArgumentParser) -> None:
    """--set and --shield-preset, shared by every command that builds an env."""
    add_set_option(parser)
    parser.add_argument(
        "--shield-preset",
        default="safecav",
        choices=tuple(SHIELD_PRESETS),
        help="shield configuration to start from (default safecav)",
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="safecav", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="collision-free rate and mean return of a policy")
    ev.add_argument(
        "--scenario", default=None, choices=scenario_names(), help="default: the run's (checkpoint)"
    )
    ev.add_argument(
        "--policy", default=None, choices=policy_names(), help="built-in driver (default random)"
    )
    ev.add_argument(
        "--checkpoint", default=None, help="a trained policy: RUN_DIR or RUN_DIR/checkpoint.pt"
    )
    _sample_option(ev)
    ev.add_argument("--episodes", type=_positive_int, default=100)
    ev.add_argument(
        "--seed",
        type=int,
        default=TEST_SEED_BASE,
        help=f"test seed (default {TEST_SEED_BASE}; training seeds lie below it)",
    )
    ev.add_argument("--num-envs", type=_positive_int, default=64, help="parallel episodes")
    _run_options(ev)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument(
        "--save",
        action="store_true",
        help="also write the JSON result into the run folder's evaluations/ (--checkpoint)",
    )
    ev.add_argument(
        "--backend",
        default="embedded",
        help="simulator: embedded (default) or sumo (SUMO through libsumo, one episode at a "
        "time per process, same spawns as embedded with the same --num-envs and --seed)",
    )
    ev.add_argument(
        "--jobs", type=_positive_int, default=1, help="parallel processes (--backend sumo)"
    )
    ev.add_argument(
        "--ucv-model", default=None, help="SUMO car-following model of the UCVs: idm or krauss"
    )
    ev.add_argument(
        "--net",
        default=None,
        help="FILE.net.xml: run in this SUMO network instead of the generated one (it must "
        "hold the scenario's road map; with --routes the map is read from it; --backend sumo)",
    )
    ev.add_argument(
        "--routes",
        default=None,
        help="FILE.rou.xml: SUMO's own demand in the --net network instead of the scenario's "
        "spawns; the vehicles of --cav-type are the shielded agents (--backend sumo --net)",
    )
    ev.add_argument(
        "--cav-type",
        default=None,
        help="vType id of the agents in --routes (default cav)",
    )
    ev.add_argument(
        "--ucv-slots",
        type=_positive_int,
        default=None,
        help="most vehicles other than agents on the mapped roads at once (--routes; default 16)",
    )
    _env_options(ev)
    add_threads_option(ev, "default: the cores other processes leave free")
    ev.set_defaults(shield_preset=None)

    tr = sub.add_parser("train", help="train CMAA2C agents into a run folder")
    tr.add_argument("--scenario", default=None, choices=scenario_names(), help="required")
    tr.add_argument("--method", default=None, choices=tuple(METHODS), help="required")
    tr.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    tr.add_argument("--steps", type=_positive_int, default=None, help="environment transitions")
    tr.add_argument("--num-envs", type=_positive_int, default=None, help="parallel episodes")
    tr.add_argument("--no-comm", action="store_true", default=None)
    tr.add_argument("--out", default=None, help="run folder (default runs/SCENARIO-METHOD-sSEED)")
    tr.add_argument(
        "--resume",
        nargs="?",
        const="",
        default=None,
        metavar="RUN",
        help="continue the run in RUN (or --out) from its last checkpoint; it needs nothing "
        "else (--steps may extend it, --threads change the speed, not the result)",
    )
    _env_options(tr)
    tr.set_defaults(shield_preset=None)
    add_threads_option(tr, "default: the cores other processes leave free; in config.json")

    rd = sub.add_parser("render", help="top-down PNG of a scene, GIF or MP4 of an episode")
    rd.add_argument(
        "--scenario", default=None, choices=scenario_names(), help="default: the run's (checkpoint)"
    )
    rd.add_argument("--seed", type=int, default=None, help="episode seed")
    rd.add_argument(
        "--out",
        required=True,
        help="FILE.png (initial scene), FILE.gif or FILE.mp4 (an episode; MP4 needs ffmpeg)",
    )
    rd.add_argument(
        "--policy", default=None, choices=policy_names(), help="built-in driver (default keep-lane)"
    )
    rd.add_argument(
        "--checkpoint", default=None, help="drive a trained policy: RUN_DIR or its checkpoint.pt"
    )
    _sample_option(rd)
    _run_options(rd)
    rd.add_argument("--overwrite", action="store_true", help="replace an existing file")
    _env_options(rd)
    rd.set_defaults(shield_preset=None)
    add_threads_option(rd, "default: the cores other processes leave free")

    add_reproduce_parser(sub, _positive_int)
    add_compare_parser(sub)
    return p


def entry() -> int:
    """The `safecav` command: `main` in a process of its own, its long-lived objects out of the
    garbage collector's full scans (no 110-150 ms pauses over torch's imports; runtime.py)."""
    freeze_long_lived_objects()
    return main()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    keep_freed_memory()  # 1.1-1.2x faster training (safecav/runtime.py)
    try:
        if args.command == "evaluate":
            return evaluate_command(args)
        if args.command == "render":
            return render_command(args)
        if args.command == "train":
            return train_command(args)
        if args.command == "reproduce":
            return reproduce_main(args)
        if args.command == "compare":
            return compare_main(args)
    except (ConfigError, FileExistsError, ValueError, FloatingPointError) as err:
        print(f"safecav: error: {err}", file=sys.stderr)
        return 2
    except (TrainingInterrupted, HarnessInterrupted) as stop:
        print(f"safecav: {stop}", file=sys.stderr)
        return 128 + stop.signum  # the shell's convention for a process ended by a signal
    except KeyboardInterrupt:
        print(
            f"safecav: {args.command} interrupted; files already written stay as they were "
            "(a run folder keeps its last checkpoint: continue with safecav train --resume RUN)",
            file=sys.stderr,
        )
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())

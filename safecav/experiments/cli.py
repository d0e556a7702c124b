"""The `safecav` command line: train, evaluate, render, reproduce, compare."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from safecav.algo.cmaa2c import METHODS, TEST_SEED_BASE
from safecav.config import ConfigError
from safecav.experiments.overrides import add_set_option, split_overrides
from safecav.runtime import default_threads, keep_freed_memory, set_threads
from safecav.safety import SHIELD_PRESETS
from safecav.scenarios import SCENARIO_NAMES

POLICIES = ("random", "keep-lane", "aggressive", "idm-mobil")
SHIELD_MODES = ("off", "mask", "filter")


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
        "--scenario", default=None, choices=SCENARIO_NAMES, help="default: the run's (checkpoint)"
    )
    ev.add_argument(
        "--policy", default=None, choices=POLICIES, help="built-in driver (default random)"
    )
    ev.add_argument(
        "--checkpoint", default=None, help="a trained policy: RUN_DIR or RUN_DIR/checkpoint.pt"
    )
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
    tr.add_argument("--scenario", default=None, choices=SCENARIO_NAMES, help="required")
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
        "--scenario", default=None, choices=SCENARIO_NAMES, help="default: the run's (checkpoint)"
    )
    rd.add_argument("--seed", type=int, default=None, help="episode seed")
    rd.add_argument(
        "--out",
        required=True,
        help="FILE.png (initial scene), FILE.gif or FILE.mp4 (an episode; MP4 needs ffmpeg)",
    )
    rd.add_argument(
        "--policy", default=None, choices=POLICIES, help="built-in driver (default keep-lane)"
    )
    rd.add_argument(
        "--checkpoint", default=None, help="drive a trained policy: RUN_DIR or its checkpoint.pt"
    )
    _run_options(rd)
    rd.add_argument("--overwrite", action="store_true", help="replace an existing file")
    _env_options(rd)
    rd.set_defaults(shield_preset=None)
    add_threads_option(rd, "default: the cores other processes leave free")

    from safecav.experiments.reproduce import add_reproduce_parser

    add_reproduce_parser(sub, _positive_int)
    from safecav.experiments.compare import add_compare_parser

    add_compare_parser(sub)
    return p


def _train(args: argparse.Namespace) -> int:
    from safecav.algo.cmaa2c import method_config
    from safecav.experiments.train import read_config, train

    if args.resume:  # --resume RUN: everything comes from the run's config.json
        if args.out is not None and Path(args.out) != Path(args.resume):
            raise ConfigError(f"--resume {args.resume} and --out {args.out} name two folders")
        out = args.resume
        cfg = _resumed_config(args, read_config(Path(out)))
    else:
        for option, value in (("--scenario", args.scenario), ("--method", args.method)):
            if value is None:
                raise ConfigError(f"train needs {option} (or --resume RUN to continue a run)")
        seed = 0 if args.seed is None else args.seed
        overrides = {"scenario": args.scenario, "seed": seed, "comm": not args.no_comm}
        if args.steps is not None:
            overrides["total_steps"] = args.steps
        if args.num_envs is not None:
            overrides["num_envs"] = args.num_envs
        training, env = split_overrides(args.overrides, args.scenario, train=True)
        overrides.update(training, shield_preset=args.shield_preset or "safecav", env=env)
        overrides["threads"] = args.threads or default_threads()
        cfg = method_config(args.method, **overrides)
        out = args.out or f"runs/{args.scenario}-{args.method}-s{seed}"
    trainer = train(cfg, out, resume=args.resume is not None)
    print(f"trained {trainer.steps} transitions in {trainer.cycles} cycles; run folder {out}")
    return 0


def _resumed_config(args: argparse.Namespace, saved):
    """The run's own config for `train --resume RUN`, with --steps and --threads applied; any
    other option given must agree with the run (train names every key that differs)."""
    import dataclasses

    given = {
        "scenario": args.scenario,
        "method": args.method,
        "seed": args.seed,
        "num_envs": args.num_envs,
        "comm": None if args.no_comm is None else not args.no_comm,
        "shield_preset": args.shield_preset,
    }
    if args.overrides:
        training, env = split_overrides(args.overrides, saved.scenario, train=True)
        given.update(training)
        if env:
            given["env"] = {**saved.env, **env}
    changes = {key: value for key, value in given.items() if value is not None}
    if args.steps is not None:
        changes["total_steps"] = args.steps
    changes["threads"] = args.threads or default_threads()  # speed only, never the result
    return dataclasses.replace(saved, **changes)


def _policy(name: str, env, seed: int):
    from safecav.experiments.policies import aggressive_policy, keep_lane_policy, random_policy

    if name == "idm-mobil":
        from safecav.experiments.idm_mobil import idm_mobil_policy

        return idm_mobil_policy(env)
    if name == "keep-lane":
        return keep_lane_policy(env)
    if name == "aggressive":
        return aggressive_policy(env, seed)
    return random_policy(env, seed)


def _make_env(args: argparse.Namespace, num_envs: int):
    """The env of an evaluate / render command and the --set overrides it was built with."""
    import safecav

    _, overrides = split_overrides(args.overrides, args.scenario)
    overrides = {**getattr(args, "run_env", {}), **overrides}
    env = safecav.make(
        args.scenario,
        num_envs=num_envs,
        seed=args.seed,
        comm=not args.no_comm,
        shield=args.shield,
        shield_preset=args.shield_preset,
        **overrides,
    )
    return env, overrides


def _run_settings(args: argparse.Namespace, defaults: dict) -> list[str]:
    """Fill evaluate's / render's unset options from the run in --checkpoint (else from
    `defaults`); returns which settings came from the run, for the summary."""
    from_run: list[str] = []
    if args.checkpoint and args.policy is not None:
        raise ConfigError(
            f"--policy {args.policy} and --checkpoint {args.checkpoint} both name the policy "
            "to drive; give one"
        )
    if args.checkpoint:
        from safecav.experiments.train import check_test_seed, checkpoint_path, read_config

        args.checkpoint = str(checkpoint_path(args.checkpoint))
        cfg = read_config(Path(args.checkpoint))
        if args.seed is None:
            args.seed = TEST_SEED_BASE
        check_test_seed(args.checkpoint, cfg, args.seed)
        run = {
            "scenario": cfg.scenario,
            "shield": cfg.shield,
            "shield_preset": cfg.shield_preset,
            "comm": cfg.comm,
        }
        for key, value in run.items():
            if getattr(args, key) is None:
                setattr(args, key, value)
                from_run.append(key)
        if args.scenario == cfg.scenario and cfg.env:
            args.run_env = dict(cfg.env)  # the run's scenario settings; --set goes on top
            from_run.append("env")
    elif args.scenario is None:
        raise ConfigError(
            f"{args.command} needs --scenario (or --checkpoint RUN to take the run's)"
        )
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.no_comm = not args.comm
    return from_run


def _check_backend(args: argparse.Namespace) -> None:
    """Clear errors for the backend options (field and allowed values)."""
    from safecav.backends import BACKENDS

    if args.backend not in BACKENDS:
        raise ConfigError(f"--backend must be one of {', '.join(BACKENDS)}, got {args.backend!r}")
    if args.backend != "sumo":
        for option, value in (
            ("--jobs", args.jobs != 1),
            ("--ucv-model", args.ucv_model),
            ("--net", args.net),
        ):
            if value:
                raise ConfigError(f"{option} needs --backend sumo (got --backend {args.backend})")
    if args.routes is not None and args.net is None:
        raise ConfigError("--routes needs --net FILE.net.xml (the network the routes drive on)")
    for option, value in (("--cav-type", args.cav_type), ("--ucv-slots", args.ucv_slots)):
        if value is not None and args.routes is None:
            raise ConfigError(f"{option} needs --routes FILE.rou.xml")


def _evaluate_sumo(args: argparse.Namespace, overrides: dict):
    from safecav.backends.runner import evaluate_sumo, jobs_for
    from safecav.backends.sumo import SumoConfig
    from safecav.config import replace_checked

    sumo = SumoConfig()
    if args.ucv_model is not None:
        sumo = replace_checked(sumo, ucv_model=args.ucv_model)
    sumo.validate()
    network, routes = None, {}
    if args.routes is not None:
        from safecav.backends.routes import DEFAULT_UCV_SLOTS, check_routes_setup

        routes = dict(
            routes=args.routes,
            cav_type=args.cav_type or "cav",
            ucv_slots=args.ucv_slots or DEFAULT_UCV_SLOTS,
        )
        network = str(check_routes_setup(args.scenario, args.net, overrides=overrides, **routes))
    elif args.net is not None:
        from safecav.backends.usernet import check_user_network

        network = str(check_user_network(args.net, args.scenario, overrides))
    jobs = jobs_for(
        args.episodes,
        args.num_envs,
        scenario=args.scenario,
        seed=args.seed,
        policy=args.policy,
        checkpoint=args.checkpoint,
        comm=not args.no_comm,
        shield=args.shield,
        shield_preset=args.shield_preset,
        overrides=overrides,
        sumo=sumo,
        network=network,
        **routes,
    )
    return evaluate_sumo(jobs, args.jobs)


def _evaluate(args: argparse.Namespace) -> int:
    from safecav.experiments.evaluate import run_episodes

    _check_backend(args)
    if args.save and not args.checkpoint:
        raise ConfigError("--save writes into a run folder: it needs --checkpoint RUN")
    from_run = _run_settings(
        args,
        {
            "shield": "off",
            "shield_preset": "safecav",
            "comm": True,
            "seed": TEST_SEED_BASE,
            "policy": None if args.checkpoint else "random",
        },
    )
    set_threads(args.threads or default_threads())
    # Built first on either backend: it checks the scenario, --set keys and the checkpoint.
    env, overrides = _make_env(args, num_envs=min(args.num_envs, args.episodes))
    policy, policy_name = _driver(args, env)
    if args.backend == "sumo":
        result = _evaluate_sumo(args, overrides)
    else:
        result = run_episodes(env, policy, args.episodes)
    summary = result.summary()
    summary.update(
        policy=args.policy or "checkpoint",
        checkpoint=args.checkpoint,
        scenario=args.scenario,
        shield=args.shield,
        shield_preset=args.shield_preset,
        comm=not args.no_comm,
        seed=args.seed,
        backend=args.backend,
        from_run=from_run,
        overrides=overrides,
    )
    if args.save:
        summary["saved_to"] = str(_save_evaluation(args, summary))
    if args.json:
        print(json.dumps(summary))
    else:
        lo, hi = summary["collision_free_ci"]
        rlo, rhi = summary["return_ci"]
        comm = "off" if args.no_comm else "on"
        print(
            f"scenario {args.scenario}, policy {policy_name}, communication {comm}, "
            f"shield {args.shield} ({args.shield_preset} preset), "
            f"{summary['episodes']} episodes (seed {args.seed}), simulator {args.backend}"
        )
        if from_run:
            print(f"taken from the run {args.checkpoint}: {', '.join(from_run)}")
        print(
            f"collision-free rate {summary['collision_free_rate']:.3f} "
            f"(95% Wilson interval {lo:.3f}-{hi:.3f})"
        )
        print(f"mean return {summary['mean_return']:.1f} (95% interval {rlo:.1f}-{rhi:.1f})")
        print(f"CAVs standing (< 0.5 m/s) in {100 * summary['standing_share']:.1f}% of agent-steps")
        if args.shield != "off":
            print(
                f"safe-set exits {summary['safe_set_exits_per_1000_steps']:.2f} per 1000 "
                f"agent-steps ({summary['exit_onsets_per_1000_steps']:.2f} onsets; avoidable "
                f"{summary['avoidable_exits_per_1000_steps']:.2f}, "
                f"{summary['avoidable_onsets_per_1000_steps']:.2f} onsets), emergency stops in "
                f"{100 * summary['emergency_share']:.2f}% of them"
            )
        if args.save:
            print(f"saved to {summary['saved_to']}")
    return 0


def _driver(args: argparse.Namespace, env):
    """The policy of --checkpoint or --policy for `env`, and its name for the summary."""
    if args.checkpoint:
        from safecav.experiments.train import trained_policy

        return trained_policy(args.checkpoint, env, seed=args.seed), f"checkpoint {args.checkpoint}"
    return _policy(args.policy, env, args.seed), args.policy


def _save_evaluation(args: argparse.Namespace, summary: dict) -> Path:
    """Write `summary` into RUN/evaluations/ under a name of its settings, atomically and never
    over an earlier result (a second identical evaluation is refused, naming the file)."""
    from safecav.experiments.train import EVALUATIONS_DIR, atomic_write_bytes

    comm = "comm" if summary["comm"] else "nocomm"
    name = (
        f"{summary['scenario']}-shield-{summary['shield']}-{summary['shield_preset']}-{comm}-"
        f"{summary['backend']}-seed{summary['seed']}-{summary['episodes']}ep.json"
    )
    folder = Path(args.checkpoint) / EVALUATIONS_DIR
    folder.mkdir(exist_ok=True)
    path = folder / name
    try:
        atomic_write_bytes(path, json.dumps(summary, indent=2).encode(), overwrite=False)
    except FileExistsError:
        raise FileExistsError(
            f"{path} already holds this evaluation; move it away to evaluate again"
        ) from None
    return path


def _render(args: argparse.Namespace) -> int:
    from safecav.viz.scene import save_png
    from safecav.viz.video import save_video

    out = args.out
    suffix = Path(out).suffix.lower()
    if suffix not in (".png", ".gif", ".mp4"):
        raise ConfigError(f"--out must end in .png, .gif or .mp4, got {out!r}")
    if suffix == ".png" and (args.checkpoint or args.policy):
        raise ConfigError("--out FILE.png draws the initial scene: no policy drives it")
    _run_settings(
        args,
        {
            "shield": "off",
            "shield_preset": "safecav",
            "comm": True,
            "seed": 0,
            "policy": None if args.checkpoint else "keep-lane",
        },
    )
    set_threads(args.threads or default_threads())
    env, _ = _make_env(args, num_envs=1)
    obs, info = env.reset()
    if suffix == ".png":
        path = save_png(env, out, overwrite=args.overwrite)
    else:
        policy, _ = _driver(args, env)
        path = save_video(env, policy, out, overwrite=args.overwrite, obs=obs, info=info)
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from safecav.experiments.train import TrainingInterrupted

    args = _parser().parse_args(argv)
    keep_freed_memory()  # 1.1-1.2x faster training (safecav/runtime.py)
    try:
        if args.command == "evaluate":
            return _evaluate(args)
        if args.command == "render":
            return _render(args)
        if args.command == "train":
            return _train(args)
        if args.command == "reproduce":
            from safecav.experiments.reproduce import main as reproduce_main

            return reproduce_main(args)
        if args.command == "compare":
            from safecav.experiments.compare import compare_main

            return compare_main(args)
    except (ConfigError, FileExistsError, ValueError, FloatingPointError) as err:
        print(f"safecav: error: {err}", file=sys.stderr)
        return 2
    except TrainingInterrupted as stop:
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

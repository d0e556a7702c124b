"""The bodies of `safecav train`, `evaluate` and `render` (their options: cli.py).

evaluate and render drive a registered policy (`--policy`, safecav/policies) or a trained run
(`--checkpoint`), whose scenario, shield and communication settings fill the options not given.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from safecav.algo.config import method_config
from safecav.algo.runs import (
    EVALUATIONS_DIR,
    check_test_seed,
    checkpoint_path,
    read_config,
)
from safecav.backends import BACKENDS
from safecav.backends.routes import DEFAULT_UCV_SLOTS, check_routes_setup
from safecav.backends.sumo import SumoConfig
from safecav.backends.usernet import check_user_network
from safecav.config import ConfigError, replace_checked
from safecav.envs.factory import make
from safecav.experiments.evaluate import run_episodes
from safecav.experiments.evaluate_sumo import evaluate_sumo, jobs_for
from safecav.experiments.overrides import split_overrides
from safecav.experiments.train import train
from safecav.files import atomic_write_bytes
from safecav.policies import make_policy
from safecav.protocol import TEST_SEED_BASE
from safecav.runtime import default_threads, set_threads
from safecav.viz.scene import save_png
from safecav.viz.video import save_video


def train_command(args: argparse.Namespace) -> int:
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


def _make_env(args: argparse.Namespace, num_envs: int):
    """The env of an evaluate / render command and the --set overrides it was built with."""
    _, overrides = split_overrides(args.overrides, args.scenario)
    overrides = {**getattr(args, "run_env", {}), **overrides}
    env = make(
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
        # The run's scenario settings (--set goes on top), not its step mode: that is the
        # training's, chosen for its length (evaluate steps eagerly unless --set compile=true).
        run_env = {k: v for k, v in cfg.env.items() if k != "compile"}
        if args.scenario == cfg.scenario and run_env:
            args.run_env = run_env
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
    sumo = SumoConfig()
    if args.ucv_model is not None:
        sumo = replace_checked(sumo, ucv_model=args.ucv_model)
    sumo.validate()
    network, routes = None, {}
    if args.routes is not None:
        routes = dict(
            routes=args.routes,
            cav_type=args.cav_type or "cav",
            ucv_slots=args.ucv_slots or DEFAULT_UCV_SLOTS,
        )
        network = str(check_routes_setup(args.scenario, args.net, overrides=overrides, **routes))
    elif args.net is not None:
        network = str(check_user_network(args.net, args.scenario, overrides))
    jobs = jobs_for(
        args.episodes,
        args.num_envs,
        scenario=args.scenario,
        seed=args.seed,
        policy=args.policy,
        checkpoint=args.checkpoint,
        greedy=not args.sample,
        comm=not args.no_comm,
        shield=args.shield,
        shield_preset=args.shield_preset,
        overrides=overrides,
        sumo=sumo,
        network=network,
        **routes,
    )
    return evaluate_sumo(jobs, args.jobs)


def evaluate_command(args: argparse.Namespace) -> int:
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
        greedy=not args.sample,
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
    if args.sample and not args.checkpoint:
        raise ConfigError(
            "--sample draws from a trained policy's distribution: it needs --checkpoint RUN "
            f"(--policy {args.policy or 'the default'} is a fixed driver)"
        )
    if args.checkpoint:
        policy = make_policy(
            None, env, args.seed, checkpoint=args.checkpoint, greedy=not args.sample
        )
        return policy, f"checkpoint {args.checkpoint}" + (" (sampled)" if args.sample else "")
    return make_policy(args.policy, env, args.seed), args.policy


def _save_evaluation(args: argparse.Namespace, summary: dict) -> Path:
    """Write `summary` into RUN/evaluations/ under a name of its settings, atomically and never
    over an earlier result (a second identical evaluation is refused, naming the file)."""
    comm = "comm" if summary["comm"] else "nocomm"
    name = (
        f"{summary['scenario']}-shield-{summary['shield']}-{summary['shield_preset']}-{comm}-"
        f"{summary['backend']}-seed{summary['seed']}-{summary['episodes']}ep"
        f"{'' if summary['greedy'] else '-sampled'}.json"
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


def render_command(args: argparse.Namespace) -> int:
    out = args.out
    suffix = Path(out).suffix.lower()
    if suffix not in (".png", ".gif", ".mp4"):
        raise ConfigError(f"--out must end in .png, .gif or .mp4, got {out!r}")
    if suffix == ".png" and (args.checkpoint or args.policy or args.sample):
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


__all__ = ["evaluate_command", "render_command", "train_command"]

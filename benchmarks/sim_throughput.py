"""Simulator throughput: safecav's batched simulator against highway-env, in one run.

Measures simulated vehicle-seconds per wall-clock second (vehicles in the scene times simulated
time, per second of wall time) of

- highway-env `highway-v0` with 10 vehicles, 3 of them controlled (MultiAgentAction of
  DiscreteMetaAction, MultiAgentObservation of Kinematics), random actions, no rendering;
- safecav `highway-hard` (10 vehicles) and `highway` (5 vehicles) at B = 1, 64, 512 parallel
  episodes, random actions drawn from info["available_actions"] (sampling is timed too),

plus the memory of a `highway-hard` state at B = 4096. Prints a table and writes it into the
"Simulator throughput" section of docs/benchmarks.md.

    python benchmarks/sim_throughput.py            # full run, writes docs/benchmarks.md
    python benchmarks/sim_throughput.py --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import time
from dataclasses import dataclass

import torch

import safecav

try:  # run as a script, benchmarks/ is on sys.path
    from _report import write_section
except ImportError:  # run as a module from the repository root
    from benchmarks._report import write_section

SECTION = "sim_throughput"
COMMAND = "python benchmarks/sim_throughput.py"
BATCH_SIZES = (1, 64, 512)
SAFECAV_SCENARIOS = ("highway-hard", "highway")
MEMORY_BATCH = 4096
MEMORY_GOAL = 200e6  # [bytes]
RATIO_GOAL = 100.0  # safecav at B = 512 over highway-env, vehicle-s per s [-]
HIGHWAY_ENV_CONFIG = {
    "controlled_vehicles": 3,
    "vehicles_count": 7,  # uncontrolled ones: 10 vehicles in all
    "action": {"type": "MultiAgentAction", "action_config": {"type": "DiscreteMetaAction"}},
    "observation": {
        "type": "MultiAgentObservation",
        "observation_config": {"type": "Kinematics"},
    },
    "duration": 1000,  # [s] so that episodes end only on a crash of the first agent
}


@dataclass(frozen=True)
class Result:
    """One measured configuration."""

    simulator: str
    """"safecav" or "highway-env"."""
    scenario: str
    """Scenario / environment id."""
    batch: int
    """Parallel episodes B [-]."""
    threads: int
    """torch intra-op threads during the measurement [-]."""
    vehicles: float
    """Vehicles per episode (mean over timed steps for highway-env) [-]."""
    sim_dt: float
    """Simulated time per step [s]."""
    steps: int
    """Timed steps [-]."""
    wall: float
    """Wall-clock time of the timed steps [s]."""
    alive: float
    """Mean fraction of vehicle slots in the scene during the timed steps [-]."""
    finished: int
    """Episodes that ended (and were reset) during the timed steps [-]."""

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall

    @property
    def veh_s_per_s(self) -> float:
        """Simulated vehicle-seconds per wall-clock second [-]."""
        return self.steps * self.batch * self.vehicles * self.sim_dt / self.wall


def sample_actions(avail: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Uniform random action among the available ones: avail [B, A, K] bool -> [B, A] long."""
    b, a, k = avail.shape
    return torch.multinomial(avail.reshape(b * a, k).float(), 1, generator=gen).reshape(b, a)


def time_safecav(
    scenario: str, batch: int, window: float, warmup: float, threads: int, seed: int = 0
) -> Result:
    """Random-action rollout of `batch` episodes, timed over a wall-clock `window` [s]."""
    env = safecav.make(scenario, num_envs=batch, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    _, info = env.reset(seed=seed)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        t0, n = time.perf_counter(), 0
        while n < 2 or time.perf_counter() - t0 < warmup:
            _, _, _, _, _, info = env.step(sample_actions(info["available_actions"], gen))
            n += 1
        alive = torch.zeros((), dtype=torch.long)
        finished = torch.zeros((), dtype=torch.long)
        steps = 0
        t0 = time.perf_counter()
        while True:
            actions = sample_actions(info["available_actions"], gen)
            _, _, _, term, trunc, info = env.step(actions)
            # two tiny reductions per step, no sync on CPU: negligible next to a step
            alive += env.state.alive.sum()
            finished += (term | trunc).sum()
            steps += 1
            wall = time.perf_counter() - t0
            if wall >= window:
                break
    finally:
        torch.set_num_threads(previous)
    return Result(
        simulator="safecav",
        scenario=scenario,
        batch=batch,
        threads=threads,
        vehicles=float(env.num_vehicles),
        sim_dt=float(env.config.dt),
        steps=steps,
        wall=wall,
        alive=float(alive) / (steps * batch * env.num_vehicles),
        finished=int(finished),
    )


def highway_env_defaults() -> dict[str, object]:
    """The installed highway-v0's defaults this benchmark relies on."""
    from highway_env.envs.highway_env import HighwayEnv

    cfg = HighwayEnv.default_config()
    keys = (
        "simulation_frequency",
        "policy_frequency",
        "lanes_count",
        "vehicles_count",
        "controlled_vehicles",
        "duration",
        "other_vehicles_type",
    )
    return {k: cfg[k] for k in keys}


def time_highway_env(steps: int, warmup: int, seed: int = 0) -> tuple[Result, dict[str, object]]:
    """Random-action rollout of highway-v0 for a fixed number of timed steps."""
    import gymnasium
    import highway_env  # noqa: F401

    env = gymnasium.make("highway-v0", config=HIGHWAY_ENV_CONFIG, render_mode=None)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    raw = env.unwrapped
    cfg = {k: raw.config[k] for k in ("simulation_frequency", "policy_frequency", "lanes_count")}
    sim_dt = 1.0 / raw.config["policy_frequency"]

    def one_step() -> tuple[int, int]:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        count = len(raw.road.vehicles)
        if term or trunc:
            env.reset()
        return count, int(term or trunc)

    for _ in range(warmup):
        one_step()
    vehicles, finished = 0, 0
    t0 = time.perf_counter()
    for _ in range(steps):
        count, done = one_step()
        vehicles += count
        finished += done
    wall = time.perf_counter() - t0
    env.close()
    result = Result(
        simulator="highway-env",
        scenario="highway-v0",
        batch=1,
        threads=1,
        vehicles=vehicles / steps,
        sim_dt=sim_dt,
        steps=steps,
        wall=wall,
        alive=1.0,
        finished=finished,
    )
    return result, cfg


def safecav_substeps() -> int:
    """Physics sub-steps per decision step of the benchmarked scenarios [-]."""
    return int(safecav.make(SAFECAV_SCENARIOS[0], num_envs=1).config.substeps)


def measure_memory(scenario: str, batch: int) -> dict[str, float]:
    """State size and peak-RSS growth of building (make + reset) a `batch`-lane env."""
    # a 1-lane env first, so that torch's one-time start-up is not counted as the env's
    safecav.make(scenario, num_envs=1, seed=0).reset(seed=0)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # [KiB] on Linux
    env = safecav.make(scenario, num_envs=batch, seed=0)
    env.reset(seed=0)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {"state_bytes": float(env.state.nbytes()), "peak_rss_growth": 1024.0 * (after - before)}
    del env
    return out


def machine_info() -> dict[str, str]:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import gymnasium
    import highway_env

    return {
        "cpu": cpu,
        "cores": f"{os.cpu_count()} logical ({len(os.sched_getaffinity(0))} usable)",
        "python": platform.python_version(),
        "torch": torch.__version__,
        "safecav": safecav.__version__,
        "highway-env": getattr(highway_env, "__version__", None) or _dist_version("highway-env"),
        "gymnasium": gymnasium.__version__,
    }


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def format_table(results: list[Result], reference: Result) -> str:
    head = (
        "| simulator | scenario | B | threads | vehicles / episode | sim s / step | steps | "
        "wall s | steps / s | vehicle-s / s | x highway-env | in scene | episodes ended |\n"
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    )
    rows = [head]
    for r in results:
        rows.append(
            f"| {r.simulator} | {r.scenario} | {r.batch} | {r.threads} | {r.vehicles:.1f} | "
            f"{r.sim_dt:g} | {r.steps} | {r.wall:.2f} | {r.steps_per_s:,.1f} | "
            f"{r.veh_s_per_s:,.0f} | {r.veh_s_per_s / reference.veh_s_per_s:.2f} | "
            f"{100 * r.alive:.0f}% | {r.finished} |"
        )
    return "\n".join(rows)


def report(
    results: list[Result],
    reference: Result,
    he_cfg: dict[str, object],
    he_defaults: dict[str, object],
    memory: dict[str, float],
    machine: dict[str, str],
    load: tuple[float, float],
    substeps: int,
    args: argparse.Namespace,
) -> str:
    table = format_table(results, reference)
    ours = [r for r in results if r.simulator == "safecav"]
    ratios = {
        r.threads: r.veh_s_per_s / reference.veh_s_per_s
        for r in ours
        if r.scenario == "highway-hard" and r.batch == 512
    }
    threads = torch.get_num_threads()
    ratio = ratios.get(threads, float("nan"))
    verdict = "met" if ratio >= RATIO_GOAL else "not met"
    others = "".join(f"; with {n} thread(s): {x:.2f}x" for n, x in ratios.items() if n != threads)
    mem_ok = "met" if memory["state_bytes"] < MEMORY_GOAL else "not met"
    lines = [
        "## Simulator throughput",
        "",
        f"Command: `{COMMAND}`"
        + (" (`--quick`)" if args.quick else "")
        + f"; run {time.strftime('%Y-%m-%d %H:%M %Z')}.",
        "",
        f"Machine: {machine['cpu']}, {machine['cores']} cores; Python {machine['python']}, "
        f"torch {machine['torch']}, safecav {machine['safecav']}, highway-env "
        f"{machine['highway-env']}, gymnasium {machine['gymnasium']}. 1-minute load average "
        f"{load[0]:.2f} before and {load[1]:.2f} after the run (other processes share the "
        "cores when it is above zero, so the figures are then lower bounds).",
        "",
        "Vehicle-seconds per second = steps x B x vehicles per episode x simulated seconds per "
        "step / wall seconds. safecav counts every vehicle slot of an episode, including "
        "vehicles that have already left the scene (the `in scene` column gives the share "
        "still there); highway-env counts `len(env.unwrapped.road.vehicles)` each step. "
        'Random actions in both; safecav samples them from `info["available_actions"]` with '
        "a seeded `torch.Generator` inside the timed loop, and both reset finished episodes "
        "inside the timed loop.",
        "",
        f"highway-env `highway-v0`: controlled_vehicles 3, vehicles_count 7, MultiAgentAction "
        f"(DiscreteMetaAction), MultiAgentObservation (Kinematics), duration 1000 s, no "
        f"rendering; simulation_frequency {he_cfg['simulation_frequency']} Hz, "
        f"policy_frequency {he_cfg['policy_frequency']} Hz (defaults of the installed version: "
        f"{', '.join(f'{k} {v}' for k, v in he_defaults.items())}), so one step simulates "
        f"{reference.sim_dt:g} s in {int(he_cfg['simulation_frequency'])} sub-steps. "
        f"Timed: {reference.steps} steps after {args.he_warmup} warm-up steps. "
        f"safecav: decision step {ours[0].sim_dt:g} s in {substeps} physics sub-steps "
        f"({substeps / ours[0].sim_dt:g} physics steps per simulated second, against "
        f"highway-env's {he_cfg['simulation_frequency']}); each configuration warms up for "
        f"{args.warmup:g} s, then is timed over a {args.window:g} s window. Random actions "
        "end episodes early (a CAV collides), so the in-place resets are a real part of the "
        "cost (`episodes ended`).",
        "",
        table,
        "",
        f"Goal: safecav `highway-hard` at B = 512 ({threads} threads) at least "
        f"{RATIO_GOAL:.0f}x highway-env's vehicle-seconds per second: measured {ratio:.2f}x, "
        f"{verdict}{others}.",
        "",
        f"Memory: `env.state.nbytes()` of `highway-hard` at B = {MEMORY_BATCH} is "
        f"{memory['state_bytes'] / 1e6:.2f} MB (goal under {MEMORY_GOAL / 1e6:.0f} MB: {mem_ok}); "
        f"building it (make + reset, after a 1-lane env absorbed torch's start-up) grew the "
        f"process's peak RSS by "
        f"{memory['peak_rss_growth'] / 1e6:.1f} MB (`resource.getrusage` ru_maxrss).",
    ]
    if args.note:
        lines += ["", f"Note: {args.note}"]
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short smoke run; prints, writes nothing")
    ap.add_argument("--window", type=float, default=None, help="timed window per config [s]")
    ap.add_argument("--warmup", type=float, default=None, help="warm-up per config [s]")
    ap.add_argument("--he-steps", type=int, default=None, help="timed highway-env steps")
    ap.add_argument("--he-warmup", type=int, default=None, help="highway-env warm-up steps")
    ap.add_argument("--no-single-thread", action="store_true", help="skip the 1-thread runs")
    ap.add_argument("--no-write", action="store_true", help="do not write docs/benchmarks.md")
    ap.add_argument("--note", default="", help="free text appended to the docs section")
    args = ap.parse_args(argv)
    quick = args.quick
    defaults = {
        "window": 1.0 if quick else 5.0,
        "warmup": 0.3 if quick else 1.0,
        "he_steps": 10 if quick else 150,
        "he_warmup": 2 if quick else 5,
    }
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.window <= 0 or args.warmup < 0:
        raise ValueError("--window must be positive and --warmup non-negative [s]")
    if args.he_steps < 1 or args.he_warmup < 0:
        raise ValueError("--he-steps must be at least 1 and --he-warmup non-negative")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    load_before = os.getloadavg()[0]
    threads = torch.get_num_threads()
    # first, while the process's peak RSS is still small, so that its growth is meaningful
    memory = measure_memory("highway-hard", MEMORY_BATCH)
    reference, he_cfg = time_highway_env(args.he_steps, args.he_warmup)
    print(f"highway-env: {reference.veh_s_per_s:,.0f} vehicle-s/s", flush=True)
    thread_counts = [threads] if args.no_single_thread or threads == 1 else [threads, 1]
    results = [reference]
    for scenario in SAFECAV_SCENARIOS:
        for batch in BATCH_SIZES:
            for n in thread_counts:
                r = time_safecav(scenario, batch, args.window, args.warmup, n)
                results.append(r)
                print(
                    f"safecav {scenario} B={batch} threads={n}: {r.veh_s_per_s:,.0f} vehicle-s/s "
                    f"({r.veh_s_per_s / reference.veh_s_per_s:.2f}x)",
                    flush=True,
                )
    text = report(
        results,
        reference,
        he_cfg,
        highway_env_defaults(),
        memory,
        machine_info(),
        (load_before, os.getloadavg()[0]),
        safecav_substeps(),
        args,
    )
    print()
    print(text)
    if not (args.quick or args.no_write):
        print(f"\nwrote {write_section(SECTION, text)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Simulator throughput: safecav's batched simulator against highway-env and SUMO, in one run.

Measures simulated vehicle-seconds per wall-clock second (vehicles in the scene times simulated
time, per second of wall time) of

- highway-env `highway-v0` with 10 vehicles, 3 of them controlled (MultiAgentAction of
  DiscreteMetaAction, MultiAgentObservation of Kinematics), random actions, no rendering;
- SUMO through libsumo (pip packages `eclipse-sumo` and `libsumo`): 10 vehicles on a straight
  3-lane road, 0.1 s steps, every vehicle's position and speed read every step;
- safecav `highway-hard` (10 vehicles) at B = 1, 64, 512, 4096 parallel episodes, eager and
  compiled (`compile=True`, torch.compile of the step; compile time reported), and `highway`
  (5 vehicles) eager; random actions drawn from info["available_actions"] (sampling is timed
  too);

plus aten ops per step from torch.profiler (load-independent, unlike the times) with a
breakdown by part of the step, a scaling table over vehicles per episode (10, 20, 50: a
`highway-hard` variant with more lanes and UCVs) and over B, and the memory of a
`highway-hard` state at B = 4096. Prints the tables and writes them into the "Simulator
throughput" section of docs/benchmarks.md.

    python benchmarks/sim_throughput.py            # full run, writes docs/benchmarks.md
    python benchmarks/sim_throughput.py --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse
import collections
import math
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import torch

import safecav

try:  # run as a script, benchmarks/ is on sys.path
    from _report import add_malloc_option, command_line, set_malloc, write_section
except ImportError:  # run as a module from the repository root
    from benchmarks._report import (
        add_malloc_option,
        command_line,
        set_malloc,
        write_section,
    )

SECTION = "sim_throughput"
BATCH_SIZES = (1, 64, 512, 4096)
MODES = ("eager", "compiled")
MAIN_SCENARIO = "highway-hard"
SMALL_SCENARIO = "highway"
MEMORY_BATCH = 4096
MEMORY_GOAL = 200e6  # [bytes]
HIGHWAY_ENV_GOAL = 500.0  # safecav at B = 512 over highway-env, vehicle-s per s [-]
SUMO_GOAL = 3.0  # safecav at B = 512 over SUMO, vehicle-s per s [-]
OPS_GOAL = 300  # aten ops per step on the eager path [-]
BEFORE_VEH_S_PER_S = 26_512.0
"""safecav `highway-hard` at B = 512, 2 threads, before issue 10 (this section's run of
2026-12-13, commit c53ae59: 51.8 steps/s) [vehicle-s / s]."""
SPEEDUP_GOAL = 10.0  # over BEFORE_VEH_S_PER_S [-]
SCALING = {
    10: {},
    20: {"num_ucvs": 14, "num_lanes": 4, "rows": 5},
    50: {"num_ucvs": 44, "num_lanes": 5, "rows": 10},
}
"""Vehicles per episode -> overrides of `highway-hard` (5 CAVs and the HAZV in all; more lanes
and spawn rows hold the extra UCVs)."""
SCALING_BATCHES = (64, 512)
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
SUMO_VEHICLES = 10
SUMO_STEP = 0.1  # [s]
SUMO_ROAD = 5000.0  # [m] long enough that no vehicle leaves during the timed steps
PARTS = ("observe", "knowledge", "physics", "controls", "spawn")
"""Parts of the step counted separately in the eager op breakdown."""


@dataclass(frozen=True)
class Result:
    """One measured configuration."""

    simulator: str
    """"safecav", "highway-env" or "SUMO"."""
    scenario: str
    """Scenario / environment id."""
    mode: str
    """safecav: "eager" or "compiled"; "-" for the others."""
    batch: int
    """Parallel episodes B [-]."""
    threads: int
    """torch intra-op threads during the measurement [-]."""
    vehicles: float
    """Vehicles per episode (mean over timed steps for highway-env and SUMO) [-]."""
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
    setup: float = math.nan
    """Wall time of building the env, the first reset and the first two steps [s] (includes
    torch.compile's compilation in compiled mode)."""

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall

    @property
    def ms_per_step(self) -> float:
        return 1000.0 * self.wall / self.steps

    @property
    def veh_s_per_s(self) -> float:
        """Simulated vehicle-seconds per wall-clock second [-]."""
        return self.steps * self.batch * self.vehicles * self.sim_dt / self.wall


def sample_actions(avail: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Uniform random action among the available ones: avail [B, A, K] bool -> [B, A] long."""
    b, a, k = avail.shape
    return torch.multinomial(avail.reshape(b * a, k).float(), 1, generator=gen).reshape(b, a)


def make_env(scenario: str, batch: int, mode: str, seed: int = 0, **overrides):
    """safecav env in `mode` ("eager" or "compiled")."""
    if mode == "compiled":
        overrides["compile"] = True
    return safecav.make(scenario, num_envs=batch, seed=seed, **overrides)


def time_safecav(
    scenario: str,
    batch: int,
    window: float,
    warmup: float,
    threads: int,
    mode: str = "eager",
    seed: int = 0,
    **overrides,
) -> Result:
    """Random-action rollout of `batch` episodes, timed over a wall-clock `window` [s]."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        t_setup = time.perf_counter()
        env = make_env(scenario, batch, mode, seed, **overrides)
        gen = torch.Generator().manual_seed(seed)
        _, info = env.reset(seed=seed)
        for _ in range(2):  # compiles in compiled mode
            _, _, _, _, _, info = env.step(sample_actions(info["available_actions"], gen))
        setup = time.perf_counter() - t_setup
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < warmup:
            _, _, _, _, _, info = env.step(sample_actions(info["available_actions"], gen))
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
        scenario=scenario + _variant(overrides),
        mode=mode,
        batch=batch,
        threads=threads,
        vehicles=float(env.num_vehicles),
        sim_dt=float(env.config.dt),
        steps=steps,
        wall=wall,
        alive=float(alive) / (steps * batch * env.num_vehicles),
        finished=int(finished),
        setup=setup,
    )


def _variant(overrides: dict) -> str:
    return "".join(f" {k}={v}" for k, v in sorted(overrides.items()))


def count_ops(
    scenario: str, batch: int, mode: str, steps: int = 10, seed: int = 0, **overrides
) -> dict[str, float]:
    """aten ops per `env.step` from torch.profiler, with a breakdown by part (eager mode).

    Every `aten::` event the profiler records inside a step is counted (nested ones too, e.g.
    `aten::to` and the `aten::_to_copy` it calls), and attributed to the innermost part of
    `PARTS` it ran in; "total" is the whole step, "rest" what lies outside the parts. The
    action sampling between steps is not counted. The count does not depend on the machine's
    load, so it is the figure to compare across runs.
    """
    from torch.profiler import ProfilerActivity, profile, record_function

    import safecav.envs.batched as batched

    env = make_env(scenario, batch, mode, seed, **overrides)
    patched: list[tuple[object, str, object]] = []

    def wrap(owner: object, name: str, label: str) -> None:
        original = getattr(owner, name)

        def labelled(*args, **kwargs):
            with record_function(label):
                return original(*args, **kwargs)

        patched.append((owner, name, original))
        setattr(owner, name, labelled)

    if mode == "eager":
        wrap(batched, "observe", "observe")
        wrap(batched, "knowledge", "knowledge")
        wrap(batched, "physics_step", "physics")
        wrap(env, "_controls", "controls")
        wrap(env, "_spawn", "spawn")
    try:
        gen = torch.Generator().manual_seed(seed)
        _, info = env.reset(seed=seed)
        for _ in range(3):
            _, _, _, _, _, info = env.step(sample_actions(info["available_actions"], gen))
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                actions = sample_actions(info["available_actions"], gen)
                with record_function("step"):
                    _, _, _, _, _, info = env.step(actions)
    finally:
        for owner, name, original in reversed(patched):
            if owner is env:
                delattr(env, name)
            else:
                setattr(owner, name, original)
    events = prof.events()
    labels = set(PARTS) | {"step"}
    spans = sorted(
        (e.time_range.start, e.time_range.end, e.name) for e in events if e.name in labels
    )
    counts: collections.Counter[str] = collections.Counter()
    for e in events:
        if not e.name.startswith("aten::"):
            continue
        t = e.time_range.start
        inner = None
        for start, end, name in spans:
            if start <= t <= end and (inner is None or end - start < inner[1] - inner[0]):
                inner = (start, end, name)
        if inner is not None:
            counts[inner[2]] += 1
    out = {part: counts[part] / steps for part in PARTS if mode == "eager"}
    out["rest"] = counts["step"] / steps
    out["total"] = sum(counts.values()) / steps
    return out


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
        mode="-",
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


def _sumo_scene(folder: str) -> list[str]:
    """Write a straight 3-lane road and 10 vehicles into `folder`; returns SUMO's arguments."""
    import sumo

    bin_dir = os.path.join(sumo.SUMO_HOME, "bin")
    nodes, edges, net = (os.path.join(folder, f) for f in ("n.nod.xml", "e.edg.xml", "net.xml"))
    routes = os.path.join(folder, "r.rou.xml")
    with open(nodes, "w", encoding="utf-8") as f:
        f.write(f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{SUMO_ROAD}" y="0"/></nodes>')
    with open(edges, "w", encoding="utf-8") as f:
        f.write('<edges><edge id="road" from="a" to="b" numLanes="3" speed="33.0"/></edges>')
    subprocess.run(
        [os.path.join(bin_dir, "netconvert"), "-n", nodes, "-e", edges, "-o", net, "-W"],
        check=True,
        capture_output=True,
    )
    cars = "".join(
        f'<vehicle id="v{i}" type="car" route="r" depart="0" departLane="{i % 3}" '
        f'departPos="{200 + 25 * (i // 3)}" departSpeed="22"/>'
        for i in range(SUMO_VEHICLES)
    )
    with open(routes, "w", encoding="utf-8") as f:
        f.write(
            '<routes><vType id="car" length="4.8" width="2.0" maxSpeed="33"/>'
            f'<route id="r" edges="road"/>{cars}</routes>'
        )
    return [
        os.path.join(bin_dir, "sumo"),
        "-n",
        net,
        "-r",
        routes,
        "--step-length",
        str(SUMO_STEP),
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--seed",
        "0",
    ]


def time_sumo(steps: int, warmup: int) -> Result | None:
    """libsumo rollout: positions and speeds of every vehicle read each step (None without
    libsumo)."""
    try:
        import libsumo
    except ImportError:
        return None
    folder = tempfile.mkdtemp(prefix="safecav-sumo-")
    try:
        args = _sumo_scene(folder)
        libsumo.start(args)
        vehicle = libsumo.vehicle

        def one_step() -> int:
            libsumo.simulationStep()
            ids = vehicle.getIDList()
            for vid in ids:
                vehicle.getPosition(vid)
                vehicle.getSpeed(vid)
            return len(ids)

        for _ in range(warmup):
            one_step()
        count = 0
        t0 = time.perf_counter()
        for _ in range(steps):
            count += one_step()
        wall = time.perf_counter() - t0
        libsumo.close()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return Result(
        simulator="SUMO",
        scenario="3-lane road (libsumo)",
        mode="-",
        batch=1,
        threads=1,
        vehicles=count / steps,
        sim_dt=SUMO_STEP,
        steps=steps,
        wall=wall,
        alive=1.0,
        finished=0,
    )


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
        "sumo": _dist_version("eclipse-sumo"),
        "libsumo": _dist_version("libsumo"),
    }


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def format_table(results: list[Result], reference: Result, sumo: Result | None) -> str:
    head = (
        "| simulator | scenario | mode | B | threads | vehicles / episode | sim s / step | "
        "steps | wall s | ms / step | vehicle-s / s | x highway-env | x SUMO | in scene | "
        "episodes ended | setup s |\n"
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | "
        "---: | ---: | ---: | ---: |"
    )
    rows = [head]
    for r in results:
        x_sumo = f"{r.veh_s_per_s / sumo.veh_s_per_s:.2f}" if sumo else "-"
        setup = "-" if math.isnan(r.setup) else f"{r.setup:.1f}"
        rows.append(
            f"| {r.simulator} | {r.scenario} | {r.mode} | {r.batch} | {r.threads} | "
            f"{r.vehicles:.1f} | {r.sim_dt:g} | {r.steps} | {r.wall:.2f} | {r.ms_per_step:.2f} | "
            f"{r.veh_s_per_s:,.0f} | {r.veh_s_per_s / reference.veh_s_per_s:.1f} | {x_sumo} | "
            f"{100 * r.alive:.0f}% | {r.finished} | {setup} |"
        )
    return "\n".join(rows)


def format_ops(ops: dict[str, dict[str, float]]) -> str:
    """Ops table: one column per measured mode."""
    modes = list(ops)
    rows = [
        "| part | " + " | ".join(f"aten ops / step, {m}" for m in modes) + " |",
        "| --- | " + " | ".join("---:" for _ in modes) + " |",
    ]
    for part in (*PARTS, "rest", "total"):
        cells = [f"{ops[m][part]:,.0f}" if part in ops[m] else "-" for m in modes]
        rows.append(f"| {part} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def format_scaling(scaling: list[Result], base: float) -> str:
    rows = [
        "| vehicles / episode | overrides of highway-hard | mode | B | ms / step | "
        "vehicle-s / s | steps / s x B (episode-steps / s) | vs 10 vehicles at B = 512 before |",
        "| ---: | --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in scaling:
        variant = r.scenario.removeprefix(MAIN_SCENARIO).strip() or "-"
        rows.append(
            f"| {r.vehicles:.0f} | {variant} | {r.mode} | {r.batch} | {r.ms_per_step:.2f} | "
            f"{r.veh_s_per_s:,.0f} | {r.steps_per_s * r.batch:,.0f} | "
            f"{r.steps_per_s * r.batch / base:.2f} |"
        )
    return "\n".join(rows)


def report(
    results: list[Result],
    reference: Result,
    sumo: Result | None,
    scaling: list[Result],
    ops: dict[str, dict[str, float]],
    he_cfg: dict[str, object],
    he_defaults: dict[str, object],
    memory: dict[str, float],
    machine: dict[str, str],
    load: tuple[float, float],
    substeps: int,
    args: argparse.Namespace,
) -> str:
    threads = torch.get_num_threads()
    ours = [r for r in results if r.simulator == "safecav"]
    at512 = {
        r.mode: r
        for r in ours
        if r.scenario == MAIN_SCENARIO and r.batch == 512 and r.threads == threads
    }
    best = max(at512.values(), key=lambda r: r.veh_s_per_s) if at512 else None
    mem_ok = "met" if memory["state_bytes"] < MEMORY_GOAL else "not met"
    sumo_text = (
        f"SUMO {machine['sumo']} through libsumo {machine['libsumo']}: a straight "
        f"{SUMO_ROAD:g} m 3-lane road, {SUMO_VEHICLES} vehicles inserted at t = 0 (default "
        f"Krauss car-following and LC2013 lane changing), {SUMO_STEP:g} s steps, each vehicle's "
        f"position and speed read every step; timed {sumo.steps} steps after {args.he_warmup} "
        "warm-up steps."
        if sumo
        else "SUMO: libsumo is not installed (`pip install -c constraints.txt eclipse-sumo "
        "libsumo`), so its column is empty."
    )
    goals = []
    if best is not None:
        x_he = best.veh_s_per_s / reference.veh_s_per_s
        x_before = best.veh_s_per_s / BEFORE_VEH_S_PER_S
        goals.append(
            f"- {SPEEDUP_GOAL:g}x the vehicle-seconds per second of before this change "
            f"({BEFORE_VEH_S_PER_S:,.0f} at B = 512, 2 threads, on a quiet machine): measured "
            f"{x_before:.2f}x ({best.mode}), {'met' if x_before >= SPEEDUP_GOAL else 'not met'}."
        )
        goals.append(
            f"- {HIGHWAY_ENV_GOAL:g}x highway-env side by side: {x_he:.1f}x, "
            f"{'met' if x_he >= HIGHWAY_ENV_GOAL else 'not met'}."
        )
        if sumo:
            x_sumo = best.veh_s_per_s / sumo.veh_s_per_s
            goals.append(
                f"- {SUMO_GOAL:g}x SUMO side by side: {x_sumo:.2f}x, "
                f"{'met' if x_sumo >= SUMO_GOAL else 'not met'}."
            )
    if "eager" in ops:
        total = ops["eager"]["total"]
        goals.append(
            f"- at most {OPS_GOAL} aten ops per step on the eager path, or one compiled graph: "
            f"eager {total:,.0f} ops ({'met' if total <= OPS_GOAL else 'not met'}); compiled "
            "(no shield), the fixed-shape step is one graph, with the action checks and the "
            "gathers of the finished lanes' final states (data-dependent shapes) around it"
            + (
                f": {ops['compiled']['total']:,.0f} ops per step in all (met)."
                if "compiled" in ops
                else "."
            )
        )
    lines = [
        "## Simulator throughput",
        "",
        f"Command: `{command_line()}`"
        + (" (the note is at the end)" if args.note else "")
        + f"; run {time.strftime('%Y-%m-%d %H:%M %Z')}.",
        "",
        f"Machine: {machine['cpu']}, {machine['cores']} cores; Python {machine['python']}, "
        f"torch {machine['torch']}, safecav {machine['safecav']}, highway-env "
        f"{machine['highway-env']}, gymnasium {machine['gymnasium']}, eclipse-sumo "
        f"{machine['sumo']}, libsumo {machine['libsumo']}. 1-minute load average "
        f"{load[0]:.2f} before and {load[1]:.2f} after the run on {os.cpu_count()} cores "
        "(other processes share the cores when it is above zero, so the times are then lower "
        "bounds and noisy; the op counts do not depend on the load). " + args.memory_note,
        "",
        "Vehicle-seconds per second = steps x B x vehicles per episode x simulated seconds per "
        "step / wall seconds. safecav counts every vehicle slot of an episode, including "
        "vehicles that have already left the scene (the `in scene` column gives the share "
        "still there); highway-env counts `len(env.unwrapped.road.vehicles)` and SUMO "
        "`len(vehicle.getIDList())` each step. "
        'Random actions in highway-env and safecav; safecav samples them from `info["available_'
        'actions"]` with a seeded `torch.Generator` inside the timed loop, and both reset '
        "finished episodes inside the timed loop. `setup s` is building the env, the first "
        "reset and two steps: in compiled mode mostly torch.compile's compilation (one "
        "graph without a shield, recompiled for each B; a warm inductor cache shortens it).",
        "",
        f"highway-env `highway-v0`: controlled_vehicles 3, vehicles_count 7, MultiAgentAction "
        f"(DiscreteMetaAction), MultiAgentObservation (Kinematics), duration 1000 s, no "
        f"rendering; simulation_frequency {he_cfg['simulation_frequency']} Hz, "
        f"policy_frequency {he_cfg['policy_frequency']} Hz (defaults of the installed version: "
        f"{', '.join(f'{k} {v}' for k, v in he_defaults.items())}), so one step simulates "
        f"{reference.sim_dt:g} s in {int(he_cfg['simulation_frequency'])} sub-steps. "
        f"Timed: {reference.steps} steps after {args.he_warmup} warm-up steps. {sumo_text} "
        f"safecav: decision step {ours[0].sim_dt:g} s in {substeps} physics sub-steps; each "
        f"configuration warms up for {args.warmup:g} s, then is timed over a {args.window:g} s "
        "window. Random actions end episodes early (a CAV collides), so the in-place resets "
        "are a real part of the cost (`episodes ended`).",
        "",
        format_table(results, reference, sumo),
        "",
        f"aten ops per `env.step` of `{MAIN_SCENARIO}` at B = 512 (torch.profiler over "
        f"{args.ops_steps} steps, every `aten::` event inside the step, nested ones included; "
        "the eager count is broken down by the part of the step it ran in; action sampling "
        "excluded). Before this change the eager step took 5,389 such ops (observe 1,444, "
        "knowledge 424, physics 679, controls 749, spawn 1,243, rest 850; same count with "
        "the same script on commit c53ae59).",
        "",
        format_ops(ops),
        "",
        f"Scaling over vehicles per episode and B ({threads} threads): `{MAIN_SCENARIO}` with "
        "more UCVs, lanes and spawn rows. The last column compares episode-steps per second "
        f"with {MAIN_SCENARIO} (10 vehicles) at B = 512 before this change "
        f"({BEFORE_VEH_S_PER_S / 10 / 0.1:,.0f} episode-steps / s).",
        "",
        format_scaling(scaling, BEFORE_VEH_S_PER_S / 10 / 0.1) if scaling else "(skipped)",
        "",
        f"Goals (`{MAIN_SCENARIO}`, B = 512, {threads} threads, best mode):",
        *goals,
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
    ap.add_argument("--he-steps", type=int, default=None, help="timed highway-env/SUMO steps")
    ap.add_argument("--he-warmup", type=int, default=None, help="highway-env/SUMO warm-up steps")
    ap.add_argument("--ops-steps", type=int, default=10, help="profiled steps for op counts")
    ap.add_argument(
        "--batches", default=",".join(map(str, BATCH_SIZES)), help="comma-separated B values"
    )
    ap.add_argument(
        "--modes", default=",".join(MODES), help="comma-separated safecav modes (eager,compiled)"
    )
    ap.add_argument("--no-single-thread", action="store_true", help="skip the 1-thread runs")
    ap.add_argument("--no-scaling", action="store_true", help="skip the vehicles scaling table")
    ap.add_argument("--no-write", action="store_true", help="do not write docs/benchmarks.md")
    ap.add_argument("--note", default="", help="free text appended to the docs section")
    add_malloc_option(ap)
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
    try:
        args.batches = tuple(int(b) for b in args.batches.split(","))
    except ValueError:
        raise ValueError(
            f"--batches must be comma-separated integers, got {args.batches!r}"
        ) from None
    if any(b < 1 for b in args.batches):
        raise ValueError("--batches must be positive")
    args.modes = tuple(m.strip() for m in args.modes.split(","))
    bad = [m for m in args.modes if m not in MODES]
    if bad:
        raise ValueError(f"--modes: unknown {bad}; allowed: {', '.join(MODES)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.memory_note = set_malloc(args.malloc)
    load_before = os.getloadavg()[0]
    threads = torch.get_num_threads()
    # first, while the process's peak RSS is still small, so that its growth is meaningful
    memory = measure_memory(MAIN_SCENARIO, MEMORY_BATCH)
    reference, he_cfg = time_highway_env(args.he_steps, args.he_warmup)
    print(f"highway-env: {reference.veh_s_per_s:,.0f} vehicle-s/s", flush=True)
    sumo = time_sumo(10 * args.he_steps, 10 * args.he_warmup)
    if sumo:
        print(f"SUMO: {sumo.veh_s_per_s:,.0f} vehicle-s/s", flush=True)
    results = [reference] + ([sumo] if sumo else [])

    def run(scenario: str, batch: int, n: int, mode: str, **overrides) -> Result:
        r = time_safecav(scenario, batch, args.window, args.warmup, n, mode, **overrides)
        print(
            f"safecav {r.scenario} {mode} B={batch} threads={n}: {r.ms_per_step:.2f} ms/step, "
            f"{r.veh_s_per_s:,.0f} vehicle-s/s ({r.veh_s_per_s / reference.veh_s_per_s:.1f}x "
            f"highway-env), setup {r.setup:.1f} s",
            flush=True,
        )
        return r

    for mode in args.modes:
        for batch in args.batches:
            results.append(run(MAIN_SCENARIO, batch, threads, mode))
    if not args.no_single_thread and threads > 1:
        for mode in args.modes:
            results.append(run(MAIN_SCENARIO, 512, 1, mode))
    for batch in (b for b in args.batches if b <= 512):
        results.append(run(SMALL_SCENARIO, batch, threads, "eager"))
    ops = {}
    for mode in args.modes:
        ops[mode] = count_ops(MAIN_SCENARIO, 512, mode, args.ops_steps)
        print(f"aten ops per step, {mode}: {ops[mode]}", flush=True)
    scaling = []
    if not args.no_scaling:
        for count, overrides in SCALING.items():
            for batch in SCALING_BATCHES:
                # compiled only at the largest B: every shape is a new compilation
                modes = args.modes if batch == max(SCALING_BATCHES) else ("eager",)
                for mode in (m for m in modes if m in args.modes):
                    r = run(MAIN_SCENARIO, batch, threads, mode, **overrides)
                    assert int(r.vehicles) == count, (count, r.vehicles)
                    scaling.append(r)
    text = report(
        results,
        reference,
        sumo,
        scaling,
        ops,
        he_cfg,
        highway_env_defaults(),
        memory,
        machine_info(),
        (load_before, os.getloadavg()[0]),
        int(safecav.make(MAIN_SCENARIO, num_envs=1).config.substeps),
        args,
    )
    print()
    print(text)
    if not (args.quick or args.no_write):
        print(f"\nwrote {write_section(SECTION, text)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

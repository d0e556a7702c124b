"""The timed parts of the simulator throughput benchmark (benchmarks/timing/sim_throughput.py):
safecav's random-action rollout, its aten ops per step by part, and the memory of a state."""

from __future__ import annotations

import collections
import math
import resource
import time
from dataclasses import dataclass

import torch
from torch.profiler import ProfilerActivity, profile, record_function

import safecav
import safecav.envs.step as step_module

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


def policy_actions(env, info: dict, gen: torch.Generator) -> torch.Tensor:
    """A random driver's actions: uniform among the available ones, or with a shield among the
    safe ones, the emergency stop where none is safe (the shielded random policy)."""
    if env.shield is None:
        return sample_actions(info["available_actions"], gen)
    return sample_actions(env.action_mask(info), gen)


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
            _, _, _, _, _, info = env.step(policy_actions(env, info, gen))
        setup = time.perf_counter() - t_setup
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < warmup:
            _, _, _, _, _, info = env.step(policy_actions(env, info, gen))
        alive = torch.zeros((), dtype=torch.long)
        finished = torch.zeros((), dtype=torch.long)
        steps = 0
        t0 = time.perf_counter()
        while True:
            actions = policy_actions(env, info, gen)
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
        wrap(step_module, "observe", "observe")
        wrap(step_module, "knowledge", "knowledge")
        wrap(step_module, "physics_step", "physics")
        wrap(env.drivers, "controls", "controls")
        wrap(env.spawner, "spawn", "spawn")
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
            if owner is env.drivers or owner is env.spawner:
                delattr(owner, name)  # the instance attribute set above; the method is back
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

"""The peers of the simulator throughput benchmark, timed the same way as safecav: highway-env
`highway-v0` and SUMO through libsumo (benchmarks/timing/sim_throughput.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time

from benchmarks.timing.sim_measure import Result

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

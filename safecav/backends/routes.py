"""A user's SUMO demand (`--routes FILE.rou.xml`) in a user's network: SUMO's own vehicles, the
ones of one vType (`--cav-type`) shielded agents.

Who drives whom: every vehicle the routes file departs is driven by SUMO (its vType's
car-following and lane-change models) until it is on the mapped roads (the edges that carry
the road map's roads, `safecav.backends.usernet`). There a vehicle of the CAV type takes a free
agent slot: from then on it carries out the chosen actions through TraCI with SUMO's safety
checks off (speed mode 0, lane-change mode 0), as the scenario's CAVs do in `SumoEnv`, until it
leaves the mapped roads, when its slot is free again and SUMO's default modes drive it on. Every
other vehicle on the mapped roads (and a CAV that found no free agent slot) takes a UCV slot and
is driven by SUMO. Slots without a vehicle are not alive.

An episode is the routes file's demand from time 0 for the scenario's horizon (`--set
horizon=...`); it ends early only when an agent crashes. Every episode replays the same demand
with its own SUMO seed (the vTypes' speed factors and the driver models' randomness).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import torch

from safecav.backends.netmap import NetworkMap, highway_map, intersection_map
from safecav.backends.sumo import (
    COMMANDED_LANE_CHANGE_MODE,
    COMMANDED_SPEED_MODE,
    SumoConfig,
    SumoEnv,
)
from safecav.backends.usernet import Demand, check_demand_edges, read_demand
from safecav.config import ConfigError
from safecav.envs.batched import BatchedEnv
from safecav.envs.factory import build, resolve
from safecav.safety import ShieldConfig
from safecav.scenarios import Intersection, Scenario, Spawn, SpawnKeys, build_scenario
from safecav.sim.actions import KEEP_LANE_SPEED
from safecav.sim.channel import NEVER, ChannelState
from safecav.sim.collision import box_overlap
from safecav.sim.road import RoadMap, SignalPlan
from safecav.sim.state import ROLE_CAV, ROLE_UCV, WorldState

DEFAULT_SPEED_MODE = 31
"""SUMO's default speed mode (every safety check on) [bit field]: restored for a CAV that leaves
the mapped roads."""

DEFAULT_LANE_CHANGE_MODE = 1621
"""SUMO's default lane-change mode [bit field]: restored for a CAV that leaves the mapped
roads."""

DEFAULT_UCV_SLOTS = 16
"""Default number of UCV slots (vehicles other than agents on the mapped roads at once) [-]."""

PARKING_DISTANCE = 1000.0
"""How far beyond road 0's end the empty slots are parked [m]: off the map, out of every
sensor's and the channel's range, so that no empty slot occludes, is sensed or is sent."""


def parking_s(road: RoadMap, n: int) -> torch.Tensor:
    """Progress on road 0 of the parking places of `n` slots, 10 m apart [n] [m]."""
    return float(road.length[0]) + PARKING_DISTANCE + 10.0 * torch.arange(n, dtype=torch.float32)


class RoutesScenario:
    """A scenario family's rules on a user's road map with slots for SUMO's own vehicles.

    Agent slots 0..A-1 (the family's `num_cavs`) and `ucv_slots` UCV slots after them; no
    hazard vehicle (the demand is the user's). The spawn is a placeholder that `RoutesEnv`
    replaces by what SUMO holds at the start of each episode.
    """

    def __init__(self, base: Scenario, road: RoadMap, ucv_slots: int):
        if ucv_slots < 0:
            raise ConfigError(f"--ucv-slots must be at least 0, got {ucv_slots}")
        self.base = base
        self.name = f"{base.name}@user-network"
        self.num_agents = base.num_agents
        self.num_vehicles = base.num_agents + ucv_slots
        self.hazard = False
        self._road = road
        self.vehicle = getattr(base, "vehicle", None)

    def road_map(self) -> RoadMap:
        return self._road

    def roles(self) -> torch.Tensor:
        a, n = self.num_agents, self.num_vehicles
        return torch.tensor([ROLE_CAV] * a + [ROLE_UCV] * (n - a))

    def signal_plan(self) -> SignalPlan | None:
        return self.base.signal_plan() if self._road.has_junction else None

    def spawn(self, keys: SpawnKeys) -> Spawn:
        e, n = keys.lane_index.shape[0], self.num_vehicles
        dev = keys.lane_index.device
        zeros = torch.zeros(e, n, device=dev)
        return Spawn(
            road=torch.zeros(e, n, dtype=torch.long, device=dev),
            lane=torch.zeros(e, n, dtype=torch.long, device=dev),
            s=parking_s(self._road, n).to(dev).expand(e, n),
            speed=zeros,
            behavior=zeros.clone(),
            hazard_onset=torch.full((e,), math.inf, device=dev),
            signal_offset=torch.zeros(e, device=dev),
        )

    def hazard_pedals(self, state: WorldState, step_keys: SpawnKeys):
        zero = torch.zeros_like(state.time)
        return zero, zero, torch.zeros_like(state.time, dtype=torch.bool)

    def desired_speed(self, behavior: torch.Tensor) -> torch.Tensor:
        return self.base.desired_speed(behavior)

    def pass_line(self) -> float:
        """The end of the shortest mapped road [m]: there is no scene to pass in the user's
        demand, so `time_to_pass` is when every agent slot's vehicle reached a road's end."""
        return float(self._road.length.min())

    def spawn_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Vehicles enter the mapped roads from anywhere upstream: the shield's phantoms may
        drive at any speed up to the engine's top speed (spawned at -inf)."""
        r = self._road.num_roads
        return torch.full((r,), 1.0e3), torch.full((r,), -math.inf)


def make_routes_core(
    name: str,
    road: RoadMap,
    ucv_slots: int,
    seed: int = 0,
    comm: bool = True,
    shield: str = "off",
    shield_preset: str = "safecav",
    invalid_action: str = "raise",
    lane: int = 0,
    **overrides: Any,
) -> BatchedEnv:
    """The `BatchedEnv` at B = 1 of scenario `name`'s rules (`overrides` as `safecav.make`) on
    `road` with `ucv_slots` UCV slots: the env factory's spec of `name` with its scenario
    wrapped in a `RoutesScenario`."""
    spec = resolve(
        name,
        comm=comm,
        shield=shield,
        invalid_action=invalid_action,
        shield_preset_name=shield_preset,
        **overrides,
    )
    routes = RoutesScenario(spec.scenario, road, ucv_slots)
    return build(dataclasses.replace(spec, scenario=routes), num_envs=1, seed=seed, first_lane=lane)


def _forget_slots(
    chan: ChannelState | None, slots: list[int], num_agents: int
) -> ChannelState | None:
    """The channel memory `chan` with everything about the vehicles in `slots` forgotten (a new
    vehicle took them): no packet in flight reports them, no agent remembers them, and an agent
    slot's own memory and sender state start empty."""
    if chan is None or not slots:
        return chan
    cols = torch.tensor(slots, dtype=torch.long)
    agents = cols[cols < num_agents]
    contains = chan.contains.clone()
    contains[..., cols] = False
    sent_alive = chan.sent_alive.clone()
    sent_alive[:, :, cols] = False
    memory_step = chan.memory_step.clone()
    memory_step[:, :, cols] = NEVER
    memory_sender = chan.memory_sender.clone()
    memory_sender[:, :, cols] = -1
    radar_step, flagged = chan.radar_step.clone(), chan.flagged.clone()
    if agents.numel():
        contains[:, :, agents] = False  # the packets the slot's former vehicle sent
        memory_step[:, agents] = NEVER
        memory_sender[:, agents] = -1
        radar_step[:, agents] = NEVER
        flagged[:, agents] = False
        flagged[:, :, agents] = False
    return dataclasses.replace(
        chan,
        contains=contains,
        sent_alive=sent_alive,
        memory_step=memory_step,
        memory_sender=memory_sender,
        radar_step=radar_step,
        flagged=flagged,
    )


class RoutesEnv(SumoEnv):
    """SUMO's own demand from a routes file on a user's network (see the module docstring),
    with the batched env's contract at B = 1 (`core` from `make_routes_core`)."""

    def __init__(
        self,
        core,
        network: str | Path,
        mapped: NetworkMap,
        demand: Demand,
        sumo: SumoConfig | None = None,
    ):
        super().__init__(core, sumo, network, mapped.roads)
        self.demand = demand
        self.frame = mapped.frame
        roads = mapped.roads
        self._edge_road = {e: r for r, sr in enumerate(roads) for e in sr.edges}
        self._ids: list[str | None] = [None] * self.num_vehicles  # type: ignore[assignment]
        self._slot_of: dict[str, int] = {}
        self._dims: dict[str, tuple[float, float]] = {}
        self._starting = False
        self._parking = parking_s(self.road, self.num_vehicles).to(self.device).unsqueeze(0)

    def agent_ids(self) -> list[str | None]:
        """SUMO id of the vehicle in each agent slot (None: empty slot)."""
        return list(self._ids[: self.num_agents])

    def slot_ids(self) -> list[str | None]:
        """SUMO id of the vehicle in every slot (agents first; None: empty slot)."""
        return list(self._ids)

    def _episode_end(self, new: WorldState, terminated, truncated):
        """An agent crashed (an empty road is no end: more vehicles may come), or the
        horizon."""
        terminated = new.crashed[:, : self.num_agents].any(1)
        truncated = (new.step >= self.config.horizon_steps) & ~terminated
        return terminated, truncated

    def _start_episode(self, episode: int) -> None:
        """Load the demand into SUMO with the episode's seed; the slots start empty."""
        core = self.core
        self._launch(self._sumo_args(self.demand.path, episode))
        lib = self._lib
        self._ids = [None] * self.num_vehicles
        self._slot_of, self._dims = {}, {}
        self._commanded, self._stopped = set(), set()
        blank = core.spawn(torch.tensor([episode], device=self.device))
        blank.alive = torch.zeros_like(blank.alive)
        lib.simulationStep()  # inserts the vehicles that depart at time 0
        self._align_signal(float(blank.signal_offset[0]))
        core.state = blank
        self._starting = True
        state = self._read_state(blank, blank.target_lane)
        self._starting = False
        core.start_from(state)

    def _take_slot(self, vid: str, edge: str) -> int:
        """A free slot for `vid` (an agent slot for the CAV type); ConfigError when the mapped
        roads hold more vehicles than slots."""
        lib, a = self._lib, self.num_agents
        free = [k for k, v in enumerate(self._ids) if v is None]
        slot = None
        # A vehicle whose type TraCI changed runs on its own copy, named TYPE@VEHICLE.
        if lib.vehicle.getTypeID(vid).split("@")[0] == self.demand.cav_type:
            slot = next((k for k in free if k < a), None)
            if slot is not None:
                self._check_straight(vid)
        if slot is None:
            slot = next((k for k in free if k >= a), None)
        if slot is None:
            raise ConfigError(
                f"--ucv-slots: vehicle {vid!r} entered the mapped roads (edge {edge!r}) at "
                f"t = {lib.simulation.getTime():g} s while all {self.num_vehicles - a} UCV slots "
                "were taken; raise --ucv-slots (every vehicle on the mapped roads must be "
                "tracked for the shield)"
            )
        self._ids[slot] = vid
        self._slot_of[vid] = slot
        self._dims[vid] = (lib.vehicle.getLength(vid), lib.vehicle.getWidth(vid))
        if slot < a:
            lib.vehicle.setSpeedMode(vid, COMMANDED_SPEED_MODE)
            lib.vehicle.setLaneChangeMode(vid, COMMANDED_LANE_CHANGE_MODE)
            self._commanded.add(slot)
        elif not self.sumo.ucv_lane_changes:
            lib.vehicle.setLaneChangeMode(vid, COMMANDED_LANE_CHANGE_MODE)
        return slot

    def _check_straight(self, vid: str) -> None:
        """ConfigError when a CAV's route leaves one mapped road for another (a turn: the
        shield's road model has straight roads and straight crossings only)."""
        route = self._lib.vehicle.getRoute(vid)
        mapped = [(e, self._edge_road[e]) for e in route if e in self._edge_road]
        for (e0, r0), (e1, r1) in zip(mapped, mapped[1:], strict=False):
            if r0 != r1:
                raise ConfigError(
                    f"--routes {self.demand.path}: CAV {vid!r} (vType {self.demand.cav_type!r}) "
                    f"turns from edge {e0!r} onto edge {e1!r}: the shield's road model has "
                    "straight roads and straight crossings only; give the CAV type straight "
                    "routes through the mapped roads"
                )

    def _release(self, vid: str, present: bool) -> None:
        slot = self._slot_of.pop(vid)
        self._ids[slot] = None
        self._commanded.discard(slot)
        self._stopped.discard(slot)
        if slot < self.num_agents and present:  # SUMO drives it on, with its checks
            self._lib.vehicle.setSpeed(vid, -1.0)
            self._lib.vehicle.setSpeedMode(vid, DEFAULT_SPEED_MODE)
            self._lib.vehicle.setLaneChangeMode(vid, DEFAULT_LANE_CHANGE_MODE)

    def _read_state(self, st: WorldState, target: torch.Tensor) -> WorldState:
        """The slots after SUMO's step: vehicles that left the mapped roads free theirs, new
        ones take free ones (in id order), every occupied slot's state read from SUMO."""
        lib, road = self._lib, self.road
        present = lib.vehicle.getIDList()
        where: dict[str, int] = {}
        for vid in present:
            edge = lib.vehicle.getRoadID(vid)
            r = self._edge_road.get(edge)
            if r is None and edge.startswith(":") and vid in self._slot_of:
                r = int(st.road[0, self._slot_of[vid]])  # crossing the junction
            if r is not None:
                where[vid] = r
        alive_now = set(present)
        for vid in [v for v in self._slot_of if v not in where]:
            self._release(vid, vid in alive_now)
        fresh = [
            self._take_slot(vid, lib.vehicle.getRoadID(vid))
            for vid in sorted(v for v in where if v not in self._slot_of)
        ]
        slots = [k for k, v in enumerate(self._ids) if v is not None]
        new = st.clone_shallow()
        occupied = torch.zeros_like(st.alive)
        if slots:
            rows = []
            for k in slots:
                vid = self._ids[k]
                fx, fy = self.frame.to_map(*lib.vehicle.getPosition(vid))  # front bumper
                psi = math.pi / 2 - math.radians(lib.vehicle.getAngle(vid)) - self.frame.angle
                length, width = self._dims[vid]
                rows.append(
                    (
                        fx - length / 2 * math.cos(psi),
                        fy - length / 2 * math.sin(psi),
                        math.atan2(math.sin(psi), math.cos(psi)),
                        lib.vehicle.getSpeed(vid),
                        lib.vehicle.getAcceleration(vid),
                        length,
                        width,
                        float(where[vid]),
                    )
                )
            idx = torch.tensor(slots, dtype=torch.long, device=self.device)
            val = torch.tensor(rows, dtype=torch.float32, device=self.device)
            occupied[0, idx] = True
            new.pos = st.pos.clone()
            new.pos[0, idx] = val[:, :2]
            for name, col in (("heading", 2), ("speed", 3), ("accel", 4)):
                t = getattr(st, name).clone()
                t[0, idx] = val[:, col]
                setattr(new, name, t)
            new.length, new.width = st.length.clone(), st.width.clone()
            new.length[0, idx], new.width[0, idx] = val[:, 5], val[:, 6]
            new.road = st.road.clone()
            new.road[0, idx] = val[:, 7].long()
        is_new = torch.zeros_like(st.alive)
        is_new[0, fresh] = True
        # Empty slots wait off the map (a vehicle that left leaves no ghost on the road).
        zero_road = torch.zeros_like(st.road)
        parked = road.cartesian(self._parking, road.lane_offset(zero_road), zero_road)
        new.pos = torch.where(occupied.unsqueeze(-1), new.pos, parked)
        new.road = torch.where(occupied, new.road, zero_road)
        new.heading = torch.where(occupied, new.heading, road.heading[zero_road])
        new.speed = torch.where(occupied, new.speed, torch.zeros_like(new.speed))
        new.accel = torch.where(occupied, new.accel, torch.zeros_like(new.accel))
        new.steering = torch.zeros_like(st.steering)
        new.s, new.d = road.frenet(new.pos, new.road)
        new.lane = road.lane_of(new.d, new.road)
        cav = st.role == ROLE_CAV
        keep = cav & ~is_new
        new.target_lane = torch.where(keep, target, new.lane)
        new.last_action = torch.where(cav & is_new, KEEP_LANE_SPEED, st.last_action)
        new.alive = occupied
        crashed = st.crashed & ~is_new & occupied
        hit = box_overlap(new.pos, new.heading, new.length, new.width, new.alive).any(-1)
        offroad = cav & new.alive & ~road.on_pavement(new.pos)
        new.crashed = crashed | hit | offroad
        new.speed = torch.where(new.crashed, torch.zeros_like(new.speed), new.speed)
        if fresh and self.core.channel is not None and not self._starting:
            core = self.core
            forgotten = _forget_slots(core.channel_after_receipt(), fresh, self.num_agents)
            core.memory.after = forgotten
        return new


ROAD_KEYS = frozenset({"num_lanes", "lane_width", "road_length", "approach_length", "exit_length"})
"""Scenario keys of the road's size, which `--routes` reads from the network instead."""


def user_road_map(name: str, network: str | Path, demand: Demand, **overrides: Any):
    """The road map of scenario `name`'s family in `network`, where the CAVs of `demand`
    drive (a `NetworkMap`; ConfigError when the network lacks what the shield needs)."""
    sized = sorted(ROAD_KEYS & set(overrides))
    if sized:
        raise ConfigError(
            f"--set {sized[0]}: with --routes the road's size is read from the network "
            f"(--net); leave out {', '.join(sized)}"
        )
    shield_keys = {f.name for f in dataclasses.fields(ShieldConfig)}
    rest = {k: v for k, v in overrides.items() if k not in shield_keys}
    scenario, _ = build_scenario(name, extra_keys=shield_keys, **rest)
    if isinstance(scenario, Intersection):
        c = scenario.config
        return intersection_map(network, c.building_setback, c.radar_range)
    return highway_map(network, list(demand.cav_first_edges))


def make_routes(
    name: str,
    network: str | Path,
    routes: str | Path,
    cav_type: str = "cav",
    ucv_slots: int = DEFAULT_UCV_SLOTS,
    seed: int = 0,
    comm: bool = True,
    shield: str = "off",
    shield_preset: str = "safecav",
    invalid_action: str = "raise",
    lane: int = 0,
    sumo: SumoConfig | None = None,
    **overrides: Any,
) -> RoutesEnv:
    """A `RoutesEnv`: the demand of `routes` in `network` under scenario `name`'s rules (its
    family's road model, horizon, shield and V2X settings; `overrides` as `safecav.make`), the
    vehicles of vType `cav_type` the agents; `lane` picks the episodes' SUMO seeds."""
    demand = read_demand(routes, cav_type)
    mapped = user_road_map(name, network, demand, **overrides)
    core = make_routes_core(
        name,
        mapped.road,
        ucv_slots,
        seed=seed,
        comm=comm,
        shield=shield,
        shield_preset=shield_preset,
        invalid_action=invalid_action,
        lane=lane,
        **overrides,
    )
    return RoutesEnv(core, network, mapped, demand, sumo)


def check_routes_setup(
    name: str,
    network: str | Path,
    routes: str | Path,
    cav_type: str,
    ucv_slots: int,
    overrides: dict[str, Any],
) -> Path:
    """Every input of `make_routes` checked in the calling process (ConfigError naming the
    option and what is wrong), before any SUMO job starts; returns the network's path."""
    network = Path(network)
    if not network.is_file():
        raise ConfigError(f"--net {network}: no such file (expected a SUMO FILE.net.xml)")
    demand = read_demand(routes, cav_type)
    check_demand_edges(demand, network)
    user_road_map(name, network, demand, **overrides)
    if ucv_slots < 0:
        raise ConfigError(f"--ucv-slots must be at least 0, got {ucv_slots}")
    return network

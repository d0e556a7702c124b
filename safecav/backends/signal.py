"""The scenario's signal plan on SUMO's traffic light, and SUMO's light read back per road."""

from __future__ import annotations

import math

import torch

from safecav.backends.network import SumoRoad
from safecav.sim.road import SIGNAL_GREEN, SIGNAL_RED, SIGNAL_YELLOW, RoadMap, SignalPlan

_CODES = {"G": SIGNAL_GREEN, "g": SIGNAL_GREEN, "y": SIGNAL_YELLOW, "r": SIGNAL_RED}
"""SUMO signal characters as the project's signal states."""


def _the_light(lib) -> str:
    tls = lib.trafficlight.getIDList()
    if len(tls) != 1:
        raise RuntimeError(f"expected one traffic light in the network, found {len(tls)}")
    return tls[0]


def _link_roads(lib, tl: str, roads: list[SumoRoad]) -> list[int]:
    """The map road of each of the light's controlled links (by its incoming lane's edge)."""
    out = []
    for link in lib.trafficlight.getControlledLinks(tl):
        edge = link[0][0].rsplit("_", 1)[0]
        out.append(next(r for r, sr in enumerate(roads) if edge in sr.edges))
    return out


def install_plan(
    lib, plan: SignalPlan, road: RoadMap, roads: list[SumoRoad], offset: float
) -> None:
    """Give the light the plan's phases (group 0 green, yellow, all red, then group 1
    likewise, as `SignalPlan.state`) and put it at the episode's phase `offset` [s]."""
    assert road.signal_group is not None
    tl = _the_light(lib)
    group = [int(road.signal_group[r]) for r in _link_roads(lib, tl, roads)]
    phases, bounds = [], []
    t = 0.0
    for g in (0, 1):
        for dur, sig in ((plan.green, "G"), (plan.yellow, "y"), (plan.all_red, "r")):
            state = "".join(sig if k == g else "r" for k in group)
            phases.append(lib.trafficlight.Phase(dur, state))
            bounds.append((t, t + dur))
            t += dur
    lib.trafficlight.setProgramLogic(tl, lib.trafficlight.Logic("safecav", 0, 0, phases))
    lib.trafficlight.setProgram(tl, "safecav")
    pos = math.fmod(offset, plan.cycle)
    idx = next(i for i, (a, b) in enumerate(bounds) if a <= pos < b)
    lib.trafficlight.setPhase(tl, idx)
    lib.trafficlight.setPhaseDuration(tl, bounds[idx][1] - pos)


def sumo_signal(lib, road: RoadMap, roads: list[SumoRoad]) -> torch.Tensor:
    """Signal state of every road's approach as SUMO's light shows it, [1, R] long."""
    tl = _the_light(lib)
    text = lib.trafficlight.getRedYellowGreenState(tl)
    out = torch.full((1, road.num_roads), SIGNAL_GREEN, dtype=torch.long)
    for r, ch in zip(_link_roads(lib, tl, roads), text, strict=True):
        out[0, r] = _CODES[ch]
    return out

"""A user's SUMO network, checked against the scenario's road map and mapped onto it.

What is supported: a network that holds the scenario's road map where the map puts it (the
same coordinates, after SUMO's network offset): for the highway family a straight road of
`num_lanes` lanes of `lane_width` from (0, 0) along +x, for the intersection family the four
straight two-lane approaches and exits around a traffic-light junction at the origin; a road
may be split into several edges, and the network may hold anything else besides. Geometry the
map does not describe (curves, other junction layouts, a road elsewhere or turned) is refused
with an error naming the road that is missing; the scenario's `--set` keys (`num_lanes`,
`lane_width`, `road_length`, ...) move the map onto a network of another size. With a user's
demand (`--routes`) the map is read from the network instead, at any position and angle
(`safecav.backends.netmap`, `safecav.backends.routes`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from safecav.backends.network import STRAIGHT_TOLERANCE, SumoRoad
from safecav.config import ConfigError
from safecav.sim.road import RoadMap

_GAP_TOLERANCE = 0.5
"""Largest gap or overlap between consecutive edges of one road, and between the road's ends
and the map's [m] (netconvert rounds lane ends)."""


def _read(path: Path):
    try:
        import sumolib
    except ImportError:
        raise ConfigError(
            '--net needs the sumolib package: pip install -c constraints.txt -e ".[sumo]"'
        ) from None
    try:
        return sumolib.net.readNet(str(path), withInternal=False, withPrograms=True)
    except Exception as err:  # sumolib raises whatever its XML parser raises
        raise ConfigError(f"--net {path}: not a readable SUMO network ({err})") from None


def _describe(road: RoadMap, r: int) -> str:
    ox, oy = (float(v) for v in road.origin[r])
    dx, dy = (float(v) for v in road.direction[r])
    return (
        f"road {r} ({int(road.num_lanes[r])} lanes of {road.lane_width:g} m, lane 0 from "
        f"({ox:g}, {oy:g}) along ({dx:g}, {dy:g}), {float(road.length[r]):g} m)"
    )


def map_network(path: str | os.PathLike, road: RoadMap) -> list[SumoRoad]:
    """The edges of every road of `road` in the network at `path` (ConfigError naming what is
    missing when the network does not hold the map; see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--net {path}: no such file (expected a SUMO FILE.net.xml)")
    net = _read(path)
    found: list[list[tuple[float, float, str]]] = [[] for _ in range(road.num_roads)]
    for edge in net.getEdges():
        lanes = edge.getLanes()
        for r in range(road.num_roads):
            ox, oy = (float(v) for v in road.origin[r])
            dx, dy = (float(v) for v in road.direction[r])
            if len(lanes) != int(road.num_lanes[r]):
                continue
            spans = []
            for index, lane in enumerate(lanes):
                shape = lane.getShape()
                on = all(
                    abs((x - ox) * -dy + (y - oy) * dx - index * road.lane_width)
                    <= STRAIGHT_TOLERANCE
                    for x, y in shape
                )
                s = [(x - ox) * dx + (y - oy) * dy for x, y in shape]
                if not on or s[-1] <= s[0]:
                    break
                spans.append((s[0], s[-1]))
            else:
                s0 = min(a for a, _ in spans)
                s1 = max(b for _, b in spans)
                found[r].append((s0, s1, edge.getID()))
    out = []
    for r in range(road.num_roads):
        spans = sorted(found[r])
        length = float(road.length[r])
        pieces = [(0.0, length)]
        if road.has_junction:
            assert road.junction_entry_s is not None
            entry = float(road.junction_entry_s[r])
            pieces = [(0.0, entry), (entry + 2 * road.junction_half_size, length)]
        for lo, hi in pieces:
            inside = [sp for sp in spans if sp[0] >= lo - _GAP_TOLERANCE and sp[1] <= hi + 1]
            at = lo
            for s0, s1, _ in inside:
                if abs(s0 - at) > _GAP_TOLERANCE:
                    break
                at = s1
            if not inside or abs(at - hi) > _GAP_TOLERANCE:
                raise ConfigError(
                    f"--net {path}: {_describe(road, r)} is not in the network between s = "
                    f"{lo:g} and {hi:g} m: no chain of edges with exactly its lanes on its "
                    f"lane centre lines (within {STRAIGHT_TOLERANCE} m). The SUMO backend runs "
                    "networks that hold the scenario's road map where the map puts it: a "
                    "straight multi-lane road for the highway family, a four-way junction with "
                    "two straight lanes each way for the intersection family (--set num_lanes, "
                    "lane_width, road_length ... resize the map)"
                )
        chosen = [
            sp for sp in spans if any(sp[0] >= lo - 1 and sp[1] <= hi + 1 for lo, hi in pieces)
        ]
        out.append(
            SumoRoad(
                edges=tuple(e for _, _, e in chosen),
                starts=tuple(s0 for s0, _, _ in chosen),
                ends=tuple(s1 for _, s1, _ in chosen),
            )
        )
    if road.has_junction:
        tls = list(net.getTrafficLights())
        if len(tls) != 1:
            raise ConfigError(
                f"--net {path}: the intersection family needs exactly one traffic light "
                f"controlling the junction, the network has {len(tls)}"
            )
    return out


def check_user_network(path: str, scenario: str, overrides: dict[str, Any]) -> Path:
    """`path` checked against the road map of `scenario` with `overrides` (ConfigError)."""
    import dataclasses

    from safecav.safety import ShieldConfig
    from safecav.scenarios import build_scenario

    shield_keys = {f.name for f in dataclasses.fields(ShieldConfig)}
    rest = {k: v for k, v in overrides.items() if k not in shield_keys}
    scn, _ = build_scenario(scenario, extra_keys=shield_keys, **rest)
    map_network(path, scn.road_map())
    return Path(path)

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
(`safecav.backends.netmap`, `safecav.backends.routes`); that demand is read and checked against
the network here too (`read_demand`, `check_demand_edges`).
"""

from __future__ import annotations

import dataclasses
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safecav.backends.network import STRAIGHT_TOLERANCE, SumoRoad
from safecav.config import ConfigError
from safecav.safety import ShieldConfig
from safecav.scenarios import build_scenario
from safecav.sim.road import RoadMap

_GAP_TOLERANCE = 0.5
"""Largest gap or overlap between consecutive edges of one road, and between the road's ends
and the map's [m] (netconvert rounds lane ends)."""


def read_network(path: Path):
    """The SUMO network at `path` read by sumolib (ConfigError when it is missing or
    unreadable)."""
    try:
        import sumolib  # optional dependency (the `sumo` extra)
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
    net = read_network(path)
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
    shield_keys = {f.name for f in dataclasses.fields(ShieldConfig)}
    rest = {k: v for k, v in overrides.items() if k not in shield_keys}
    scn, _ = build_scenario(scenario, extra_keys=shield_keys, **rest)
    map_network(path, scn.road_map())
    return Path(path)


SUMO_DEFAULT_TYPES = frozenset(
    {
        "DEFAULT_VEHTYPE",
        "DEFAULT_PEDTYPE",
        "DEFAULT_BIKETYPE",
        "DEFAULT_CONTAINERTYPE",
        "DEFAULT_TAXITYPE",
        "DEFAULT_RAILTYPE",
    }
)
"""vType ids SUMO knows without a definition in the routes file."""

_DEMAND_TAGS = ("vehicle", "trip", "flow")
"""Elements of a routes file that depart vehicles (and carry a `type`)."""


@dataclass(frozen=True)
class Demand:
    """What a routes file holds, as far as the SUMO backend needs it."""

    path: Path
    """The routes file."""
    vtypes: tuple[str, ...]
    """vType ids defined in it."""
    cav_type: str
    """vType id of the shielded agents."""
    num_cav: int
    """Vehicles, trips and flows of the CAV type (a flow counts once) [-]."""
    cav_first_edges: tuple[str, ...]
    """The edges the CAV type's vehicles, trips and flows depart from."""


def read_demand(path: str | Path, cav_type: str) -> Demand:
    """The routes file at `path` checked for `cav_type` (ConfigError naming what is wrong)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"--routes {path}: no such file (expected a SUMO FILE.rou.xml)")
    try:
        # The routes file is the user's own input; expat resolves no external entities.
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ConfigError(f"--routes {path}: not a readable SUMO routes file ({err})") from None
    if root.tag != "routes":
        raise ConfigError(
            f"--routes {path}: the root element is <{root.tag}>, a SUMO routes file has <routes>"
        )
    vtypes = tuple(el.get("id", "") for el in root.iter("vType"))
    dists = {el.get("id", "") for el in root.iter("vTypeDistribution")}
    known = set(vtypes) | dists | SUMO_DEFAULT_TYPES
    used: dict[str, int] = {}
    named = {el.get("id"): (el.get("edges") or "").split() for el in root.iter("route")}
    first: list[str] = []
    for tag in _DEMAND_TAGS:
        for el in root.iter(tag):
            kind = el.get("type", "DEFAULT_VEHTYPE")
            if kind == cav_type:
                inline = el.find("route")
                edges = (inline.get("edges") or "").split() if inline is not None else []
                edges = edges or named.get(el.get("route"), []) or [el.get("from", "")]
                if edges[0] and edges[0] not in first:
                    first.append(edges[0])
            if kind not in known:
                raise ConfigError(
                    f"--routes {path}: {tag} {el.get('id')!r} has type {kind!r}, which the file "
                    f"does not define (vTypes there: {', '.join(vtypes) or 'none'})"
                )
            used[kind] = used.get(kind, 0) + 1
    if cav_type not in known:
        raise ConfigError(
            f"--cav-type {cav_type!r}: no such vType in {path}; must be one of "
            f"{', '.join(vtypes) or '(the file defines no vType)'}"
        )
    if used.get(cav_type, 0) == 0:
        raise ConfigError(
            f"--routes {path}: no vehicle, trip or flow of the CAV type {cav_type!r} "
            f"(vehicles there by type: {', '.join(f'{k} {v}' for k, v in used.items()) or 'none'})"
        )
    return Demand(
        path=path,
        vtypes=vtypes,
        cav_type=cav_type,
        num_cav=used[cav_type],
        cav_first_edges=tuple(first),
    )


def check_demand_edges(demand: Demand, network: Path) -> None:
    """ConfigError when the demand names an edge the network does not have (SUMO would stop
    with its own error at the first episode)."""
    edges = {e.getID() for e in read_network(network).getEdges()}
    root = ET.parse(demand.path).getroot()
    for el in root.iter():
        names = (el.get("edges") or "").split() if el.tag == "route" else []
        names += [el.get(k) for k in ("from", "to") if el.get(k)]
        names += (el.get("via") or "").split()
        missing = [e for e in names if e not in edges]
        if missing:
            raise ConfigError(
                f"--routes {demand.path}: <{el.tag} id={el.get('id')!r}> names edge "
                f"{missing[0]!r}, which the network --net {network} does not have"
            )

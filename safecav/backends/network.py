"""SUMO road networks from a scenario's own `RoadMap`, and `RoadMap`s from a user's network.

Both simulators share one definition: every road r of the map becomes SUMO edges whose lanes lie
on the map's lane centre lines (lane 0 the rightmost in both), in the same coordinates (SUMO's
network offset is disabled). A road without a junction is one edge; a road through the junction
is an approach edge ending at the junction box and an exit edge starting at its far side, the
junction a traffic-light node whose straight-through connections cross the box. Written as plain
XML nodes and edges and built with SUMO's own `netconvert` (from the `eclipse-sumo` package)
into a cache folder keyed by the geometry, so a second run reuses the network.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from safecav.config import ConfigError
from safecav.sim.road import RoadMap

SPEED_LIMIT = 50.0
"""Speed limit of every generated lane [m/s]: above every vehicle's own top speed, so that the
vehicles' desired speeds (not the road) set how fast they drive."""

STRAIGHT_TOLERANCE = 0.05
"""Largest distance of a user lane's shape point from the straight line through its ends, and of
a lane centre from where the map puts it [m]."""


@dataclass(frozen=True)
class SumoRoad:
    """The SUMO edges of one road of the map, in driving order."""

    edges: tuple[str, ...]
    """Edge ids from the road's start to its end."""
    starts: tuple[float, ...]
    """Progress s [m] of the map's road at which each edge's lanes begin."""
    ends: tuple[float, ...]
    """Progress s [m] at which each edge's lanes end."""

    def edge_at(self, s: float) -> int:
        """Index of the edge whose lanes hold progress `s` (ValueError: none, e.g. inside the
        junction box)."""
        for k, (lo, hi) in enumerate(zip(self.starts, self.ends, strict=True)):
            if lo <= s < hi:
                return k
        raise ValueError(f"progress {s:.2f} m lies on no edge of the road")


SUMO_MISSING = (
    "backend 'sumo' needs the eclipse-sumo and libsumo packages: "
    'pip install -c constraints.txt -e ".[sumo]"'
)
"""The error when SUMO is not installed."""


def sumo_home() -> Path:
    """SUMO_HOME of the installed `eclipse-sumo` package (ConfigError without it)."""
    try:
        import sumo  # optional dependency (the `sumo` extra: eclipse-sumo)
    except ImportError:
        raise ConfigError(SUMO_MISSING) from None
    return Path(sumo.SUMO_HOME)


def road_edges(road: RoadMap) -> list[SumoRoad]:
    """Edge ids and their start progress of every road (see the module docstring)."""
    out = []
    for r in range(road.num_roads):
        if road.has_junction:
            assert road.junction_entry_s is not None
            entry = float(road.junction_entry_s[r])
            exit_s = entry + 2 * road_half(road)
            length = float(road.length[r])
            out.append(SumoRoad((f"r{r}_in", f"r{r}_out"), (0.0, exit_s), (entry, length)))
        else:
            out.append(SumoRoad((f"r{r}",), (0.0,), (float(road.length[r]),)))
    return out


def road_half(road: RoadMap) -> float:
    return float(road.junction_half_size)


def _edge_line(road: RoadMap, r: int, s0: float, s1: float) -> tuple[tuple[float, float], ...]:
    """Two points of the left border of road r's lanes (SUMO spreads lanes to the right of an
    edge's line), from progress s0 to s1."""
    ox, oy = (float(v) for v in road.origin[r])
    dx, dy = (float(v) for v in road.direction[r])
    nx, ny = -dy, dx
    off = (int(road.num_lanes[r]) - 0.5) * road.lane_width
    return tuple((ox + s * dx + off * nx, oy + s * dy + off * ny) for s in (s0, s1))


def _xml_nodes_edges(road: RoadMap) -> tuple[str, str, str]:
    """Plain XML nodes, edges and connections of `road`."""
    nodes: dict[str, tuple[float, float, str]] = {}
    edges, connections = [], []
    w = road.lane_width
    for r, sr in enumerate(road_edges(road)):
        lanes = int(road.num_lanes[r])
        for e, (edge, s0, s1) in enumerate(zip(sr.edges, sr.starts, sr.ends, strict=True)):
            (x0, y0), (x1, y1) = _edge_line(road, r, s0, s1)
            start = "J" if e == 1 else f"{edge}_a"
            end = "J" if (road.has_junction and e == 0) else f"{edge}_b"
            nodes.setdefault(start, (x0, y0, "priority"))
            nodes.setdefault(end, (x1, y1, "priority"))
            shape = f"{x0:.4f},{y0:.4f} {x1:.4f},{y1:.4f}"
            edges.append(
                f'<edge id="{edge}" from="{start}" to="{end}" numLanes="{lanes}" '
                f'speed="{SPEED_LIMIT}" width="{w}" shape="{shape}" spreadType="right"/>'
            )
        if road.has_junction:
            for lane in range(lanes):
                connections.append(
                    f'<connection from="{sr.edges[0]}" to="{sr.edges[1]}" '
                    f'fromLane="{lane}" toLane="{lane}"/>'
                )
    if road.has_junction:
        cx, cy = road.junction_center
        nodes["J"] = (cx, cy, "traffic_light")
    node_xml = "\n".join(
        f'<node id="{k}" x="{x:.4f}" y="{y:.4f}" type="{t}"'
        + (' radius="0" keepClear="false"/>' if k == "J" else "/>")
        for k, (x, y, t) in nodes.items()
    )
    return (
        f"<nodes>\n{node_xml}\n</nodes>\n",
        "<edges>\n" + "\n".join(edges) + "\n</edges>\n",
        "<connections>\n" + "\n".join(connections) + "\n</connections>\n",
    )


def build_network(road: RoadMap, cache: str | os.PathLike | None = None) -> Path:
    """The SUMO network (`.net.xml`) of `road`, built with netconvert once per geometry.

    `cache` is the folder to keep networks in (default: `safecav-sumo` in the system's temporary
    folder). The file is written under a temporary name and renamed, so that parallel processes
    building the same network never read a half-written one.
    """
    nodes, edges, conns = _xml_nodes_edges(road)
    key = hashlib.sha256((nodes + edges + conns).encode()).hexdigest()[:16]
    folder = Path(cache) if cache is not None else Path(tempfile.gettempdir()) / "safecav-sumo"
    folder.mkdir(parents=True, exist_ok=True)
    net = folder / f"{key}.net.xml"
    if net.exists():
        return net
    with tempfile.TemporaryDirectory(dir=folder) as work:
        paths = {}
        for name, text in (("nod", nodes), ("edg", edges), ("con", conns)):
            paths[name] = Path(work) / f"n.{name}.xml"
            paths[name].write_text(text, encoding="utf-8")
        out = Path(work) / "out.net.xml"
        cmd = [
            str(sumo_home() / "bin" / "netconvert"),
            "--node-files",
            str(paths["nod"]),
            "--edge-files",
            str(paths["edg"]),
            "--connection-files",
            str(paths["con"]),
            "--output-file",
            str(out),
            "--offset.disable-normalization",
            "true",
            "--no-turnarounds",
            "true",
            "--junctions.corner-detail",
            "0",
            "--junctions.internal-link-detail",
            "2",
            "--tls.default-type",
            "static",
            "--no-warnings",
            "true",
        ]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"netconvert failed: {done.stderr.strip()}")
        os.replace(out, net)
    return net


def lane_centre_error(road: RoadMap, r: int, lane: int, shape: list[tuple[float, float]]) -> float:
    """Largest distance of a SUMO lane's shape points from road r's lane centre line [m]."""
    ox, oy = (float(v) for v in road.origin[r])
    dx, dy = (float(v) for v in road.direction[r])
    want = lane * road.lane_width
    return max(abs((x - ox) * -dy + (y - oy) * dx - want) for x, y in shape)

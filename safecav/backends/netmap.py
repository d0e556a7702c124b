"""A scenario family's `RoadMap` read from a user's SUMO network, anywhere and turned any way.

The map lives in its own frame (the family's canonical layout: the highway's lane 0 from (0, 0)
along +x, the junction centred at (0, 0) with its approaches along the axes); `Frame` is the
rotation and translation from that frame into the network's coordinates, so the shield's road
model (straight roads, an axis-aligned junction box) applies to a road or junction at any
position and angle. Lane counts, lane widths and road lengths are read from the network.

Supported:
- highway family: the straight road the CAV type departs on, as the longest chain of straight,
  collinear edges with the same lanes (any number >= 2 of one width) joined end to end;
- intersection family: the network's single traffic-light junction, with four straight
  approaches at right angles, each continued straight across the junction by an exit, two
  lanes of one width each way, the two directions of an arm side by side (no median), and the
  lanes ending at the junction box of the family's size (two lane widths from its centre, as
  netconvert builds a junction with `radius="0"`); approaches and exits may be chains of
  straight edges like the highway's.

Refused, with a ConfigError naming the edge or junction and what is wrong: curved edges, lanes
of different widths or not side by side, a junction without a traffic light (or several), one
that is not four straight perpendicular approaches, a lane count the family's model does not
have, lanes that end away from the box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from safecav.backends.network import STRAIGHT_TOLERANCE, SumoRoad
from safecav.backends.usernet import read_network
from safecav.config import ConfigError
from safecav.sim.road import RoadMap

ANGLE_TOLERANCE = 0.01
"""Largest angle between two edges of one straight road, and between a junction's approaches
and the right angles [rad] (0.57 degrees)."""

JOIN_GAP = 2.0
"""Largest gap between consecutive edges of one road [m] (netconvert leaves a short junction
between them; vehicles in it keep their road)."""

BOX_TOLERANCE = 0.5
"""Largest distance between where a lane ends (or begins) at the junction and the edge of the
family's junction box [m]."""

WIDTH_TOLERANCE = 1.0e-3
"""Largest difference between lane widths that count as one width [m]."""

INTERSECTION_LANES = 2
"""Lanes per direction of the intersection family's road model [-]."""


@dataclass(frozen=True)
class Frame:
    """Where the map's frame lies in the network: its origin [m] and the angle of its +x axis
    [rad], both in network coordinates."""

    origin: tuple[float, float]
    """Network coordinates of the map's (0, 0) [m]."""
    angle: float
    """Network angle of the map's +x axis [rad, counter-clockwise from the network's +x]."""

    def to_map(self, x: float, y: float) -> tuple[float, float]:
        """Map coordinates of the network point (x, y) [m]."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        dx, dy = x - self.origin[0], y - self.origin[1]
        return c * dx + s * dy, -s * dx + c * dy

    def to_network(self, pos: torch.Tensor) -> torch.Tensor:
        """Network coordinates of map positions `pos` [..., 2] [m]."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        x, y = pos[..., 0], pos[..., 1]
        return torch.stack([c * x - s * y + self.origin[0], s * x + c * y + self.origin[1]], -1)


@dataclass(frozen=True)
class NetworkMap:
    """A family's road map in a user's network."""

    road: RoadMap
    """The map, in its own frame."""
    roads: list[SumoRoad]
    """The network's edges of every road of the map."""
    frame: Frame
    """The map's frame in the network."""


@dataclass(frozen=True)
class _Edge:
    """One straight edge: lane 0's centre line and the lanes' count and width."""

    id: str
    start: tuple[float, float]
    end: tuple[float, float]
    direction: tuple[float, float]
    lanes: int
    width: float
    edge: object


def _straight_edge(edge) -> _Edge:
    """The geometry of `edge` (ConfigError when it is curved, or its lanes differ in width or
    are not side by side)."""
    eid = edge.getID()
    lanes = edge.getLanes()
    widths = [lane.getWidth() for lane in lanes]
    if max(widths) - min(widths) > WIDTH_TOLERANCE:
        raise ConfigError(
            f"edge {eid!r} has lanes of different widths ({', '.join(f'{w:g}' for w in widths)}"
            " m): the shield's road model has one lane width"
        )
    shape = lanes[0].getShape()
    (x0, y0), (x1, y1) = shape[0], shape[-1]
    length = math.hypot(x1 - x0, y1 - y0)
    if length <= 0:
        raise ConfigError(f"edge {eid!r} has a lane of zero length")
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    w = widths[0]
    for k, lane in enumerate(lanes):
        for x, y in lane.getShape():
            off = (x - x0) * -uy + (y - y0) * ux - k * w
            if abs(off) > STRAIGHT_TOLERANCE:
                what = "is curved" if k == 0 else "has lanes that are not side by side"
                raise ConfigError(
                    f"edge {eid!r} {what}: lane {lane.getID()!r} lies {off:+.2f} m off the "
                    f"straight line {k * w:g} m left of lane 0's centre (tolerance "
                    f"{STRAIGHT_TOLERANCE} m); the shield's road model has straight roads only"
                )
    return _Edge(eid, (x0, y0), (x1, y1), (ux, uy), len(lanes), w, edge)


def _continues(a: _Edge, b: _Edge, gap: float) -> bool:
    """Whether `b` continues `a` straight on: the same direction, lanes and width, and lane 0
    starting on `a`'s lane 0 line at most `gap` beyond its end."""
    ux, uy = a.direction
    if a.lanes != b.lanes or abs(a.width - b.width) > WIDTH_TOLERANCE:
        return False
    if ux * b.direction[0] + uy * b.direction[1] < math.cos(ANGLE_TOLERANCE):
        return False
    dx, dy = b.start[0] - a.end[0], b.start[1] - a.end[1]
    along, side = dx * ux + dy * uy, dx * -uy + dy * ux
    return -STRAIGHT_TOLERANCE <= along <= gap and abs(side) <= STRAIGHT_TOLERANCE


def _neighbours(e: _Edge, forward: bool) -> list[_Edge]:
    node = e.edge.getToNode() if forward else e.edge.getFromNode()
    others = node.getOutgoing() if forward else node.getIncoming()
    out = []
    for other in others:
        try:
            geo = _straight_edge(other)
        except ConfigError:
            continue  # a curved side road is no continuation
        if (_continues(e, geo, JOIN_GAP) if forward else _continues(geo, e, JOIN_GAP)) and (
            geo.id != e.id
        ):
            out.append(geo)
    return out


def _chain(first: _Edge, backward: bool = True, forward: bool = True) -> list[_Edge]:
    """The straight road through `first`: its straight continuations both ways."""
    chain, seen = [first], {first.id}
    for fwd, on in ((True, forward), (False, backward)):
        at = first
        while on:
            nxt = [n for n in _neighbours(at, fwd) if n.id not in seen]
            if len(nxt) != 1:
                break  # the road ends, or forks (no single straight continuation)
            at = nxt[0]
            seen.add(at.id)
            chain.insert(len(chain) if fwd else 0, at)
    return chain


def _road_edges(chain: list[_Edge], frame: Frame, origin_s: float) -> SumoRoad:
    """Edge ids of `chain` with their lane 0's start and end progress on the map's road whose
    s = 0 lies `origin_s` along the frame's +x (for the highway) [m]."""
    starts = tuple(frame.to_map(*e.start)[0] - origin_s for e in chain)
    ends = tuple(frame.to_map(*e.end)[0] - origin_s for e in chain)
    return SumoRoad(edges=tuple(e.id for e in chain), starts=starts, ends=ends)


def _read(path: Path):
    if not path.is_file():
        raise ConfigError(f"--net {path}: no such file (expected a SUMO FILE.net.xml)")
    return read_network(path)


def highway_map(path: str | Path, first_edges: list[str]) -> NetworkMap:
    """The highway family's map: the straight road that holds the edges the CAVs depart from
    (`first_edges`), see the module docstring."""
    path = Path(path)
    net = _read(path)
    if not first_edges:
        raise ConfigError(
            "--routes: no edge the CAV type departs from was found (give its vehicles, trips or "
            "flows a route or a from edge)"
        )
    ids = {e.getID() for e in net.getEdges()}
    for eid in first_edges:
        if eid not in ids:
            raise ConfigError(f"--net {path}: the CAV type departs from edge {eid!r}, not there")
    first = _straight_edge(net.getEdge(first_edges[0]))
    if first.lanes < 2:
        raise ConfigError(
            f"--net {path}: edge {first.id!r}, where the CAVs depart, has {first.lanes} lane; "
            "the highway family needs at least 2"
        )
    chain = _chain(first)
    on = {e.id for e in chain}
    off = sorted(set(first_edges) - on)
    if off:
        raise ConfigError(
            f"--net {path}: the CAV type departs from edge {off[0]!r}, which is not on the "
            f"straight road through {first.id!r} ({', '.join(e.id for e in chain)}): the "
            "highway family has one road"
        )
    ux, uy = chain[0].direction
    frame = Frame(origin=chain[0].start, angle=math.atan2(uy, ux))
    sumo_road = _road_edges(chain, frame, 0.0)
    road = RoadMap(
        origin=torch.tensor([[0.0, 0.0]]),
        direction=torch.tensor([[1.0, 0.0]]),
        num_lanes=torch.tensor([first.lanes]),
        length=torch.tensor([sumo_road.ends[-1]]),
        lane_width=first.width,
    )
    return NetworkMap(road=road, roads=[sumo_road], frame=frame)


_DIRECTIONS = ((0.0, 1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, -1.0))
"""Map directions of the intersection family's roads 0..3 (north, east, west, south)."""


def intersection_map(path: str | Path, building_setback: float, radar_range: float) -> NetworkMap:
    """The intersection family's map around the network's traffic-light junction, see the
    module docstring; the family's corner buildings (a SUMO network has none) stand
    `building_setback` [m] from the box, its radar at the centre sees `radar_range` [m]."""
    path = Path(path)
    net = _read(path)
    lights = [n for n in net.getNodes() if n.getType().startswith("traffic_light")]
    if len(lights) != 1:
        names = ", ".join(repr(n.getID()) for n in lights) or "none"
        raise ConfigError(
            f"--net {path}: the intersection family needs exactly one traffic-light junction; "
            f"the network has {len(lights)} ({names})"
        )
    node = lights[0]
    jid = node.getID()
    incoming = [_straight_edge(e) for e in node.getIncoming()]
    outgoing = [_straight_edge(e) for e in node.getOutgoing()]
    if len(incoming) != 4 or len(outgoing) != 4:
        raise ConfigError(
            f"junction {jid!r} has {len(incoming)} incoming and {len(outgoing)} outgoing edges; "
            "the intersection family needs four straight approaches, each with a straight exit"
        )
    w = incoming[0].width
    pairs = []
    for e in incoming:
        if e.lanes != INTERSECTION_LANES or abs(e.width - w) > WIDTH_TOLERANCE:
            raise ConfigError(
                f"junction {jid!r}: approach {e.id!r} has {e.lanes} lanes of {e.width:g} m; the "
                f"intersection family has {INTERSECTION_LANES} lanes of one width ({w:g} m) on "
                "every approach and exit"
            )
        across = [o for o in outgoing if _continues(e, o, math.inf)]
        if len(across) != 1:
            raise ConfigError(
                f"junction {jid!r}: approach {e.id!r} has no exit straight across the junction "
                "with the same lanes (the shield's road model has straight crossings only)"
            )
        pairs.append((e, across[0]))
    if len({o.id for _, o in pairs}) != 4:
        raise ConfigError(f"junction {jid!r}: two approaches share one exit")
    # Road 0 is the approach heading closest to the network's north; the map turns it north.
    angles = [math.atan2(e.direction[1], e.direction[0]) for e, _ in pairs]
    first = min(range(4), key=lambda k: abs(math.remainder(angles[k] - math.pi / 2, 2 * math.pi)))
    theta = angles[first] - math.pi / 2
    order: list[int | None] = [None] * 4
    for k, a in enumerate(angles):
        rel = math.remainder(a - theta, 2 * math.pi)
        for r, (dx, dy) in enumerate(_DIRECTIONS):
            if abs(math.remainder(rel - math.atan2(dy, dx), 2 * math.pi)) <= ANGLE_TOLERANCE:
                order[r] = k
    if None in order or len(set(order)) != 4:
        degrees = ", ".join(f"{math.degrees(a):.1f}" for a in angles)
        raise ConfigError(
            f"junction {jid!r} is not four perpendicular approaches: they head {degrees} degrees"
            f" (tolerance {math.degrees(ANGLE_TOLERANCE):.2f}); the shield's junction model is a "
            "square box with four straight approaches"
        )
    j = INTERSECTION_LANES * w  # the family's box: half side two lane widths
    inner = j - w / 2  # a road's lane 0 lies this far right of the centre line
    turned = Frame(origin=(0.0, 0.0), angle=theta)
    e0 = pairs[order[0]][0]  # type: ignore[index]
    e1 = pairs[order[1]][0]  # type: ignore[index]
    cx = turned.to_map(*e0.start)[0] - inner
    cy = turned.to_map(*e1.start)[1] + inner
    c, s = math.cos(theta), math.sin(theta)
    frame = Frame(origin=(c * cx - s * cy, s * cx + c * cy), angle=theta)
    origins, lengths, entries, sumo_roads = [], [], [], []
    for r, (dx, dy) in enumerate(_DIRECTIONS):
        approach, exit_ = pairs[order[r]]  # type: ignore[index]
        nx, ny = -dy, dx  # left normal
        for e in (approach, exit_):
            px, py = frame.to_map(*e.start)
            side = px * nx + py * ny
            if abs(side + inner) > STRAIGHT_TOLERANCE:
                raise ConfigError(
                    f"junction {jid!r}: lane 0 of edge {e.id!r} lies {abs(side):.2f} m right of "
                    f"the junction's centre line, the map puts it {inner:g} m (the two "
                    "directions of an arm side by side, without a median)"
                )
        end_along = _along(frame, approach.end, dx, dy)
        start_along = _along(frame, exit_.start, dx, dy)
        for what, eid, at, want in (
            ("ends", approach.id, end_along, -j),
            ("begins", exit_.id, start_along, j),
        ):
            if abs(at - want) > BOX_TOLERANCE:
                raise ConfigError(
                    f"junction {jid!r}: edge {eid!r} {what} {abs(at):.2f} m from the junction's "
                    f"centre, the family's junction box reaches {j:g} m (two lane widths; "
                    f'tolerance {BOX_TOLERANCE} m): build the junction with radius="0"'
                )
        ins = _chain(approach, forward=False)
        outs = _chain(exit_, backward=False)
        far = -_along(frame, ins[0].start, dx, dy)
        edges, starts, ends = [], [], []
        for e in ins + outs:
            edges.append(e.id)
            starts.append(_along(frame, e.start, dx, dy) + far)
            ends.append(_along(frame, e.end, dx, dy) + far)
        length = ends[-1]
        origins.append((-dx * far - nx * inner, -dy * far - ny * inner))
        lengths.append(length)
        entries.append(far - j)
        sumo_roads.append(SumoRoad(tuple(edges), tuple(starts), tuple(ends)))
    reach = max(o for o in (max(abs(x), abs(y)) for x, y in origins))
    lo, hi = j + building_setback, reach + building_setback
    road = RoadMap(
        origin=torch.tensor(origins, dtype=torch.float32),
        direction=torch.tensor(_DIRECTIONS, dtype=torch.float32),
        num_lanes=torch.full((4,), INTERSECTION_LANES),
        length=torch.tensor(lengths, dtype=torch.float32),
        lane_width=w,
        junction_half_size=j,
        junction_entry_s=torch.tensor(entries, dtype=torch.float32),
        signal_group=torch.tensor([0, 1, 1, 0]),
        buildings=torch.tensor(
            [[lo, lo, hi, hi], [-hi, lo, -lo, hi], [-hi, -hi, -lo, -lo], [lo, -hi, hi, -lo]]
        ),
        radar_position=(0.0, 0.0),
        radar_range=radar_range,
    )
    return NetworkMap(road=road, roads=sumo_roads, frame=frame)


def _along(frame: Frame, point: tuple[float, float], dx: float, dy: float) -> float:
    """Progress of a network point along the map direction (dx, dy) from the map's origin."""
    px, py = frame.to_map(*point)
    return px * dx + py * dy

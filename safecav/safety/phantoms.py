"""Hidden (phantom) vehicles of a junction's crossing lanes, as rows and as a sight memory.

M rows per block: for every crossing approach lane, a vehicle at the nearest point
of the lane the ego cannot see (sensor range, buildings; with communication also the roadside
radar; other vehicles hide what lies behind them), moving at the fastest speed a vehicle can
have there (`phantom_speed`). Against a hidden vehicle the ego must either be able to stop
before the crossing (front role: a standing obstacle at the conflict point) or go first
(rear role): by default so far ahead of it that it could brake behind the ego (the paper's
h_b; a hidden car is assumed to be one that brakes for the CAV once it sees it), or, with
`phantom_rear="clear"`, clearing its path as against a known car. A phantom is placed anew
every step, no nearer than its row predicted, so its rear row asks only h(x_{t+1}) >= 0
(gamma dt = 1).

Sight memory (`SightMemory`, `phantoms`): what an agent saw empty stays empty but for its
worst-case refill, the last phantom driven on one step (`phantom_motion`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from safecav.compiling import nothing_selected
from safecav.safety.barriers import BIG, Rows
from safecav.safety.context import (
    Setting,
    as_index,
    at_egos,
    ego,
    per_ego,
    predict,
    trusted,
    veh,
)
from safecav.safety.junction import (
    clearing_rows,
    conflict_distances,
    ego_lateral_margin,
    exit_room,
    split_roles,
    waiting_at_red,
)
from safecav.safety.reductions import first_true
from safecav.safety.sightlines import first_hidden
from safecav.sim.sensing import segment_hits_boxes
from safecav.sim.vehicle import powertrain_accel


def radar_edge_now(obs, st: Setting) -> tuple[torch.Tensor, torch.Tensor]:
    """How far from its junction entry the radar's newest packet still vouches for each lane
    being empty, [B, A, M] [m] (below 0: not at all; see `RadarView`), and how fast the
    vehicle that may have come that far since drives, [B, A, M] [m/s]."""
    view = st.radar_view
    assert view is not None and st.channel is not None
    steps = torch.round(obs["radar_age"] / st.channel.dt).long()  # [B, A]
    known = steps < view.edge.shape[0]
    k = steps.clamp(max=view.edge.shape[0] - 1)
    edge = torch.where(known.unsqueeze(-1), view.edge.to(obs["radar_age"].dtype)[k], -torch.inf)
    return edge, view.speed.to(edge.dtype)[k]


NEAR_POINTS = (8,)
"""Where the building test of a lane's points stops and restarts (`_first_hidden`): first its
nearest point to test, then up to its 8th, then the rest, each only on the lanes that no
building hid before. From an ego on its approach the corner buildings mostly hide a crossing
lane at the first point it could see: at the intersection, B = 512, a shielded random driver
with communication, on every lane (6,144 of 6,144 nearest points hidden), so no later window
runs; without communication the nearest points are in sight and the later windows do the
work."""


def _first_hidden(obs, st: Setting, lanes: torch.Tensor) -> torch.Tensor:
    """Index of the nearest phantom sample point the ego cannot see on each of `lanes`
    [B, A, M] bool, [B, A, M] long: P (the points per lane) where it sees them all, and where
    the lane is not one of `lanes`.

    Own sensors: in range, and neither a building nor a known vehicle on the sight line (the
    sensors' own occlusion model: a vehicle hides what lies behind it within
    `occluder_radius_factor` of its width of its centre); with communication also the radar's
    disc when the ego is within radio range of it. Relayed detections are left out: fewer
    covered points put the phantoms nearer, which is safe. Occluders are widened for the
    unknown vehicles they may hide (below).

    Only the first hidden point counts, so the sight-line tests run only where they can move it:
    on the rows of `lanes`, in range, outside the radar's disc, nearer the junction than the
    first point out of sight by range (then than the first behind a building, for the
    vehicles). Every point tested is tested as it would be alone, with the same operations on
    the same values, so the index is the one of testing every point, bit for bit
    (tests/safety/test_phantom_coverage.py holds that full test as the reference).
    """
    road, geo = st.road, st.geometry
    out = torch.full(lanes.shape, geo.points.shape[1], dtype=torch.long, device=lanes.device)
    rb, ra, rm = lanes.nonzero(as_tuple=True)  # [R] rows, one per (episode, agent, lane)
    agents, num_lanes = lanes.shape[1], lanes.shape[2]
    owner = rb * agents + ra  # [R] the row's ego in [B * A]
    ex, ey = at_egos(ego(obs, "x"), owner), at_egos(ego(obs, "y"), owner)  # [R]
    pts = geo.points.to(ex.dtype)  # [M, P, 2]
    # Components apart: a trailing dimension of 2 makes every operation several times slower.
    lx = pts[..., 0].index_select(0, rm) - ex.unsqueeze(-1)  # [R, P]
    ly = pts[..., 1].index_select(0, rm) - ey.unsqueeze(-1)
    point_ok = geo.point_ok.index_select(0, rm)
    seen = (lx * lx + ly * ly <= st.sensor_range**2) & point_ok
    radar_seen = torch.zeros_like(seen)
    if st.comm and road.radar_position is not None and st.channel is None:
        radar = torch.tensor(road.radar_position, dtype=ex.dtype, device=ex.device)
        in_disc = ((pts - radar) ** 2).sum(-1) <= road.radar_range**2  # [M, P]
        pos_e = torch.stack([ego(obs, "x"), ego(obs, "y")], -1)  # [B, A, 2]
        served = ((pos_e - radar) ** 2).sum(-1) <= st.comm_range**2  # [B, A]
        radar_seen = in_disc.index_select(0, rm) & at_egos(served, owner).unsqueeze(-1)
    elif st.radar_view is not None:
        edge, _ = radar_edge_now(obs, st)
        edge = edge.reshape(-1).index_select(0, owner * num_lanes + rm)
        point_t = geo.point_t.index_select(0, rm)
        radar_seen = geo.radar_inside.index_select(0, rm) & (point_t <= edge.unsqueeze(-1))
    first = first_true(point_ok & ~(seen | radar_seen))  # [R] out of sight by range
    points = seen.shape[-1]
    cap = points if torch.compiler.is_compiling() or first.numel() == 0 else int(first.max())
    if 0 < cap < points:
        # Eagerly, the tests below run on the points before the furthest first point out of
        # range (the intersection, B = 512, a shielded random driver: 46-50 of 76); a compiled
        # graph keeps its fixed shapes. Same values, same operations: the same index.
        lx, ly, seen, radar_seen = lx[:, :cap], ly[:, :cap], seen[:, :cap], radar_seen[:, :cap]
    has_buildings = road.buildings is not None and road.buildings.numel() > 0
    index = torch.arange(seen.shape[-1], device=seen.device)
    test = seen & ~radar_seen & (index < first.unsqueeze(-1))
    # An unknown vehicle can hide a point too. It is unknown because a building or another
    # vehicle hides it, and a sight line that passes within its radius of it passes within
    # that radius of what hides it (the lines from the ego only converge towards it): widen
    # every occluder by the largest vehicle's radius.
    margin = st.occluder_radius_factor * st.vehicle.width if st.vehicle_occlusion else 0.0
    if has_buildings:
        grow = torch.tensor([-margin, -margin, margin, margin], dtype=ex.dtype)
        boxes = road.buildings.to(ex.dtype) + grow
        flat_pts = pts.view(-1, 2)

        def behind_building(rows: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
            """Whether a building hides point `at` of lane row `rows` (both [S] long), [S]."""
            p0 = torch.stack([ex.index_select(0, rows), ey.index_select(0, rows)], -1)
            p1 = flat_pts.index_select(0, rm.index_select(0, rows) * pts.shape[1] + at)
            return segment_hits_boxes(p0, p1, boxes)

        # Each lane's nearest point to test first: where a building hides it, nothing further
        # out needs a test, and the corner buildings hide it on most lanes (below).
        nearest = first_true(test)  # [R]
        ir = (nearest < test.shape[-1]).nonzero().squeeze(1)
        ip = nearest.index_select(0, ir)
        walls = behind_building(ir, ip)
        first = first.scatter_reduce(0, ir[walls], ip[walls], reduce="amin")
        # The lanes whose nearest point is in sight: their further points in windows by rank.
        rest = ir[~walls]
        if not nothing_selected(rest):
            rest_test = test.index_select(0, rest)
            rest_first = first.index_select(0, rest)
            rank = rest_test.cumsum(-1)  # 1 for a lane's nearest point to test, tested above
            bounds = (1, *NEAR_POINTS, seen.shape[-1])
            for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
                now = rest_test & (rank > lo) & (rank <= hi) & (index < rest_first.unsqueeze(-1))
                jr, jp = now.nonzero(as_tuple=True)
                walls = behind_building(rest.index_select(0, jr), jp)
                rest_first = rest_first.scatter_reduce(0, jr[walls], jp[walls], reduce="amin")
            first = first.index_copy(0, rest, rest_first)
        test = test & (index < first.unsqueeze(-1))
    if st.vehicle_occlusion:
        # Per ego [B * A, N]; first_hidden takes each row's from `owner`.
        ox = per_ego(veh(obs, "x") - ego(obs, "x").unsqueeze(-1))
        oy = per_ego(veh(obs, "y") - ego(obs, "y").unsqueeze(-1))
        radius = per_ego(st.occluder_radius_factor * veh(obs, "width") + margin)
        known = per_ego(obs["known"])
        first = torch.minimum(first, first_hidden(lx, ly, test, ox, oy, radius, known, owner))
    return out.index_put((rb, ra, rm), first)


NO_MEMORY = -1.0e6
"""`SightMemory.edge` of a lane about which nothing is remembered [m]."""


class SightMemory(NamedTuple):
    """What each agent remembers of every junction lane from its last step, [B, A, M] each:
    no vehicle it does not know now can be nearer the junction than `edge` (the distance of a
    vehicle's centre from the lane's junction entry, outwards [m]; `NO_MEMORY`: nothing
    remembered), and none beyond it drives faster than `speed` [m/s]."""

    edge: torch.Tensor
    speed: torch.Tensor


def empty_sight(batch: int, agents: int, lanes: int, device) -> SightMemory:
    """The memory at the start of an episode: nothing remembered."""
    edge = torch.full((batch, agents, lanes), NO_MEMORY, device=device)
    return SightMemory(edge=edge, speed=torch.zeros_like(edge))


def phantom_motion(vp, v: torch.Tensor, dt: float, substeps: int):
    """One step of an assumed hidden vehicle at speed `v` [m/s]: full throttle, never slower
    (as `RadarView` follows the radar's edge); its travel [m] and next speed [m/s]. The rows
    predict the phantom with it and the sight memory moves it with it, so that a lane that
    stays hidden brings its phantom exactly where its row assumed."""
    accel = powertrain_accel(vp, v, torch.ones_like(v), torch.zeros_like(v)).clamp(min=0.0)
    return predict(v, accel, dt, substeps)


class Phantoms(NamedTuple):
    """The nearest vehicle the ego might not see on every lane, [B, A, M] (see `phantoms`)."""

    pos: torch.Tensor  # [B, A, M, 2] where it stands [m]
    speed: torch.Tensor  # [B, A, M] how fast it may drive [m/s]
    has: torch.Tensor  # bool, a crossing approach lane with a part the ego cannot see
    by_radar: torch.Tensor  # bool, it stands at the retreating edge of the radar's last view
    crossing: torch.Tensor  # bool, the lane crosses the ego's road (and the ego is alive)
    t: torch.Tensor  # [B, A, M] its distance from the lane's junction entry, outwards [m]
    blocked: torch.Tensor  # bool, a car trusted to wait at its red light stands between it and
    # the junction (`trust_red_stop`): the lane has no phantom
    memory: SightMemory  # what to remember for the next step


class SightPhantoms(NamedTuple):
    """The phantoms of sight alone, [B, A, M] (see `sight_phantoms`)."""

    t: torch.Tensor  # distance from the lane's junction entry, outwards [m]
    speed: torch.Tensor  # how fast it may drive [m/s]
    has: torch.Tensor  # bool, a crossing approach lane with a part the ego cannot see
    by_radar: torch.Tensor  # bool, it stands at the retreating edge of the radar's last view
    crossing: torch.Tensor  # bool, the lane crosses the ego's road (and the ego is alive)


def sight_phantoms(obs, st: Setting) -> SightPhantoms:
    """Where sight alone puts each lane's phantom: at the nearest point the ego cannot see
    (`_first_hidden`, points every `phantom_spacing` from the junction entry outwards), at the
    fastest speed a vehicle can have there, or at the retreating edge of the radar's last view
    (with a channel). A lane seen whole has none (`has`), and stands for nothing unknown up to
    the lane's start."""
    road, geo = st.road, st.geometry
    road_e = as_index(ego(obs, "road"))
    alive = ego(obs, "alive") > 0.5
    dir_e = road.direction[road_e].unsqueeze(2)  # [B, A, 1, 2]
    dir_m = road.direction[geo.lane_road].to(dir_e.dtype)  # [M, 2]
    crossing = ((dir_e * dir_m).sum(-1).abs() < 0.5) & alive.unsqueeze(-1)  # [B, A, M]
    first = _first_hidden(obs, st, crossing)  # [B, A, M] nearest hidden point to the junction
    has = first < geo.points.shape[1]
    first = torch.where(has, first, 0)
    lane_ids = torch.arange(geo.points.shape[0], device=first.device)
    point_t = geo.point_t.to(dir_e.dtype)
    t_ph = point_t[lane_ids, first]  # [B, A, M]
    speed_ph = geo.point_speed.to(dir_e.dtype)[lane_ids, first]  # [B, A, M]
    # A lane seen whole: nothing unknown up to its start (the memory remembers that much).
    count = geo.point_ok.sum(-1)  # [M]
    last = (count - 1).clamp(min=0)
    t_end = (count.to(t_ph.dtype) * geo.spacing).expand_as(t_ph)
    t_ph = torch.where(has, t_ph, t_end)
    speed_ph = torch.where(has, speed_ph, geo.point_speed.to(t_ph.dtype)[lane_ids, last])
    by_radar = torch.zeros_like(has)
    if st.radar_view is not None:
        # Where the point before the first hidden one is the radar's, the hidden part begins
        # at the radar's retreating edge: the phantom stands there, as fast as the vehicle
        # that may have come that far, so that a packet that does not come moves it exactly
        # as its row predicts (a grid point, or a point's own speed, would let it jump nearer).
        edge, speed = radar_edge_now(obs, st)  # [B, A, M]
        prev = (first - 1).clamp(min=0)
        by_radar = (first > 0) & geo.radar_inside[lane_ids, prev] & (edge >= t_ph - geo.spacing)
        by_radar = by_radar & has
        back = (t_ph - edge).clamp(0.0, geo.spacing)
        t_ph = torch.where(by_radar, t_ph - back, t_ph)
        speed_ph = torch.where(by_radar, speed, speed_ph)
    return SightPhantoms(t_ph, speed_ph, has, by_radar, crossing)


def phantoms(obs, st: Setting, memory: SightMemory | None = None) -> Phantoms:
    """Where each crossing approach lane's phantom stands, and how fast it may drive.

    From sight: the nearest point the ego cannot see (`_first_hidden`, points every
    `phantom_spacing` from the junction entry outwards), at the fastest speed a vehicle can
    have there. With `memory` (the last step's): what was seen empty stays empty but for its
    worst-case refill, the last phantom driven on one step (`phantom_motion`), so the phantom
    stands at the further of the two, a continuous frontier that never comes nearer than its
    row predicted; its speed is the lower of the two bounds where sight places it (both bound
    every vehicle beyond it). Known vehicles: no hidden vehicle overlaps one (the phantom stands
    behind a known car's body, never in it), and none passes a car trusted to wait at its red
    light (`trust_red_stop`), so a lane with such a car at or before the phantom has none: the
    assumptions that vehicles do not drive through each other, and that a car behind a waiting
    car stays behind it. The memory handed on is the phantom, but no further out than any
    known vehicle of the lane (at the fastest speed a vehicle can have there), so that a known
    vehicle that is hidden next step stays covered.
    """
    road, geo, vp, p = st.road, st.geometry, st.vehicle, st.params
    t_ph, speed_ph, has, by_radar, crossing = sight_phantoms(obs, st)
    lane_ids = torch.arange(geo.points.shape[0], device=t_ph.device)
    last = (geo.point_ok.sum(-1) - 1).clamp(min=0)  # [M]
    if memory is not None:
        remembered = memory.edge > 0.5 * NO_MEMORY
        travel, v_next = phantom_motion(vp, memory.speed, p.dt, st.substeps)
        t_kept = torch.where(remembered, memory.edge - travel, NO_MEMORY)
        kept = t_kept > t_ph
        bound = torch.where(remembered, torch.minimum(speed_ph, v_next), speed_ph)
        speed_ph = torch.where(kept, v_next, bound)
        t_ph = torch.where(kept, t_kept, t_ph)
    # Known vehicles of each lane [B, A, N, M]: centre distance from the entry, at the
    # vehicle's foremost (a stale one may have come nearer), and half length.
    tr = trusted(obs, st)
    road_o = torch.where(obs["known"], as_index(veh(obs, "road")), 0).clamp(0, road.num_roads - 1)
    t_o = (road.junction_entry_s[road_o] - tr.s_rear).unsqueeze(-1)
    d_o = veh(obs, "d").unsqueeze(-1)
    offset = road.lane_offset(geo.lane_index).to(d_o.dtype)  # [M]
    reach = 0.5 * (road.lane_width + veh(obs, "width")).unsqueeze(-1) + tr_lateral(tr)
    in_lane = obs["known"].unsqueeze(-1) & (road_o.unsqueeze(-1) == geo.lane_road)
    in_lane = in_lane & ((d_o - offset).abs() < reach)
    half = 0.5 * (veh(obs, "length").unsqueeze(-1) + vp.length)  # bodies touch within this
    # No hidden vehicle inside a known one: twice, for a queue of two.
    for _ in range(2):  # a fixed count, not a loop over vehicles
        inside = in_lane & ((t_o - t_ph.unsqueeze(2)).abs() < half)
        t_ph = torch.maximum(t_ph, torch.where(inside, t_o + half, -torch.inf).amax(2))
    blocked = torch.zeros_like(has)
    if st.trust_red_stop:
        waiting = waiting_at_red(obs, st, tr.own).unsqueeze(-1) & in_lane
        blocked = (waiting & (t_o - half <= t_ph.unsqueeze(2))).any(2) & has
    # The memory: no further out than a known vehicle of the lane, at the fastest speed a
    # vehicle can have there (it may be hidden next step).
    # (Vehicles already past the entry are in the junction box, which no phantom covers.)
    t_known = torch.where(in_lane & (t_o >= 0.0), t_o, torch.inf).amin(2)  # [B, A, M]
    capped = t_known < t_ph
    index = (torch.where(capped, t_known, 0.0) / geo.spacing).floor().long()
    index = torch.minimum(index, last)
    v_known = geo.point_speed.to(t_ph.dtype)[lane_ids, index]
    memory_next = SightMemory(
        edge=torch.where(capped, t_known, t_ph), speed=torch.where(capped, v_known, speed_ph)
    )
    outward = ((geo.points[:, 1] - geo.points[:, 0]) / geo.spacing).to(t_ph.dtype)  # [M, 2]
    pos_ph = geo.points[:, 0].to(t_ph.dtype) + t_ph.unsqueeze(-1) * outward
    has = has & ~blocked
    return Phantoms(pos_ph, speed_ph, has, by_radar, crossing, t_ph, blocked, memory_next)


def tr_lateral(tr) -> torch.Tensor | float:
    """How far a known vehicle's lateral offset may be from the one reported [m], [B, A, N, 1]
    (or a number)."""
    lateral = tr.lateral
    return lateral.unsqueeze(-1) if isinstance(lateral, torch.Tensor) else lateral


def phantom_rows(
    obs, st: Setting, memory: SightMemory | None = None
) -> tuple[Rows, Rows, SightMemory]:
    """One row per crossing approach lane for the nearest vehicle the ego might not see, and
    the sight memory for the next step (`phantoms`)."""
    road, vp, p, geo = st.road, st.vehicle, st.params, st.geometry
    ph = phantoms(obs, st, memory)
    pos_ph, speed_ph, has, crossing = ph.pos, ph.speed, ph.has, ph.crossing
    dir_e = road.direction[as_index(ego(obs, "road"))].unsqueeze(2)  # [B, A, 1, 2]
    dir_m = road.direction[geo.lane_road].to(dir_e.dtype)  # [M, 2]
    pos_e = torch.stack([ego(obs, "x"), ego(obs, "y")], -1).unsqueeze(2)
    dist_e, dist_o = conflict_distances(pos_ph - pos_e, dir_e, dir_m, crossing)
    m_e = ego_lateral_margin(obs, st)  # [G, B, A, 1]

    def exp(x: torch.Tensor) -> torch.Tensor:  # [B, A, M] -> [1, B, A, M]
        return x.unsqueeze(0)

    passed_e = exp(dist_e) < -0.5 * (vp.length + vp.width)
    valid = exp(has) & ~passed_e
    zero = torch.zeros(valid.shape, dtype=dir_e.dtype, device=dir_e.device)
    pen = BIG * (~valid).to(zero.dtype)
    ones = torch.ones_like(valid)
    # Front role: a hidden vehicle may stand anywhere across the ego's path; stop before it.
    stand = Rows(
        pen=pen,
        front=ones,
        gap=exp(dist_e),
        half=zero + 0.5 * (vp.length + vp.width),
        v_other=zero,
        v_next=zero,
        travel=zero,
        gdt=zero + st.gamma_dt,
        phantom=zero + 1.0,
    )
    v_ph = zero + exp(speed_ph)
    travel, v_next = phantom_motion(vp, v_ph, p.dt, st.substeps)
    ahead = Rows(
        pen=pen,
        front=~ones,
        gap=exp(dist_o - dist_e),
        half=zero + vp.length + vp.width + m_e,
        v_other=v_ph,
        v_next=v_next,
        travel=travel,
        gdt=zero + 1.0,
        phantom=zero + 1.0,
    )
    v = ego(obs, "speed").unsqueeze(-1).unsqueeze(0)
    if st.phantom_rear != "clear":
        return (*split_roles(stand, ahead, v, p), ph.memory)
    # A hidden vehicle is as long and wide as the ego's model of a vehicle.
    remaining = exp(dist_e) + 0.5 * (vp.length + vp.width)
    reach = exp(dist_o) - (0.5 * (vp.length + vp.width) + p.buffer) - m_e
    ahead, h_rear = clearing_rows(remaining, reach, reach - travel, v_ph, v_next, pen, obs, st, 1.0)
    h_rear = torch.where(remaining > exp(exit_room(obs, st)).unsqueeze(-1), -BIG, h_rear)
    return (*split_roles(stand, ahead, v, p, h_rear), ph.memory)

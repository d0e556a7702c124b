"""The pull-out of a slow car from behind a standing one: a 2-D swept-box check.

A car stopped behind a standing vehicle leaves by turning into the next lane, and its path
tracker needs forward travel to turn it. Along its lane the paper's 1-D front row forbids that
travel: it wants the full following distance to the car ahead, however far the ego has turned
away from it. This module measures instead how far the ego can progress along its road, on the
path its tracker steers towards the target lane, before its box (widened by `MARGIN`) touches
the standing car's: the free progress of the pull-out. The standing car's front row takes it
as its gap (`relevant.same_road_rows`), so the QP, the exit check and the fallback treat it as
any other row, and the row asks the ego to be able to stop on its path before the contact.

The path: by the kinematic bicycle model its shape depends only on the distance driven and
the tracker's look-ahead, which grows with speed (`ControlParams`); a longer look-ahead turns
the car away more gently, so its corners come nearer the standing car. The path is followed
from the ego's pose in steps of `STEP` metres with the simulator's own pure pursuit and bicycle
step, at the look-ahead of the fastest speed the ego can reach within the step (braking
afterwards only shortens it); `MARGIN` covers the difference from the simulator's sub-steps
(a crawl drives about 0.1 m per sub-step, and a fast car's look-ahead is long, its path straight:
steering held for a sub-step moves it little). A standing car comes no nearer (there is no
reverse), so its box now bounds where it is for the rest of the step and the stop that may
follow. A path that has neither touched it nor left its side within `LENGTH` counts as
touching it at its end.
"""

from __future__ import annotations

import dataclasses

import torch

from safecav.compiling import nothing_selected
from safecav.safety.context import Setting, as_index, ego, full_throttle, veh
from safecav.sim.collision import pair_overlap
from safecav.sim.control import ControlParams, pursuit_steering, pursuit_target
from safecav.sim.road import RoadMap
from safecav.sim.vehicle import VehicleParams, bicycle_step

STEP = 0.25
"""Path length between the poses the check tests [m]."""
LENGTH = 12.0
"""Path length the check follows [m]: a pull-out passes a standing car within it."""
MARGIN = 0.25
"""How much the ego's box is widened on each side for the check [m]."""
CLEAR = 1.0e3
"""Free progress of a path that never touches the standing car [m] (finite: the rows' terms
take differences of gaps)."""


def pull_out_progress(
    x: torch.Tensor,  # [E] ego centre [m] (E: any leading dims, the same for every input)
    y: torch.Tensor,  # [E]
    heading: torch.Tensor,  # [E] [rad]
    d: torch.Tensor,  # [E] lateral offset on its road [m]
    s: torch.Tensor,  # [E] progress on its road [m]
    road_id: torch.Tensor,  # [E] long
    target_lane: torch.Tensor,  # [G, E] the lane each group steers to (long)
    other: tuple[torch.Tensor, ...],  # (x, y, heading, length, width, s, d) of the standing
    # car, [E]
    speed: torch.Tensor,  # [E] the fastest speed the ego reaches within the step [m/s]
    road: RoadMap,
    vp: VehicleParams,
    cp: ControlParams,
) -> torch.Tensor:
    """Free progress along the road of each group's pull-out path, [G, E] [m] (`CLEAR` where
    the path passes the standing car within `LENGTH`)."""
    g = target_lane.shape[0]

    def rep(t: torch.Tensor) -> torch.Tensor:  # [E...] -> [G, E...]
        return t.unsqueeze(0).expand(g, *t.shape)

    px, py, psi, dd, rid = rep(x), rep(y), rep(heading), rep(d), rep(road_id)
    ox, oy, oh, ol, ow, os, od = (rep(t) for t in other)
    v_ref = rep(speed)
    one = torch.ones_like(px)
    # Everything about the standing car and the road is fixed along the path: taken once.
    ego_half = (0.5 * (one * (vp.length + 2 * MARGIN)), 0.5 * (one * (vp.width + 2 * MARGIN)))
    standing = (torch.cos(oh), torch.sin(oh), ol / 2, ow / 2)
    frenet = road.frame(rid).frenet

    s0 = rep(s)
    # The path does not depend on the standing car: it is followed first, one pose per STEP
    # (steps of STEP seconds at unit speed are STEP metres; the look-ahead is v_ref's), and
    # every pose is tested against the car at once afterwards.
    target = pursuit_target(road, cp, rid, v_ref, target_lane)
    steps = int(round(LENGTH / STEP))
    no_accel = torch.zeros_like(px)
    s_now, _ = frenet(px, py)  # (the first pose's d is the observed one)
    xs, ys, headings, progress = [px], [py], [psi], [s_now]
    for _ in range(steps + 1):  # a fixed count of path steps, not a loop over vehicles
        steer = pursuit_steering(vp, target, dd, psi)
        px, py, psi, _ = bicycle_step(vp, px, py, psi, one, no_accel, steer, STEP)
        s_now, dd = frenet(px, py)
        xs.append(px)
        ys.append(py)
        headings.append(psi)
        progress.append(s_now)
    # Poses 0..steps are tested; the last one only ends the path.
    path_x, path_y = torch.stack(xs[:-1]), torch.stack(ys[:-1])  # [steps + 1, G, E]
    path_psi = torch.stack(headings[:-1])
    cos_psi, sin_psi = torch.cos(path_psi), torch.sin(path_psi)
    hit = pair_overlap(ox - path_x, oy - path_y, (cos_psi, sin_psi, *ego_half), standing)
    touched = hit.any(0)
    first = hit.to(torch.uint8).argmax(0, keepdim=True)  # the first pose that touches
    # The progress of the last pose before it (the observed s before the first pose).
    before = torch.stack([s0, *progress[:-2]])
    reached = before.gather(0, first).squeeze(0)
    free = torch.where(touched, reached - s0, torch.full_like(px, CLEAR))
    # Not touched, but still beside or behind it at the path's end: touching it there.
    s_end = s_now
    rel = psi - road.heading[rid]
    reach = 0.5 * (vp.length * rel.sin().abs() + vp.width * rel.cos().abs())
    beside = (dd - od).abs() < reach + 0.5 * ow + MARGIN
    behind = s_end - 0.5 * vp.length < os + 0.5 * ol + MARGIN
    free = torch.where(~touched & beside & behind, s_end - s0, free)
    return free.clamp(min=0.0)


def pull_out_rows(obs, st: Setting, front, tr, same, ds_f, ds_r, half, lo_occ, hi_occ, mine):
    """The front row of the standing vehicle nearest ahead of the ego in its lanes, for the
    groups whose target lane that vehicle does not occupy, as the free progress of their
    pull-out path (`pull_out_progress`): the row's gap is that progress (plus the half
    lengths the row subtracts), the vehicle stands. Only a vehicle the ego knows exactly (its
    own sensing, or the perfect channel) and that stands at its fastest estimate."""
    road, geo = st.road, st.geometry
    road_e = as_index(ego(obs, "road"))
    v = ego(obs, "speed")
    alive = ego(obs, "alive") > 0.5
    bumper = ds_f - half.squeeze(0)  # [B, A, N]
    cand = same & (ds_r > 0) & (mine.squeeze(0) > 0.5) & (tr.v_rear <= st.stopped_speed)
    cand = cand & tr.own & (bumper < LENGTH)
    best, lead = torch.where(cand, bumper, torch.inf).min(-1)  # [B, A]
    has_lead = (best < torch.inf) & alive
    target = ego(obs, "target_lane").unsqueeze(0) + geo.delta  # [G, B, A]
    lanes = road.num_lanes[road_e].unsqueeze(0)

    def at_lead(x: torch.Tensor) -> torch.Tensor:  # [B, A, N] -> [B, A]
        return x.gather(-1, lead.unsqueeze(-1)).squeeze(-1)

    away = (target < at_lead(lo_occ.squeeze(0))) | (target > at_lead(hi_occ.squeeze(0)))
    need = has_lead.unsqueeze(0) & away & (target >= 0) & (target < lanes)  # [G, B, A]

    poses = [
        ego(obs, "x"),
        ego(obs, "y"),
        torch.atan2(ego(obs, "sin_heading"), ego(obs, "cos_heading")),
        ego(obs, "d"),
        ego(obs, "s"),
        road_e,
    ]
    other = [at_lead(veh(obs, k)) for k in ("x", "y", "heading", "length", "width", "s", "d")]
    # The fastest speed within the step sets the look-ahead of the path (`pullout.py`).
    v_top = v + full_throttle(st.vehicle, v).clamp(min=0.0) * st.params.dt
    args = (road, st.vehicle, st.control)
    # Only the paths of the groups that need one, each a lane of its own (compiled too, as a
    # part of data-dependent size: every agent's path made the compiled shield 25 ms slower
    # at highway-hard B = 512, where few agents ever need one).
    ig, ib, ia = need.nonzero(as_tuple=True)
    if nothing_selected(ig):
        return front
    free = torch.full(target.shape, CLEAR, dtype=v.dtype, device=v.device)
    sub = pull_out_progress(
        *(x[ib, ia] for x in poses),
        target.long()[ig, ib, ia].unsqueeze(0),
        tuple(x[ib, ia] for x in other),
        v_top[ib, ia],
        *args,
    )
    free = free.index_put((ig, ib, ia), sub[0])
    n = ds_f.shape[-1]
    mask = need.unsqueeze(-1) & (torch.arange(n, device=v.device) == lead.unsqueeze(-1))
    shape = torch.broadcast_shapes(mask.shape, front.gap.shape)

    def put(x, value):
        return torch.where(mask, value, x.expand(shape) if isinstance(x, torch.Tensor) else x)

    zero = torch.zeros((), dtype=v.dtype, device=v.device)
    return dataclasses.replace(
        front,
        gap=put(front.gap, free.unsqueeze(-1) + half),
        v_other=put(front.v_other, zero),
        v_next=put(front.v_next, zero),
        travel=put(front.travel, zero),
    )

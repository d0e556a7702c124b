"""The vehicle that may be hidden behind the ego in the lane a lane change goes to.

A lane change cuts in front of whatever drives in its target lane behind the ego, seen or not:
the rows of `hidden_rear_rows` assume a vehicle at the nearest point of that lane the ego's own
sensors cannot see, at `ShieldConfig.hidden_speed` (a stated speed limit), which the change
must leave a safe gap. They take the rear block's columns of the road phantoms
(`relevant.range_phantom_rows` has the front block's).
"""

from __future__ import annotations

import math

import torch

from safecav.safety.barriers import BIG, Rows
from safecav.safety.context import Setting, as_index, at_egos, ego, per_ego, veh
from safecav.safety.reductions import first_true
from safecav.safety.sightlines import first_hidden

HIDDEN_STEP = 4.0
"""Spacing of the points behind the ego where a hidden vehicle is looked for [m]."""


def hidden_rear_rows(obs, st: Setting, r_lo, r_hi, lo_occ, hi_occ, same, ds) -> Rows:
    """The vehicle that may be hidden behind the ego in the lane a lane change goes to,
    [G, B, A, L] rear rows (L: the lanes of the road, as the range phantoms' columns): at the
    nearest point of that lane behind the ego that its own sensors cannot see (out of range,
    or a known vehicle on the sight line, widened as `phantoms._first_hidden` widens them), at
    `hidden_speed` and no faster (the stated assumption: a speed limit of the road). A lane
    change cuts in front of it, so its row is fresh (it must hold after the step); none where a
    known vehicle of that lane stands between (it cannot be passed; its own row covers what is
    behind it; `ds` [m] is its foremost distance ahead, negative behind), and none for a lane
    the ego's body already reaches into. Without it a CAV that pulls out of a queue, its view
    behind shadowed by the car behind it, cut in front of a fast car it could not see."""
    road, vp, geo = st.road, st.vehicle, st.geometry
    num = road.max_lanes
    dev = ds.device
    lanes = torch.arange(num, device=dev)
    lane_f = lanes.to(ds.dtype)
    s_e, road_e = ego(obs, "s"), as_index(ego(obs, "road"))
    x_e, y_e = ego(obs, "x"), ego(obs, "y")
    count = int(math.ceil(st.sensor_range / HIDDEN_STEP))
    back = HIDDEN_STEP * torch.arange(1, count + 1, device=dev, dtype=ds.dtype)  # [P]
    # Only the lane a lane change goes to, outside the lanes the ego's body reaches into, gets
    # a row (the other lanes' rows are switched off, whatever their gap).
    alive = (ego(obs, "alive") > 0.5).unsqueeze(-1)
    exists = lanes.view(1, 1, -1) < road.num_lanes[road_e].unsqueeze(-1)
    target = (ego(obs, "target_lane").unsqueeze(0) + geo.delta).unsqueeze(-1)  # [G, B, A, 1]
    changing = (geo.delta != 0).unsqueeze(-1)  # [G, 1, 1, 1]
    mine = (lane_f >= r_lo.unsqueeze(-1)) & (lane_f <= r_hi.unsqueeze(-1))  # [1, B, A, L]
    wanted = alive & exists & ((lane_f == target) & changing).any(0) & ~mine.squeeze(0)
    # The points of the wanted lanes only, one row [P] per (episode, agent, lane): [R]
    # indices into the flat [B * A * L] lanes and [B * A] egos.
    shape = wanted.shape
    flat = wanted.view(-1).nonzero().squeeze(1)
    ego_of = torch.div(flat, num, rounding_mode="floor")
    lane_of = flat - ego_of * num

    def pick(x: torch.Tensor) -> torch.Tensor:  # [B, A] -> [R, 1]
        return at_egos(x, ego_of).unsqueeze(-1)

    s_pts = pick(s_e) - back  # [R, P]
    d_pts = road.lane_offset(lane_of).to(ds.dtype).unsqueeze(-1)  # [R, 1]
    px, py = road.frame(pick(road_e)).cartesian(s_pts, d_pts)
    lx, ly = px - pick(x_e), py - pick(y_e)  # relative to the ego
    seen = lx * lx + ly * ly <= st.sensor_range**2
    on_road = s_pts >= 0.0
    first = first_true(~seen & on_road)  # [R] the first point out of range
    if st.vehicle_occlusion:
        ox, oy = veh(obs, "x") - x_e.unsqueeze(-1), veh(obs, "y") - y_e.unsqueeze(-1)
        margin = st.occluder_radius_factor * vp.width
        radius = st.occluder_radius_factor * veh(obs, "width") + margin
        # Only points in range on the road need the sight-line test.
        per = [per_ego(x) for x in (ox, oy, radius, obs["known"])]
        behind = first_hidden(lx, ly, seen & on_road, *per, ego_of)
        first = torch.minimum(first, behind)
    gap_r = back[first.clamp(max=count - 1)]  # [R] centre distance behind the ego
    # A known vehicle of the lane between the ego and that point stands between ([R, N]).
    lane_r = lane_f.index_select(0, lane_of).unsqueeze(-1)  # [R, 1]
    ds_r = at_egos(ds, ego_of)
    lo_r, hi_r = at_egos(lo_occ.squeeze(0), ego_of), at_egos(hi_occ.squeeze(0), ego_of)
    occupies = (lo_r <= lane_r) & (hi_r >= lane_r)
    nearer = at_egos(same, ego_of) & occupies & (ds_r < 0) & (-ds_r < gap_r.unsqueeze(-1))
    valid = torch.zeros(shape, dtype=torch.bool, device=dev).view(-1)
    valid = valid.index_put((flat,), (first < count) & ~nearer.any(-1)).view(shape).unsqueeze(0)
    # Lanes without a row keep a placeholder gap: their row is switched off (pen >= BIG / 2).
    gap = torch.full(shape, HIDDEN_STEP, dtype=ds.dtype, device=dev).view(-1)
    gap = gap.index_put((flat,), gap_r).view(shape)  # [B, A, L]
    apply = valid & changing & (lane_f == target)
    v = torch.full_like(gap, float(st.hidden_speed)).unsqueeze(0)
    zero = torch.zeros_like(v)
    return Rows(
        pen=BIG * (~apply).to(ds.dtype),
        front=torch.zeros_like(v, dtype=torch.bool),
        gap=gap.unsqueeze(0),
        half=zero + vp.length,
        v_other=v,
        v_next=v,
        travel=v * st.params.dt,
        gdt=zero + 1.0,
        fresh=zero + 1.0,
        phantom=zero + 1.0,
    )

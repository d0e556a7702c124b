"""What the shield does for an agent that has no safe action.

Algorithm 2's emergency stop brakes fully whatever follows. With `ShieldConfig.fallback =
"least-violating"` the agent instead keeps its lane with the acceleration between full brake and
none (it slows down or holds its speed, never speeds up into what it cannot keep; widened to full
throttle for an ego going first at a crossing) that violates the keep-lane barrier rows least,
lexicographically: no front row (real or assumed vehicle) may be violated more than at full brake
(a car in front cannot be undone), then the rear rows least (a car behind can still brake), then
the firmest braking. Front violations only grow with u and rear ones only shrink, so the answer
is closed-form (`least_violating`): the largest u no front row objects to, lowered to the
smallest u the rear rows are content with. Full braking wins whenever a front row is broken.
`fallback_control` picks the bounds of that search for every agent in an emergency.
"""

from __future__ import annotations

import torch

from safecav.compiling import nothing_selected
from safecav.safety.action_qps import QPData
from safecav.safety.barriers import BIG, BarrierParams, band_terms, block_slopes
from safecav.safety.context import full_brake, full_throttle

# The exit check moved to exits.py; these names stay importable from here for the callers that
# import them from this module (envs/batched.py, benchmarks/shield_safety.py,
# tests/safety/test_safety_pull_out.py) until they import them from exits.py.
from safecav.sim.vehicle import VehicleParams


def least_violating(
    c_front: torch.Tensor,  # [E, J] paper-barrier terms of the front rows (RowTerms.c); E: any
    # leading dims (the agents in an emergency, or every agent [B, A])
    c_rear: torch.Tensor,  # [E, J]
    gap_front: torch.Tensor,  # [E, J] gap-barrier terms (RowTerms.h_gap)
    gap_rear: torch.Tensor,  # [E, J]
    v: torch.Tensor,  # [E] ego speed [m/s]
    lb: torch.Tensor,  # [E] full-brake acceleration (>= -v/dt) [m/s^2]
    ub: torch.Tensor,  # [E] highest acceleration allowed [m/s^2]
    p: BarrierParams,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The least-violating acceleration [E] and its violation of the rows [E] [m].

    Lexicographic: no front row is violated more than at full brake, then the rear rows are
    violated least, then the firmest braking. Rows are linearised over [lb, ub] as the QP's
    rows are (chord / tangent of (v + u dt)^2, never optimistic).
    """
    slope, t0, delta = band_terms(v, lb, ub, p.dt)
    g_f, g_r, g_gf, g_gr = block_slopes(slope, p)
    cq = p.c2 / (2.0 * p.a_max)
    # Rows g u <= h; front rows have g > 0 (they bound u from above), rear rows g < 0.
    g = torch.cat(
        [
            g_f.unsqueeze(-1).expand_as(c_front),
            g_r.unsqueeze(-1).expand_as(c_rear),
            torch.full_like(gap_front, g_gf),
            torch.full_like(gap_rear, g_gr),
        ],
        -1,
    )  # [E, 4J]
    h = torch.cat(
        [
            c_front - (cq * (t0 + delta)).unsqueeze(-1),
            c_rear + (cq * t0).unsqueeze(-1),
            gap_front,
            gap_rear,
        ],
        -1,
    )
    # Rows switched off carry a penalty of BIG in h: they never bind.
    valid = h < 0.5 * BIG
    front, rear = valid & (g > 0), valid & (g < 0)
    safe_g = torch.where(valid & (g != 0), g, torch.ones_like(g))
    brk = h / safe_g  # a front row holds up to brk, a rear row from brk on
    lo = lb.unsqueeze(-1)
    # A front row already broken at full brake breaks more with any other control.
    cap = torch.where(g * lo > h, lo, brk)
    top = torch.where(front, cap, torch.inf).amin(-1)
    top = torch.minimum(torch.maximum(top, lb), ub)
    need = torch.where(rear, brk, -torch.inf).amax(-1)
    pick = torch.minimum(top, torch.maximum(need, lb))
    excess = (g * pick.unsqueeze(-1) - h).clamp(min=0.0)
    return pick, torch.where(valid, excess, 0.0).sum(-1)


def fallback_control(
    data: QPData,  # the QPs of every agent and action (`Shield.qp_data`)
    emergency: torch.Tensor,  # [B, A] bool, the agents without a safe action
    v: torch.Tensor,  # [B, A] ego speed [m/s]
    vehicle: VehicleParams,
    params: BarrierParams,
    fallback: str,  # ShieldConfig.fallback
    same_road_columns: int,  # row columns of the ego's road (`RowColumns.same_road`)
    clear_columns: slice | None,  # row columns of the "clear" crossing rows, None: none
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-violating keep-lane acceleration of the agents in an emergency [B, A] [m/s^2]
    (nan elsewhere) and its violation of the rows, summed [B, A] [m] (0 elsewhere)."""
    # Only the agents in an emergency (a few per step), compiled too as a part of
    # data-dependent size (on fixed shapes every agent's fallback cost 0.67 ms per step
    # at highway-hard B = 512, where most steps have none).
    idx = emergency.nonzero(as_tuple=True)
    if nothing_selected(idx[0]):
        return torch.full_like(v, float("nan")), torch.zeros_like(v)

    def pick(x: torch.Tensor) -> torch.Tensor:
        return x[idx]

    vp, dt = vehicle, params.dt
    ve = pick(v)
    lb = torch.maximum(full_brake(vp, ve), -ve / dt)
    # The fallback slows down or holds its speed: measured at the intersection with the
    # paper's rear barrier, accelerating to stay ahead of a crossing car's worst case drove
    # cars into the junction in front of the red-light runner (docs/benchmarks.md).
    ub = torch.maximum(torch.zeros_like(ve), lb)
    if fallback == "full-brake":
        ub = lb
    else:
        # Near crossing traffic (a real or an assumed crossing vehicle has a row), stopping
        # short of the conflict zone is the one recoverable option: braking less to spare
        # a car behind drove cars into the red-light runner's path (docs/benchmarks.md).
        # Unless the ego goes first ("clear" rows): then braking stops it in the other's
        # path, and it may accelerate to clear as far as the rows in front allow.
        near = {}
        for block in ("front", "rear"):
            valid = data[block].valid[..., same_road_columns:]
            if valid.shape[-1]:
                near[block] = pick(valid.expand(3, *valid.shape[1:])[0].any(-1))
        if near:
            crossing = near["front"] | near["rear"]
            ub = torch.where(crossing, lb, ub)
            if clear_columns is not None:
                going = data["rear"].valid[..., clear_columns]
                going = pick(going.expand(3, *going.shape[1:])[0].any(-1))
                top = torch.maximum(full_throttle(vp, ve), lb)
                ub = torch.where(going, top, ub)
    tf, tr = data["terms_front"], data["terms_rear"]
    u_e, viol_e = least_violating(
        pick(tf.c[0]),
        pick(tr.c[0]),
        pick(tf.h_gap[0]),
        pick(tr.h_gap[0]),
        ve,
        lb,
        ub,
        params,
    )
    u = torch.full_like(v, float("nan")).index_put(idx, u_e)
    return u, torch.zeros_like(v).index_put(idx, viol_e)

"""The CBF-QP safety shield: which actions of every CAV are safe, batched over [B, A, K].

    shield = Shield(ShieldConfig(), env.scenario, env.config, mode="mask", comm=env.comm,
                    channel=env.channel, device=env.device)
    res = shield.solve(obs, info["available_actions"])   # a ShieldResult
    # mask mode (the paper): choose among res.safe, env.emergency_stop where res.emergency;
    #   res.nominal_safe also demands that the action's nominal control meets every row.
    # filter mode: apply res.u of the chosen action (pedals_for_action(..., accel_override)).
    qp = export_qps(env)  # the same QPs in qpsolvers' conventions, for any solver

Modules: `config` (ShieldConfig, its presets, the shield modes), `shield` (the Shield: result,
Safety_Checking), `action_qps` (each action's QP from the rows, and the qpsolvers export),
`relevant` and `junction` (which vehicles each action must respect, as barrier rows, from the
observation only), `columns` (what each row column stands for), `barriers` (the paper's safety
distances and the discrete CBF rows), `bands` (admissible accelerations), `qp` (the exact
batched scalar QP solver), `fallback` (the control of an agent without a safe action), `exits`
(safe-set exits of an executed step).
"""

from safecav.safety.barriers import following_distance, leading_distance
from safecav.safety.config import SHIELD_MODES, SHIELD_PRESETS, ShieldConfig, shield_preset
from safecav.safety.qp import solve_interval_qp
from safecav.safety.shield import Shield, ShieldResult, export_qps

__all__ = [
    "SHIELD_MODES",
    "SHIELD_PRESETS",
    "shield_preset",
    "Shield",
    "ShieldConfig",
    "ShieldResult",
    "export_qps",
    "following_distance",
    "leading_distance",
    "solve_interval_qp",
]

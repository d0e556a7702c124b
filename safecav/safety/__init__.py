"""The CBF-QP safety shield: which actions of every CAV are safe, batched over [B, A, K].

`Shield(ShieldConfig(), env).solve(obs, info["available_actions"])` returns a `ShieldResult`;
`export_qps(env)` returns the QPs in qpsolvers' conventions for checking with any solver.
"""

from safecav.safety.barriers import following_distance, leading_distance
from safecav.safety.qp import solve_interval_qp
from safecav.safety.shield import Shield, ShieldConfig, ShieldResult, export_qps

__all__ = [
    "Shield",
    "ShieldConfig",
    "ShieldResult",
    "export_qps",
    "following_distance",
    "leading_distance",
    "solve_interval_qp",
]

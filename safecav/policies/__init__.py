"""The policy registry: every driver of the project is built from its name here.

`make_policy(name, env, seed)` builds a registered policy for a `BatchedEnv` (or any env with
the same attributes, e.g. the SUMO backend's); `make_policy(None, env, seed, checkpoint=RUN)`
the trained agents of a run folder. The CLI, the harness, the SUMO evaluation and the
benchmarks build their policies only through it.

Adding a policy: write `safecav/policies/<name>.py` with a factory `(env, seed) -> Policy`
(safecav/policies/base.py) and add one line to `POLICIES` below; or, from outside the package,
call `register_policy(name, factory)`.
"""

from __future__ import annotations

from pathlib import Path

from safecav.config import ConfigError
from safecav.policies.base import Policy, PolicyFactory
from safecav.policies.idm_mobil import idm_mobil_policy
from safecav.policies.planner import planner_policy
from safecav.policies.reference import aggressive_policy, keep_lane_policy, random_policy
from safecav.policies.trained import trained_policy

POLICIES: dict[str, PolicyFactory] = {
    "random": random_policy,
    "keep-lane": keep_lane_policy,
    "aggressive": aggressive_policy,
    "idm-mobil": idm_mobil_policy,
    "planner": planner_policy,
}
"""Registered policy factories by name (the CLI's `--policy` choices)."""


def policy_names() -> tuple[str, ...]:
    """The names `make_policy` accepts, in registration order."""
    return tuple(POLICIES)


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Add `factory` under `name`; a name already taken is an error (no silent replacement)."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"a policy name must be a non-empty string, got {name!r}")
    if name in POLICIES:
        raise ConfigError(f"policy {name!r} is already registered")
    if not callable(factory):
        raise ConfigError(f"the factory of policy {name!r} must be callable (env, seed) -> Policy")
    POLICIES[name] = factory


def make_policy(
    name: str | None,
    env,
    seed: int = 0,
    checkpoint: Path | str | None = None,
    greedy: bool = True,
) -> Policy:
    """The policy `name` for `env`, or with `checkpoint` (a run folder or its checkpoint.pt,
    `name` None) the trained agents over the safe set: greedy, or sampling from their policy
    with draws seeded by `seed` (`greedy=False`)."""
    if checkpoint is not None:
        if name is not None:
            raise ConfigError(f"give a policy name or a checkpoint, not both (got {name!r})")
        return trained_policy(checkpoint, env, greedy=greedy, seed=seed)
    if not greedy:
        raise ConfigError(f"greedy=False is for a trained checkpoint; {name!r} is a fixed driver")
    if name not in POLICIES:
        raise ConfigError(f"unknown policy {name!r}; valid policies: {', '.join(POLICIES)}")
    return POLICIES[name](env, seed)


__all__ = [
    "POLICIES",
    "Policy",
    "PolicyFactory",
    "make_policy",
    "policy_names",
    "register_policy",
    "trained_policy",
]

"""Observation and action specs of a `BatchedEnv`: names, units, frames and bounds.

`observation_spec(env)` describes every key of `env.observe()` (shape per agent, without the
leading [B, A]; dtype; for the feature tables "ego", "vehicles" and "map" every feature with its
unit, frame and bounds), `action_spec(env)` the action set with the emergency stop. The feature
table itself lives next to the feature names in `safecav.sim.features` (`EGO_INFO`,
`VEHICLE_INFO`, `MAP_INFO`); this module resolves its environment-dependent bounds and adds the
other keys. docs/observation.md is generated from both (safecav/envs/observation_doc.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from safecav.sim.actions import KEEP_LANE_SPEED, KIND_BRAKE, KIND_HOLD, KIND_THROTTLE
from safecav.sim.channel import UNKNOWN_AGE
from safecav.sim.features import (
    BOUND_SYMBOLS,
    EGO_FEATURES,
    EGO_INFO,
    MAP_FEATURES,
    MAP_INFO,
    NO_INTENTION,
    VEHICLE_FEATURES,
    VEHICLE_INFO,
    FeatureInfo,
)
from safecav.sim.observation import num_map_nodes
from safecav.sim.sensing import SOURCE_INFRA, SOURCE_NONE

EMERGENCY_STOP_NAME = "EMERGENCY_STOP"
"""Name of the action with index K (`env.emergency_stop`)."""

"""The document generated from these specs."""


@dataclass(frozen=True)
class Feature:
    """One feature (last-axis column) of a feature table, its bounds resolved for an env."""

    name: str
    unit: str
    """A key of `safecav.sim.features.UNITS`."""
    frame: str
    """A key of `safecav.sim.features.FRAMES`."""
    quantity: str
    """A key of `safecav.sim.features.QUANTITIES` (what `safecav.envs.normalize` scales by)."""
    low: float
    """Smallest value it takes (-inf: no hard bound)."""
    high: float
    """Largest value it takes (inf: no hard bound)."""
    description: str

    @property
    def bounded(self) -> bool:
        """Both bounds are finite."""
        return math.isfinite(self.low) and math.isfinite(self.high)


@dataclass(frozen=True)
class FieldSpec:
    """One key of the observation dict, per agent: `obs[key]` has shape [B, A, *shape]."""

    key: str
    shape: tuple[int, ...]
    """Shape per agent, without the leading [B, A]."""
    dtype: torch.dtype
    description: str
    features: tuple[Feature, ...] | None = None
    """The columns of the last axis, for the feature tables; None for the other keys."""
    unit: str | None = None
    """Unit of every element, for a key without features."""
    quantity: str | None = None
    """Quantity of every element, for a float key without features."""
    low: float | None = None
    """Smallest element, for a key without features."""
    high: float | None = None
    """Largest element, for a key without features."""
    mask: str | None = None
    """The key whose False entries mark rows that are all zero here ("known", "map_mask")."""

    @property
    def names(self) -> tuple[str, ...]:
        """Feature names in column order (empty for a key without features)."""
        return () if self.features is None else tuple(f.name for f in self.features)

    def index(self, name: str) -> int:
        """Column of feature `name`."""
        names = self.names
        if name not in names:
            raise KeyError(f"{self.key!r} has no feature {name!r}; its features: {names}")
        return names.index(name)

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Element-wise (low, high), float64 tensors of `shape` (+-inf where unbounded)."""
        if self.features is None:
            lo = torch.tensor(self.low, dtype=torch.float64)
            hi = torch.tensor(self.high, dtype=torch.float64)
        else:
            lo = torch.tensor([f.low for f in self.features], dtype=torch.float64)
            hi = torch.tensor([f.high for f in self.features], dtype=torch.float64)
        return lo.expand(self.shape).clone(), hi.expand(self.shape).clone()


@dataclass(frozen=True)
class ActionSpec:
    """The action set: K policy actions, then the emergency stop at index K."""

    names: tuple[str, ...]
    """Names of the K policy actions, in index order (`env.action_names`)."""
    num_actions: int
    """K: the policy chooses from Discrete(K)."""
    emergency_stop: int
    """Index of EMERGENCY_STOP (= K), outside the policy's choices."""
    emergency_stop_name: str
    lane_delta: tuple[int, ...]
    """Lane change of each of the K + 1 actions: +1 left, -1 right, 0 keep."""
    descriptions: tuple[str, ...]
    """What each of the K + 1 actions does."""
    description: str

    @property
    def all_names(self) -> tuple[str, ...]:
        """The K + 1 names `step` accepts, the emergency stop last."""
        return (*self.names, self.emergency_stop_name)


# --- the observation's keys ----------------------------------------------------------------

SHAPE_SYMBOLS = {
    "N": "vehicles in the scene, the agents' own slots 0..A-1 included (`env.num_vehicles`)",
    "M": "map nodes: one per lane of every road, then the junction node where there is one",
    "F_e": f"ego features ({len(EGO_FEATURES)})",
    "F_v": f"vehicle features ({len(VEHICLE_FEATURES)})",
    "F_m": f"map features ({len(MAP_FEATURES)})",
}
"""Sizes of the per-agent shapes (docs/observation.md lists their values per scenario)."""


@dataclass(frozen=True)
class _Field:
    shape: tuple[str, ...]
    dtype: torch.dtype
    description: str
    table: dict[str, FeatureInfo] | None = None
    unit: str | None = None
    quantity: str | None = None
    low: float | str | None = None
    high: float | str | None = None
    mask: str | None = None


OBSERVATION_FIELDS: dict[str, _Field] = {
    "ego": _Field(("F_e",), torch.float32, "The agent's own state.", table=EGO_INFO),
    "vehicles": _Field(
        ("N", "F_v"),
        torch.float32,
        "Every vehicle slot of the scene as the agent knows it; all zero where `known` is False "
        "(the agent's own slot, vehicles it does not know, vehicles that left).",
        table=VEHICLE_INFO,
        mask="known",
    ),
    "known": _Field(
        ("N",),
        torch.bool,
        "The agent knows the vehicle this step: own sensing, and with comm=True V2V, relayed "
        "detections and the roadside radar. Never True for its own slot.",
        unit="flag",
        low=0.0,
        high=1.0,
    ),
    "source": _Field(
        ("N",),
        torch.int64,
        "How the agent knows it: 0 not at all, 1 own sensing, 2 V2V (the vehicle's own packet), "
        "3 relay (another CAV's detection), 4 infrastructure (the radar); `SOURCE_*` of "
        "safecav/sim/sensing.py.",
        unit="code",
        low=float(SOURCE_NONE),
        high=float(SOURCE_INFRA),
    ),
    "intention": _Field(
        ("N",),
        torch.int64,
        "The vehicle's last action as its own packet shares it, an action index (K: "
        f"EMERGENCY_STOP); {NO_INTENTION} (`NO_INTENTION`) where not accel_known.",
        unit="index",
        low=float(NO_INTENTION),
        high="K",
    ),
    "age": _Field(
        ("N",),
        torch.float32,
        "The same as vehicles[..., age]: how old the agent's knowledge of each vehicle is "
        "(0 where unknown).",
        unit="s",
        quantity="age",
        low=0.0,
        high="max_age",
        mask="known",
    ),
    "shared_age": _Field(
        ("N",),
        torch.float32,
        "Age of the vehicle's own packet that arrived this step (the channel's latency); 0 where "
        "none arrived and on the perfect channel. For the shield.",
        unit="s",
        quantity="age",
        low=0.0,
        high="max_age",
        mask="known",
    ),
    "heard": _Field(
        ("N",),
        torch.bool,
        "A CAV one of whose own packets reached the agent within max_age (it is known to be "
        "connected and to run the shield); all False on the perfect channel. For the shield.",
        unit="flag",
        low=0.0,
        high=1.0,
    ),
    "radar_age": _Field(
        (),
        torch.float32,
        f"Age of the newest roadside-radar packet received; UNKNOWN_AGE ({UNKNOWN_AGE:g} s) where "
        "none ever arrived (no radar, comm=False); 0 on the perfect channel at a radar. For the "
        "shield.",
        unit="s",
        quantity="age",
        low=0.0,
        high=UNKNOWN_AGE,
    ),
    "map": _Field(
        ("M", "F_m"),
        torch.float32,
        "Lane nodes (road by road, lane by lane) and the junction node, relative to the agent.",
        table=MAP_INFO,
        mask="map_mask",
    ),
    "map_mask": _Field(
        ("M",),
        torch.bool,
        "Which map nodes are real (all of them in every preset).",
        unit="flag",
        low=0.0,
        high=1.0,
    ),
}
"""Every key of `env.observe()`, in its order."""


_REQUIRED = (
    "road",
    "config",
    "channel",
    "num_vehicles",
    "actions",
    "num_actions",
    "emergency_stop",
    "action_names",
)


def _check_env(env: Any, what: str) -> None:
    missing = [name for name in _REQUIRED if not hasattr(env, name)]
    if missing:
        raise TypeError(
            f"{what} needs a safecav BatchedEnv (safecav.make(...)), got "
            f"{type(env).__name__} without {', '.join(missing)}"
        )


def bound_values(env: Any) -> dict[str, float]:
    """The value of every symbol of `safecav.sim.features.BOUND_SYMBOLS` for `env`."""
    _check_env(env, "bound_values")
    vp = env.config.vehicle
    values = {
        "L-1": float(env.road.max_lanes - 1),
        "L": float(env.road.max_lanes),
        "R-1": float(env.road.num_roads - 1),
        "K": float(env.emergency_stop),
        "max_steering": float(vp.max_steering),
        "max_accel": float(vp.max_accel),
        "max_age": 0.0 if env.channel is None else float(env.channel.max_age),
    }
    if set(values) != set(BOUND_SYMBOLS):
        raise RuntimeError(
            f"bound symbols out of step: resolved {sorted(values)}, declared "
            f"{sorted(BOUND_SYMBOLS)} (safecav/sim/features.py)"
        )
    return values


def _resolve(bound: float | str, values: dict[str, float]) -> float:
    if isinstance(bound, str):
        sign = -1.0 if bound.startswith("-") else 1.0
        return sign * values[bound.removeprefix("-")]
    return float(bound)


def observation_spec(env: Any) -> dict[str, FieldSpec]:
    """Spec of every key of `env.observe()`, in its order (see the module docstring)."""
    _check_env(env, "observation_spec")
    values = bound_values(env)
    sizes = {
        "N": int(env.num_vehicles),
        "M": num_map_nodes(env.road),
        "F_e": len(EGO_FEATURES),
        "F_v": len(VEHICLE_FEATURES),
        "F_m": len(MAP_FEATURES),
    }
    out: dict[str, FieldSpec] = {}
    for key, f in OBSERVATION_FIELDS.items():
        features = None
        if f.table is not None:
            features = tuple(
                Feature(
                    name,
                    i.unit,
                    i.frame,
                    i.quantity,
                    _resolve(i.low, values),
                    _resolve(i.high, values),
                    i.description,
                )
                for name, i in f.table.items()
            )
        out[key] = FieldSpec(
            key=key,
            shape=tuple(sizes[s] for s in f.shape),
            dtype=f.dtype,
            description=f.description,
            features=features,
            unit=f.unit,
            quantity=f.quantity,
            low=None if f.low is None else _resolve(f.low, values),
            high=None if f.high is None else _resolve(f.high, values),
            mask=f.mask,
        )
    return out


# --- the actions -----------------------------------------------------------------------------

_LATERAL = {
    0: "keep lane",
    1: "change to the lane on the left",
    -1: "change to the lane on the right",
}


def action_spec(env: Any) -> ActionSpec:
    """The action set of `env`: its K policy actions and the emergency stop (index K)."""
    _check_env(env, "action_spec")
    table, cfg = env.actions, env.config
    k = int(env.num_actions)
    if int(env.emergency_stop) != k or len(env.action_names) != k:
        raise RuntimeError(
            f"inconsistent action set: {len(env.action_names)} names, num_actions {k}, "
            f"emergency_stop {env.emergency_stop} (expected K = num_actions)"
        )
    kind, lo, hi = table.kind.tolist(), table.low.tolist(), table.high.tolist()
    nominal, delta = table.nominal.tolist(), table.lane_delta.tolist()
    descriptions = []
    for i in range(k):
        if kind[i] == KIND_HOLD:
            band = (
                f"speed-holding controller, acceleration in [{lo[i]:+.3g}, {hi[i]:+.3g}] m/s^2 "
                f"(nominal {nominal[i]:.3g})"
            )
            floor = (
                f"below {cfg.lane_change_speed:g} m/s it accelerates at "
                f"{cfg.lane_change_accel:g} m/s^2 instead (the lane change's speed floor)"
            )
            if delta[i] != 0:
                band += f"; {floor}"
            elif i == KEEP_LANE_SPEED:
                band += f"; while a lane change is under way, {floor}"
        elif kind[i] == KIND_THROTTLE:
            band = (
                f"throttle pedal in [{lo[i]:.3g}, {hi[i]:.3g}] (nominal {nominal[i]:.3g}), no brake"
            )
        elif kind[i] == KIND_BRAKE:
            band = (
                f"brake pedal in [{lo[i]:.3g}, {hi[i]:.3g}] (nominal {nominal[i]:.3g}), no throttle"
            )
        else:
            raise RuntimeError(f"action {i} has an unknown kind {kind[i]}")
        descriptions.append(f"{_LATERAL[delta[i]].capitalize()}; {band}.")
    shield = getattr(env, "shield", None)
    fallback = (
        "with a shield, the shield's fallback control instead (`ShieldConfig.fallback`: "
        '"least-violating" by default, or "full-brake")'
        if shield is None
        else f'with this env\'s shield, its fallback control instead ("{shield.config.fallback}", '
        "`ShieldConfig.fallback`)"
    )
    descriptions.append(
        "Not a policy action: `step` accepts it at any time, and it is what the env carries out "
        'for an agent with no safe action (invalid_action="substitute", the PettingZoo env) '
        f"and what a caller should send then. Keep lane, brake pedal {nominal[k]:.3g} (full "
        f"brake); {fallback}."
    )
    return ActionSpec(
        names=tuple(env.action_names),
        num_actions=k,
        emergency_stop=k,
        emergency_stop_name=EMERGENCY_STOP_NAME,
        lane_delta=tuple(int(x) for x in delta),
        descriptions=tuple(descriptions),
        description=(
            f"The policy chooses from Discrete({k}): actions 0..{k - 1}. Index {k}, "
            f"{EMERGENCY_STOP_NAME}, lies outside the policy's choices; the env executes it when "
            "nothing is safe (with a shield: no action in info['safe_actions']). The PettingZoo "
            f"and TorchRL envs expose Discrete({k + 1}) with a mask (`env.action_mask`) that "
            f"allows {EMERGENCY_STOP_NAME} exactly where no policy action is allowed, so that "
            "no mask is empty."
        ),
    )


# --- docs/observation.md -------------------------------------------------------------------

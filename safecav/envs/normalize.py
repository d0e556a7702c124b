"""Optional observation normalisation: every float feature scaled to about [-1, 1].

`normalize_observation(obs, spec)` maps a raw observation dict (of `BatchedEnv.observe()`, any
leading batch shape) with fixed scales per quantity (`SCALES`, the `quantity` of each feature
of `BatchedEnv.observation_spec`); `NormalizedObservation(env)` wraps a `BatchedEnv` so that
`reset`, `step`, `current` and `observe` return normalised observations. The map is affine per
feature, with two exceptions: the absolute vehicle positions x, y become offsets from the ego
(`RELATIVE_TO_EGO`), and ages are clipped at `AGE_CLIP` first (the "never received" sentinel
`UNKNOWN_AGE` is 1e4 s). Rows of vehicles the agent does not know, and masked map nodes, stay
zero. Integer and boolean keys (known, source, intention, heard, map_mask) pass through.

Meant for flat (MLP) policies. The shield always runs on raw observations inside the env, and
the graph models (`safecav.models.graph`) scale raw observations themselves: do not feed them
normalised ones. docs/observation.md lists every feature's rule (generated from `SCALES`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import torch

from safecav.envs.spaces import OBSERVATION_FIELDS, FieldSpec
from safecav.sim.features import FAR, QUANTITIES


@dataclass(frozen=True)
class Scale:
    """A quantity's scale: the normalised value is raw / value."""

    value: float
    unit: str
    """Unit of `value`, the features' unit."""
    why: str


SCALES: dict[str, Scale] = {
    "position": Scale(
        200.0,
        "m",
        "on-board sensor range plus radio range (100 m + 100 m): the farthest a relayed "
        "detection lies from the ego, so known vehicles read within about +-1",
    ),
    "road_position": Scale(
        1000.0,
        "m",
        "the order of the longest road (highway 1500 m, intersection 564 m): absolute places "
        "read within about [-0.6, 1.5]",
    ),
    "lateral": Scale(
        3.5,
        "m",
        "the lane width of every preset: d / 3.5 m reads in lanes, like the lane indices",
    ),
    "distance": Scale(FAR, "m", "FAR, the cap of dist_to_stop_line: it reads in [-0.005, 1]"),
    "size": Scale(5.0, "m", "about the default body length (4.8 m)"),
    "speed": Scale(
        30.0,
        "m/s",
        "the fastest desired speed of the presets' cars (the graph model's speed scale too)",
    ),
    "accel": Scale(
        5.0,
        "m/s^2",
        "the graph model's acceleration scale: full brake reads about -1.25, full throttle "
        "at most +0.77",
    ),
    "heading": Scale(math.pi, "rad", "a heading in (-pi, pi] reads in (-1, 1]"),
    "steering": Scale(0.6, "rad", "the default steering limit: full lock reads +-1"),
    "unit_circle": Scale(1.0, "-", "unchanged: already in [-1, 1]"),
    "flag": Scale(1.0, "flag", "unchanged: already 0 or 1"),
    "discrete": Scale(
        1.0,
        "-",
        "unchanged: indices, counts and codes stay the small integers they are (at most 3 in "
        "every preset), which a policy may embed or compare; dividing by a per-scenario count "
        "would give the same lane different values in different scenarios",
    ),
    "fraction": Scale(1.0, "-", "unchanged: time is already t / horizon, in [0, 1]"),
    "age": Scale(
        3.5,
        "s",
        "the longest default channel memory (`V2X_MAX_AGE_RADAR`): a usable age reads in "
        "[0, 1]; ages are clipped at AGE_CLIP first",
    ),
}
"""Scale of every quantity of `safecav.sim.features.QUANTITIES`."""

AGE_CLIP = 7.0
"""Ages are clipped at this before scaling [s]: twice the longest default memory, so every age
a default channel can report stays distinct, and "never received" (`UNKNOWN_AGE`, 1e4 s) reads
2.0 instead of about 3000."""

RELATIVE_TO_EGO = {"x": "x", "y": "y"}
"""Vehicle features that become offsets from the ego's feature of that name (in the world frame,
scaled as "position"): an absolute place on the map means nothing to a policy that must work
wherever a scene happens, the offset does (rel_x, rel_y are the same offset in the ego frame).
The ego's own x, y, s stay absolute (scaled as "road_position"): no reference point is common to
every scenario, and s, d and dist_to_stop_line already place the ego on its road."""

_TABLES = ("ego", "vehicles", "map")

if set(SCALES) != set(QUANTITIES):
    raise RuntimeError(
        f"SCALES out of step with QUANTITIES: {sorted(set(SCALES) ^ set(QUANTITIES))}"
    )


def _relative(key: str, name: str) -> bool:
    return key == "vehicles" and name in RELATIVE_TO_EGO


def feature_rule(key: str, name: str, quantity: str) -> str:
    """How feature `name` of table `key` is normalised, as docs/observation.md says it."""
    if _relative(key, name):
        scale = SCALES["position"]
        return f"({name} - ego {RELATIVE_TO_EGO[name]}) / {scale.value:g} {scale.unit}"
    scale = SCALES[quantity]
    if quantity == "age":
        return f"min({name}, {AGE_CLIP:g} s) / {scale.value:g} {scale.unit}"
    if scale.value == 1.0:
        return "unchanged"
    if quantity == "heading":
        return "/ pi"
    return f"/ {scale.value:g} {scale.unit}"


class ObservationNormalizer:
    """The normalisation of observations described by `spec` (`BatchedEnv.observation_spec`),
    as one callable; its constant tensors are built once per device."""

    def __init__(self, spec: dict[str, FieldSpec]):
        if not isinstance(spec, dict) or not all(isinstance(v, FieldSpec) for v in spec.values()):
            raise TypeError("spec must be the dict of FieldSpec of BatchedEnv.observation_spec")
        missing = [key for key in _TABLES if key not in spec or spec[key].features is None]
        if missing:
            raise ValueError(f"spec lacks the feature tables {missing}")
        self.spec = spec
        self._scale: dict[str, list[float]] = {}
        self._clip: dict[str, list[float]] = {}
        for key in _TABLES:
            features = spec[key].features
            assert features is not None
            for f in features:
                self._check_unit(key, f.name, f.quantity, f.unit)
            self._scale[key] = [
                SCALES["position" if _relative(key, f.name) else f.quantity].value for f in features
            ]
            self._clip[key] = [AGE_CLIP if f.quantity == "age" else math.inf for f in features]
        self._elementwise = [
            key
            for key, field in spec.items()
            if field.features is None and field.dtype.is_floating_point
        ]
        for key in self._elementwise:
            quantity = spec[key].quantity
            if quantity not in SCALES:
                raise ValueError(f"float key {key!r} has no known quantity ({quantity!r})")
        self._veh_cols = [spec["vehicles"].index(name) for name in RELATIVE_TO_EGO]
        self._ego_cols = [spec["ego"].index(name) for name in RELATIVE_TO_EGO.values()]
        self._tensors: dict[torch.device, dict[str, tuple[torch.Tensor, torch.Tensor]]] = {}

    @staticmethod
    def _check_unit(key: str, name: str, quantity: str, unit: str) -> None:
        scale = SCALES.get(quantity)
        if scale is None:
            raise ValueError(f"{key}[{name}] has an unknown quantity {quantity!r}")
        if scale.value != 1.0 and not _relative(key, name) and scale.unit != unit:
            raise ValueError(
                f"{key}[{name}] is in {unit!r} but quantity {quantity!r} scales {scale.unit!r}"
            )

    def _constants(self, device: torch.device) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        if device not in self._tensors:
            self._tensors[device] = {
                key: (
                    1.0 / torch.tensor(self._scale[key], device=device),
                    torch.tensor(self._clip[key], device=device),
                )
                for key in _TABLES
            }
        return self._tensors[device]

    def __call__(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The normalised copy of `obs` (a new dict; integer and boolean keys are the same
        tensors)."""
        if not isinstance(obs, dict):
            raise TypeError(f"obs must be an observation dict, got {type(obs).__name__}")
        missing = [key for key in self.spec if key not in obs]
        if missing:
            raise ValueError(f"obs lacks the keys {missing} of the spec")
        for key in _TABLES:
            width = len(self.spec[key].names)
            x = obs[key]
            if not x.dtype.is_floating_point or x.shape[-1] != width:
                raise ValueError(
                    f"obs[{key!r}] must be float with {width} features in its last axis, got "
                    f"{x.dtype} of shape {list(x.shape)}"
                )
        consts = self._constants(obs["ego"].device)
        out = dict(obs)
        for key in _TABLES:
            inv, clip = consts[key]
            out[key] = torch.minimum(obs[key], clip) * inv
        # Absolute vehicle positions become offsets from the ego, zero in unknown rows.
        veh, ego = obs["vehicles"], obs["ego"]
        offset = veh[..., self._veh_cols] - ego[..., None, self._ego_cols]
        inv_v = consts["vehicles"][0][self._veh_cols]
        out["vehicles"][..., self._veh_cols] = offset * inv_v
        for key in ("vehicles", "map"):
            mask = self.spec[key].mask
            if mask is not None:
                out[key] = out[key] * obs[mask].unsqueeze(-1)
        for key in self._elementwise:
            scale = SCALES[self.spec[key].quantity].value
            x = obs[key]
            out[key] = (x.clamp(max=AGE_CLIP) if self.spec[key].quantity == "age" else x) / scale
        return out


def normalize_observation(
    obs: dict[str, torch.Tensor], spec: dict[str, FieldSpec]
) -> dict[str, torch.Tensor]:
    """`obs` normalised as `spec` describes it (see the module docstring)."""
    return ObservationNormalizer(spec)(obs)


def normalized_spec(spec: dict[str, FieldSpec]) -> dict[str, FieldSpec]:
    """The spec of the normalised observation: the same keys, shapes and dtypes, each float
    feature's bounds mapped (unit "-" where scaled) and its rule appended to its description."""

    def mapped(key: str, name: str, quantity: str, unit: str, low: float, high: float):
        if _relative(key, name):
            return "-", -math.inf, math.inf, feature_rule(key, name, quantity)
        scale = SCALES[quantity]
        lo, hi = low, high
        if quantity == "age":
            lo, hi = min(lo, AGE_CLIP), min(hi, AGE_CLIP)
        rule = feature_rule(key, name, quantity)
        if scale.value == 1.0:
            return unit, lo, hi, rule
        return "-", lo / scale.value, hi / scale.value, rule

    out = {}
    for key, field in spec.items():
        if field.features is not None:
            features = []
            for f in field.features:
                unit, lo, hi, rule = mapped(key, f.name, f.quantity, f.unit, f.low, f.high)
                features.append(
                    replace(f, unit=unit, low=lo, high=hi, description=f"{f.description} ({rule})")
                )
            out[key] = replace(field, features=tuple(features))
        elif field.dtype.is_floating_point and field.quantity is not None:
            assert field.low is not None and field.high is not None and field.unit is not None
            unit, lo, hi, rule = mapped(key, key, field.quantity, field.unit, field.low, field.high)
            out[key] = replace(
                field, unit=unit, low=lo, high=hi, description=f"{field.description} ({rule})"
            )
        else:
            out[key] = field
    return out


class NormalizedObservation:
    """`env` (a `BatchedEnv`) with normalised observations.

    `reset`, `step`, `current` and `observe` return what the env's do, with the observation
    dict normalised (`normalize_observation`); reward, cost, flags and `info` are the env's,
    untouched, so `info["final_obs"]` stays raw (`normalize` it if needed). Every other attribute
    is the env's. `observation_spec` describes the normalised observation,
    `raw_observation_spec` the env's.
    """

    def __init__(self, env: Any):
        spec = getattr(env, "observation_spec", None)
        if not isinstance(spec, dict):
            raise TypeError(
                "NormalizedObservation wraps a safecav BatchedEnv (safecav.make(...)), got "
                f"{type(env).__name__} without an observation_spec"
            )
        self.env = env
        self._raw_spec = spec
        self._spec = normalized_spec(spec)
        self.normalizer = ObservationNormalizer(spec)

    @property
    def observation_spec(self) -> dict[str, FieldSpec]:
        """Spec of the normalised observation (`normalized_spec` of the env's)."""
        return self._spec

    @property
    def raw_observation_spec(self) -> dict[str, FieldSpec]:
        """Spec of the env's raw observation."""
        return self._raw_spec

    @property
    def unwrapped(self) -> Any:
        """The wrapped env."""
        return self.env

    def normalize(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A raw observation dict of this env (e.g. `info["final_obs"]`), normalised."""
        return self.normalizer(obs)

    def reset(self, seed: int | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        return self.normalizer(obs), info

    def current(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        obs, info = self.env.current()
        return self.normalizer(obs), info

    def observe(self, state: Any = None) -> dict[str, torch.Tensor]:
        return self.normalizer(self.env.observe(state))

    def step(self, actions: torch.Tensor):
        obs, reward, cost, terminated, truncated, info = self.env.step(actions)
        return self.normalizer(obs), reward, cost, terminated, truncated, info

    def __getattr__(self, name: str) -> Any:
        # Only reached for attributes the wrapper lacks; "env" itself must not recurse (e.g.
        # while unpickling, before __init__ ran).
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    def __repr__(self) -> str:
        return f"NormalizedObservation({self.env!r})"


def scales_markdown() -> str:
    """The normalisation's numbers, as docs/observation.md lists them."""
    rows = []
    for quantity, scale in SCALES.items():
        number = "pi" if quantity == "heading" else f"{scale.value:g}"
        rows.append((f"`{quantity}`", number, f"`{scale.unit}`", scale.why))
    lines = ["| quantity | scale | unit | why |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    pos = SCALES["position"]
    ages = ", ".join(f"`{k}`" for k, f in OBSERVATION_FIELDS.items() if f.quantity == "age")
    extra = [
        "",
        f"- Ages (the keys {ages} and vehicles `age`): min(age, `AGE_CLIP` = {AGE_CLIP:g} s) "
        f"/ {SCALES['age'].value:g} s.",
        "- Made relative: vehicles "
        + ", ".join(f"`{v}` -> `{v}` - ego `{e}`" for v, e in RELATIVE_TO_EGO.items())
        + f", then / {pos.value:g} {pos.unit}, zero where `known` is False.",
        "- Masks: `vehicles` rows where `known` is False and `map` rows where `map_mask` is "
        "False are zero.",
        "- Unchanged: the integer and boolean keys "
        + ", ".join(
            f"`{k}`" for k, f in OBSERVATION_FIELDS.items() if not f.dtype.is_floating_point
        )
        + ".",
    ]
    return "\n".join(lines + extra)

"""The observation and action specs (safecav/envs/spaces.py), the optional normaliser
(safecav/envs/normalize.py) and docs/observation.md, against what the env really returns."""

import math
import re
from pathlib import Path

import pytest
import torch

import safecav
from safecav.envs import observation_doc, spaces
from safecav.envs.normalize import (
    AGE_CLIP,
    SCALES,
    NormalizedObservation,
    normalize_observation,
    normalized_spec,
)
from safecav.sim import features as sim_obs
from safecav.sim.channel import UNKNOWN_AGE

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "observation.md"

STEPS = 14
"""Decision steps of a rollout: past the 1 s horizon below, so every lane finishes and restarts
once (final observations and fresh episodes are checked too)."""
HORIZON = 1.0
"""Episode length of the rollouts [s]."""
TOL = 1e-4
"""Slack of the bound checks for float32 rounding (time and ages accumulate dt) [-]."""
NORMALIZED_LIMIT = 5.0
"""Every normalised float must lie within +-this [-]."""

CASES = {
    **{name: (name, {}, STEPS) for name in safecav.SCENARIO_NAMES},
    # A lossy, late channel: ages, shared ages and the radar's age are not all zero.
    "intersection-v2x": ("intersection", {"v2x_latency": 0.2, "v2x_loss": 0.3}, STEPS),
    "highway-nocomm": ("highway", {"comm": False}, STEPS),
    # At the spawn the shield often leaves only BRAKE: unshielded random drivers also change
    # lanes (steering, d between lanes) and reach the junction (in_junction, stop line passed).
    "highway-unshielded": ("highway", {"shield": "off"}, STEPS),
    "intersection-unshielded": ("intersection", {"shield": "off", "horizon": 4.0}, 45),
}

_ROLLOUTS: dict[str, tuple] = {}


def _safe_actions(info, env, gen):
    """Uniform among the available and safe actions; the emergency stop where none is safe."""
    ok = info["available_actions"] & info["safe_actions"]
    score = torch.rand(ok.shape, generator=gen).masked_fill(~ok, -1.0)
    return torch.where(ok.any(-1), score.argmax(-1), env.emergency_stop)


def _make(case: str):
    name, kw, _ = CASES[case]
    return safecav.make(name, num_envs=2, seed=3, **{"shield": "mask", "horizon": HORIZON, **kw})


def rollout(case: str):
    """(env, the observations of a short shielded random rollout, final observations too)."""
    if case not in _ROLLOUTS:
        env = _make(case)
        gen = torch.Generator().manual_seed(0)
        obs, info = env.reset(seed=3)
        seen = [obs]
        for _ in range(CASES[case][2]):
            obs, _, _, _, _, info = env.step(_safe_actions(info, env, gen))
            seen.append(obs)
            if "final_obs" in info:
                seen.append(info["final_obs"])
        _ROLLOUTS[case] = (env, seen)
    return _ROLLOUTS[case]


def _violations(obs, spec) -> list[str]:
    """Where `obs` leaves its spec: keys, shapes, dtypes, bounds, integrality, masked rows."""
    out = []
    if list(obs) != list(spec):
        return [f"keys {list(obs)} != spec {list(spec)}"]
    for key, field in spec.items():
        x = obs[key]
        if tuple(x.shape[2:]) != field.shape or x.dtype != field.dtype:
            out.append(f"{key}: {x.dtype} {list(x.shape)} vs {field.dtype} [B, A, *{field.shape}]")
            continue
        lo, hi = field.bounds()
        x64 = x.double()
        bad = (x64 < lo - TOL) | (x64 > hi + TOL)
        if field.features is not None:
            integral = torch.tensor([f.unit in ("index", "flag", "code") for f in field.features])
            bad |= integral & (x64 != x64.round())
        if bad.any():
            where = bad.nonzero()[0].tolist()
            name = field.names[where[-1]] if field.features is not None else key
            value = float(x64[tuple(where)])
            low, high = float(lo[tuple(where[2:])]), float(hi[tuple(where[2:])])
            out.append(f"{key}[{name}] = {value} outside [{low}, {high}] or not integral")
        if field.mask is not None and x.dtype.is_floating_point:
            masked = ~obs[field.mask]
            rows = x if field.features is not None else x.unsqueeze(-1)
            if (rows[masked] != 0).any():
                out.append(f"{key}: nonzero where {field.mask} is False")
    return out


# --- the spec against the names and the env ------------------------------------------------


def test_spec_names_are_the_feature_tuples():
    env = _make("highway")
    spec = env.observation_spec
    assert spec["ego"].names == sim_obs.EGO_FEATURES
    assert spec["vehicles"].names == sim_obs.VEHICLE_FEATURES
    assert spec["map"].names == sim_obs.MAP_FEATURES
    assert list(spec) == list(env.observe())
    assert spec["vehicles"].index("age") == sim_obs.VEH["age"]
    with pytest.raises(KeyError, match="no feature 'speeed'"):
        spec["ego"].index("speeed")


def test_feature_table_rejects_missing_extra_and_unknown_entries():
    info = sim_obs.FeatureInfo("m", "world", "road_position", 0.0, 1.0, "")
    with pytest.raises(ValueError, match=r"missing \['b'\], extra \['c'\]"):
        sim_obs._info(("a", "b"), a=info, c=info)
    with pytest.raises(ValueError, match="unit 'km'"):
        sim_obs.FeatureInfo("km", "world", "road_position", 0.0, 1.0, "")
    with pytest.raises(ValueError, match="frame 'sky'"):
        sim_obs.FeatureInfo("m", "sky", "road_position", 0.0, 1.0, "")
    with pytest.raises(ValueError, match="bound 'L-2'"):
        sim_obs.FeatureInfo("index", "-", "discrete", 0.0, "L-2", "")


@pytest.mark.parametrize("case", list(CASES))
def test_observations_stay_within_their_spec(case):
    env, seen = rollout(case)
    spec = env.observation_spec
    assert spec == spaces.observation_spec(env)
    for obs in seen:
        assert _violations(obs, spec) == []
    known = torch.cat([obs["known"].flatten() for obs in seen])
    assert known.any() and not known.all()  # masked rows were really checked


def test_bound_checks_can_fail():
    env, seen = rollout("highway")
    spec = env.observation_spec
    obs = {k: v.clone() for k, v in seen[1].items()}
    obs["ego"][0, 0, sim_obs.EGO["lane"]] = 7.0  # highway lanes are 0..2
    assert any("ego[lane]" in v for v in _violations(obs, spec))
    obs = {k: v.clone() for k, v in seen[1].items()}
    unknown = (~obs["known"]).nonzero()[0].tolist()
    obs["vehicles"][tuple(unknown)][sim_obs.VEH["speed"]] = 1.0
    assert any("nonzero where known" in v for v in _violations(obs, spec))
    obs = {k: v.clone() for k, v in seen[1].items()}
    obs["ego"][0, 0, sim_obs.EGO["in_junction"]] = 0.5
    assert any("ego[in_junction]" in v for v in _violations(obs, spec))


def test_bounds_are_resolved_per_env():
    def feature(env, key, name):
        field = env.observation_spec[key]
        return field.features[field.index(name)]

    highway, inter = _make("highway"), _make("intersection")
    assert feature(highway, "ego", "lane").high == 2.0
    assert feature(inter, "ego", "lane").high == 1.0
    assert feature(inter, "map", "road").low == -1.0 and feature(inter, "map", "road").high == 3
    assert feature(highway, "ego", "steering").low == -highway.config.vehicle.max_steering
    assert feature(highway, "vehicles", "age").high == 0.0  # the perfect channel
    lossy = _make("intersection-v2x")
    assert feature(lossy, "vehicles", "age").high == lossy.channel.max_age > 0
    k5 = safecav.make("highway", k=5)
    assert k5.observation_spec["intention"].high == k5.emergency_stop == 9
    assert k5.observation_spec["map"].shape == (3, len(sim_obs.MAP_FEATURES))
    assert inter.observation_spec["radar_age"].high == UNKNOWN_AGE
    for field in inter.observation_spec.values():
        for f in field.features or ():
            assert isinstance(f.low, float) and isinstance(f.high, float) and f.low <= f.high


def test_spec_needs_an_env():
    with pytest.raises(TypeError, match="needs a safecav BatchedEnv"):
        spaces.observation_spec(object())
    with pytest.raises(TypeError, match="needs a safecav BatchedEnv"):
        spaces.action_spec("highway")


# --- the actions ---------------------------------------------------------------------------


@pytest.mark.parametrize("k", [3, 5])
def test_action_spec_matches_the_env(k):
    env = safecav.make("highway", num_envs=2, k=k, shield="mask")
    spec = env.action_spec
    assert spec == spaces.action_spec(env)
    assert spec.names == tuple(env.action_names) and spec.num_actions == env.num_actions == 4 + k
    assert spec.emergency_stop == env.emergency_stop == spec.num_actions
    assert spec.all_names[spec.emergency_stop] == "EMERGENCY_STOP"
    assert len(spec.all_names) == len(spec.descriptions) == len(spec.lane_delta) == 5 + k
    assert list(spec.lane_delta) == env.actions.lane_delta.tolist()
    assert f"Discrete({4 + k})" in spec.description
    assert "least-violating" in spec.descriptions[-1]  # this env's shield fallback
    # The emergency stop is outside the policy's choices but always accepted.
    _, info = env.reset()
    assert info["safe_actions"].shape[-1] == spec.num_actions
    env.step(torch.full((2, env.num_agents), spec.emergency_stop, dtype=torch.long))


# --- the normaliser ------------------------------------------------------------------------


@pytest.mark.parametrize("case", list(CASES))
def test_normalised_observations_are_small_and_in_their_spec(case):
    env, seen = rollout(case)
    spec = env.observation_spec
    norm_spec = normalized_spec(spec)
    for obs in seen:
        out = normalize_observation(obs, spec)
        assert _violations(out, norm_spec) == []
        for key, x in out.items():
            if x.dtype.is_floating_point:
                assert x.abs().max() <= NORMALIZED_LIMIT, key
            else:
                assert x is obs[key]  # integer and boolean keys pass through


def test_normaliser_is_the_documented_map():
    env, seen = rollout("intersection-v2x")
    spec = env.observation_spec
    obs = seen[5]
    out = normalize_observation(obs, spec)
    ego, veh, mp = obs["ego"], obs["vehicles"], obs["map"]
    e, v, m = sim_obs.EGO, sim_obs.VEH, sim_obs.MAP
    known = obs["known"]
    assert known.any()
    # The numbers docs/observation.md states.
    expect = {
        ("ego", e["x"]): ego[..., e["x"]] / 1000.0,
        ("ego", e["speed"]): ego[..., e["speed"]] / 30.0,
        ("ego", e["accel"]): ego[..., e["accel"]] / 5.0,
        ("ego", e["steering"]): ego[..., e["steering"]] / 0.6,
        ("ego", e["d"]): ego[..., e["d"]] / 3.5,
        ("ego", e["dist_to_stop_line"]): ego[..., e["dist_to_stop_line"]] / 100.0,
        ("ego", e["time"]): ego[..., e["time"]],
        ("ego", e["lane"]): ego[..., e["lane"]],
        ("vehicles", v["rel_x"]): veh[..., v["rel_x"]] / 200.0,
        ("vehicles", v["length"]): veh[..., v["length"]] / 5.0,
        ("vehicles", v["heading"]): veh[..., v["heading"]] / math.pi,
        ("vehicles", v["x"]): (veh[..., v["x"]] - ego[..., None, e["x"]]) / 200.0 * known,
        ("vehicles", v["y"]): (veh[..., v["y"]] - ego[..., None, e["y"]]) / 200.0 * known,
        ("vehicles", v["age"]): veh[..., v["age"]].clamp(max=7.0) / 3.5,
        ("map", m["rel_y"]): mp[..., m["rel_y"]] / 200.0,
        ("map", m["road"]): mp[..., m["road"]],
    }
    for (key, col), want in expect.items():
        torch.testing.assert_close(out[key][..., col], want, msg=f"{key}[{col}]")
    torch.testing.assert_close(out["radar_age"], obs["radar_age"].clamp(max=7.0) / 3.5)
    assert SCALES["position"].value == 200.0 and AGE_CLIP == 7.0
    # "Never received" reads 2, not 3000.
    _, highway = rollout("highway")
    assert (
        normalize_observation(highway[0], _make("highway").observation_spec)["radar_age"] == 2
    ).all()


def test_normaliser_keeps_unknown_rows_zero():
    env, seen = rollout("intersection-v2x")
    spec = env.observation_spec
    unknown_rows = 0
    for obs in seen:
        out = normalize_observation(obs, spec)
        masked = ~obs["known"]
        unknown_rows += int(masked.sum())
        assert (out["vehicles"][masked] == 0).all()
        assert (out["age"][masked] == 0).all()
    assert unknown_rows > 0


def test_wrapper_keeps_the_env_api():
    raw, wrapped = _make("intersection"), NormalizedObservation(_make("intersection"))
    spec = raw.observation_spec
    gen = torch.Generator().manual_seed(1)
    obs_r, info_r = raw.reset(seed=5)
    obs_w, info_w = wrapped.reset(seed=5)
    finished = 0
    for _ in range(STEPS):
        assert obs_w.keys() == obs_r.keys()
        for key, x in normalize_observation(obs_r, spec).items():
            assert torch.equal(obs_w[key], x), key
        assert info_w.keys() == info_r.keys()
        assert torch.equal(info_w["safe_actions"], info_r["safe_actions"])
        act = _safe_actions(info_r, raw, gen)
        out_r, out_w = raw.step(act), wrapped.step(act)
        assert len(out_w) == len(out_r) == 6
        for a, b in zip(out_r[1:5], out_w[1:5], strict=True):
            assert torch.equal(a, b)
        obs_r, info_r = out_r[0], out_r[5]
        obs_w, info_w = out_w[0], out_w[5]
        if "final_obs" in info_w:  # info is the env's: its final observation stays raw
            finished += 1
            assert torch.equal(info_w["final_obs"]["ego"], info_r["final_obs"]["ego"])
            normalised = wrapped.normalize(info_w["final_obs"])
            assert normalised["ego"].shape == info_w["final_obs"]["ego"].shape
    assert finished > 0
    cur, _ = wrapped.current()
    assert torch.equal(cur["vehicles"], normalize_observation(raw.observe(), spec)["vehicles"])
    assert torch.equal(wrapped.observe()["map"], cur["map"])
    # Everything else is the env's.
    assert wrapped.num_agents == raw.num_agents and wrapped.action_names == raw.action_names
    assert wrapped.state is wrapped.unwrapped.state and wrapped.action_spec == raw.action_spec
    assert wrapped.raw_observation_spec == spec
    speed = wrapped.observation_spec["ego"].features[sim_obs.EGO["speed"]]
    assert speed.unit == "-" and "/ 30 m/s" in speed.description
    with pytest.raises(AttributeError):
        _ = wrapped.no_such_attribute


def test_normaliser_rejects_bad_input():
    env = _make("highway")
    spec, obs = env.observation_spec, env.observe()
    with pytest.raises(TypeError, match="wraps a safecav BatchedEnv"):
        NormalizedObservation(object())
    with pytest.raises(TypeError, match="observation dict"):
        normalize_observation([obs], spec)
    with pytest.raises(ValueError, match="lacks the keys"):
        normalize_observation({k: v for k, v in obs.items() if k != "map"}, spec)
    with pytest.raises(ValueError, match="18 features"):
        normalize_observation({**obs, "ego": obs["ego"][..., :-1]}, spec)


# --- docs/observation.md -------------------------------------------------------------------


def _section(text: str, name: str) -> str:
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    return text[text.index(start) : text.index(end)]


def test_doc_lists_every_feature_and_key():
    text = DOC.read_text(encoding="utf-8")
    for section, names in (
        ("ego_features", sim_obs.EGO_FEATURES),
        ("vehicle_features", sim_obs.VEHICLE_FEATURES),
        ("map_features", sim_obs.MAP_FEATURES),
    ):
        rows = re.findall(r"^\| (\d+) \| `(\w+)` \|", _section(text, section), re.MULTILINE)
        assert rows == [(str(i), name) for i, name in enumerate(names)], section
    keys = re.findall(r"^\| `(\w+)` \|", _section(text, "obs_fields"), re.MULTILINE)
    assert keys == list(_make("highway").observe())
    actions = _section(text, "actions")
    for name in (*safecav.make("highway").action_names, "EMERGENCY_STOP"):
        assert f"`{name}`" in actions
    normalization = _section(text, "normalization")
    for quantity, scale in SCALES.items():
        assert f"| `{quantity}` | {'pi' if quantity == 'heading' else f'{scale.value:g}'} |" in (
            normalization
        )


def test_doc_is_up_to_date_and_refers_to_repo_files():
    assert observation_doc.stale_sections(DOC) == []
    text = DOC.read_text(encoding="utf-8")
    paths = set(re.findall(r"\b((?:safecav|docs|tests|benchmarks)/[\w/.-]*\w\.(?:py|md))", text))
    assert paths and all((ROOT / p).is_file() for p in paths), sorted(paths)
    assert "/work/" not in text and "http" not in text
    with pytest.raises(ValueError, match="section markers"):
        observation_doc.render_doc("no markers here")

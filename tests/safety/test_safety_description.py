"""The shield is built from a description of the env (scenario, world config, communication),
never from a live env, and safecav/safety imports only downwards (sim, scenarios, config)."""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import pytest
import torch

import safecav
from safecav.config import ConfigError
from safecav.safety import Shield, ShieldConfig

SAFETY_DIR = Path(safecav.__file__).parent / "safety"

OPTIONAL_DEPENDENCIES = ("qpsolvers", "clarabel", "daqp")
"""The only imports safecav/safety may defer into a function (optional packages)."""


def _description(env) -> tuple:
    return (ShieldConfig(), env.scenario, env.config)


@pytest.mark.parametrize("name", ["highway-hard", "intersection"])
def test_the_shield_rebuilt_from_a_pickled_description_gives_the_same_verdict(name):
    env = safecav.make(name, num_envs=4, seed=1, shield="mask")
    obs, info = env.reset()
    config, scenario, world = pickle.loads(pickle.dumps(_description(env)))
    shield = Shield(
        config, scenario, world, mode="mask", comm=env.comm, channel=env.channel, device="cpu"
    )
    # The env's action table, derived from the same world config.
    assert shield.num_actions == env.num_actions
    for field in ("kind", "low", "high", "nominal", "lane_delta"):
        assert torch.equal(getattr(shield.actions, field), getattr(env.actions, field))
    mine = shield.solve(obs, info["available_actions"], env.shield.empty_sight(env.num_envs))
    theirs = info["shield"]
    for field in ("safe", "u", "binding", "emergency", "fallback_u"):
        a, b = getattr(mine, field), getattr(theirs, field)
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=field)
    pickle.dumps(shield)  # the shield itself holds no live env either


def test_the_shield_refuses_an_inconsistent_description():
    env = safecav.make("highway", num_envs=1, seed=0, v2x_loss=0.5)
    desc = _description(env)
    with pytest.raises(ConfigError, match="mode"):
        Shield(*desc, mode="off", comm=True, channel=env.channel)
    with pytest.raises(ConfigError, match="channel"):
        Shield(*desc, mode="mask", comm=False, channel=env.channel)
    with pytest.raises(ConfigError, match="channel"):  # an impaired channel left out
        Shield(*desc, mode="mask", comm=True, channel=None)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(module, at module level) of every import of `path`."""
    tree = ast.parse(path.read_text())
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, id(node) in top) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module, id(node) in top))
    return found


def test_safety_imports_point_down():
    files = sorted(SAFETY_DIR.glob("*.py"))
    assert files
    for path in files:
        for module, top_level in _imports(path):
            root = module.split(".")[0]
            if not top_level:
                assert root in OPTIONAL_DEPENDENCIES, f"{path.name}: function-local {module}"
            if root == "safecav":
                assert module != "safecav", f"{path.name} imports the package root"
                assert not module.startswith(("safecav.envs", "safecav.experiments")), (
                    f"{path.name} imports {module}"
                )

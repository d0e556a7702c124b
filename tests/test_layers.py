"""The package's layers (docs/design.md, "Package layout"): every import of a safecav module
points down, the import graph is a DAG, and no function-local import hides a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "safecav"

LAYERS = {
    "config": 1,
    "protocol": 1,
    "files": 1,
    "runtime": 1,
    "compiling": 1,
    "docsections": 1,
    "sim": 2,
    "scenarios": 3,
    "safety": 3,
    "models": 3,
    "viz": 3,
    "envs": 4,
    "algo": 5,
    "policies": 6,
    "backends": 6,
    "__init__": 7,
    "experiments": 8,
}
"""Layer of each top-level module or sub-package, as the table in docs/design.md."""

ALLOWED_SAME_LAYER = {("safety", "scenarios")}
"""Imports between two packages of one layer that the table allows (safety may read scenarios)."""

LOCAL_IMPORTS = {
    ("envs/pettingzoo_env.py", "safecav.viz.video"),
    ("__init__.py", "safecav.envs.torchrl_env"),
    ("experiments/third_party.py", "safecav.envs.torchrl_env"),
    ("experiments/third_party.py", "safecav.envs.benchmarl_tasks"),
}
"""Function-local imports of safecav modules that defer an optional dependency (matplotlib when
a PettingZoo env renders; TorchRL and BenchMARL, the extra `marl`, for the third-party
learners)."""


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(imported safecav module, whether the import is inside a function) of `path`."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    local = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            local |= {id(n) for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from safecav.envs import factory` imports the module safecav.envs.factory
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            names = [n for i, n in enumerate(names) if i == 0 or n in MODULE_NAMES]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found += [(n, id(node) in local) for n in names if n.split(".")[0] == "safecav"]
    return found


def _unit(module: str) -> str:
    """The layer table's unit of a module: its sub-package, top-level file or the root."""
    parts = module.split(".")
    return "__init__" if len(parts) == 1 else parts[1]


MODULES = _modules()
MODULE_NAMES = set(MODULES)


def test_every_module_has_a_layer():
    assert {_unit(m) for m in MODULES} <= set(LAYERS), set(map(_unit, MODULES)) - set(LAYERS)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module):
    here = _unit(module)
    for target, _ in _imports(MODULES[module]):
        there = _unit(target)
        if there == here:
            continue
        below = LAYERS[there] < LAYERS[here] or (here, there) in ALLOWED_SAME_LAYER
        assert below, f"{module} (layer {LAYERS[here]}) imports {target} (layer {LAYERS[there]})"


def test_no_function_local_import_of_a_safecav_module():
    found = {
        (str(path.relative_to(PACKAGE)), target)
        for path in MODULES.values()
        for target, local in _imports(path)
        if local
    }
    assert found == LOCAL_IMPORTS


def test_the_import_graph_is_a_dag():
    edges = {m: {t for t, _ in _imports(p) if t in MODULES and t != m} for m, p in MODULES.items()}
    state: dict[str, int] = {}  # 1 on the current path, 2 done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(edges[m]):
            assert state.get(t) != 1, " -> ".join([*path, m, t])
            if t not in state:
                visit(t, [*path, m])
        state[m] = 2

    for m in sorted(MODULES):
        if m not in state:
            visit(m, [])

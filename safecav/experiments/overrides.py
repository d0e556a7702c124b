"""`--set KEY=VALUE` of the CLI: parse the items, check their keys, split training from env keys.

VALUE is parsed as JSON (`c1=0.7`, `phantoms=false`, `model={"gcn_hidden": 64}`); text that is
not valid JSON is taken as a string (`encoder=fc`). Env keys are the fields of the scenario's
config, of `WorldConfig` and of `ShieldConfig` (the overrides `safecav.make` accepts), and
`compile` (`safecav.make(..., compile=True)`: the step under torch.compile); `train`
also takes `TrainConfig` fields, except those with an option of their own.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

from safecav.algo.config import TrainConfig
from safecav.config import ConfigError
from safecav.safety import ShieldConfig
from safecav.scenarios import build_scenario
from safecav.sim.world import WorldConfig

TRAIN_OPTIONS = {
    "scenario": "--scenario",
    "method": "--method",
    "seed": "--seed",
    "comm": "--no-comm",
    "total_steps": "--steps",
    "num_envs": "--num-envs",
    "shield_preset": "--shield-preset",
    "env": "--set KEY=VALUE for each env key",
}
"""TrainConfig fields set by a `train` option of their own (not through --set)."""


def parse_item(text: str) -> tuple[str, Any]:
    """(KEY, VALUE) of one `KEY=VALUE` item; an argparse type."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key, value


def add_set_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set",
        dest="overrides",
        metavar="KEY=VALUE",
        type=parse_item,
        action="append",
        default=[],
        help="set a config key (VALUE is JSON, else a string); repeatable",
    )


def _names(config: Any) -> list[str]:
    return [f.name for f in dataclasses.fields(config)]


def valid_keys(scenario: str, train: bool = False) -> dict[str, list[str]]:
    """The keys --set accepts, grouped by the config that owns them."""
    scene, _ = build_scenario(scenario)
    groups = {
        f"scenario {scenario!r}": _names(scene.config),
        "world": _names(WorldConfig),
        "shield": _names(ShieldConfig),
        # safecav.make's own switch: the step (and shield) under torch.compile
        "step": ["compile"],
    }
    if train:
        groups["training"] = [k for k in _names(TrainConfig) if k not in TRAIN_OPTIONS]
    return {group: sorted(keys) for group, keys in groups.items()}


def split_overrides(
    items: list[tuple[str, Any]], scenario: str, train: bool = False
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(TrainConfig overrides, safecav.make overrides) of the --set items of `scenario`.

    A key given twice, a key of no config or (with `train`) a TrainConfig field that has an
    option of its own is a ConfigError; the unknown-key error lists the valid keys.
    """
    given: dict[str, Any] = {}
    for key, value in items:
        if key in given:
            raise ConfigError(f"--set: key {key!r} given twice")
        given[key] = value
    groups = valid_keys(scenario, train)
    training = set(groups.get("training", []))
    if train:
        for key in given:
            if key in TRAIN_OPTIONS:
                raise ConfigError(f"--set {key}: use {TRAIN_OPTIONS[key]} instead")
    unknown = sorted(set(given) - {k for keys in groups.values() for k in keys})
    if unknown:
        listing = "; ".join(f"{group}: {', '.join(keys)}" for group, keys in groups.items())
        raise ConfigError(f"--set: unknown key(s) {unknown}; valid keys: {listing}")
    return (
        {k: v for k, v in given.items() if k in training},
        {k: v for k, v in given.items() if k not in training},
    )

"""Frozen configuration dataclasses that refuse unknown keys.

Every config in safecav is a frozen dataclass declared once. Overrides arrive as keyword
arguments (from the Python API or the CLI); a misspelt key is an error that lists the valid
ones, never a silent default.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration key or value is not valid; the message names the field."""


def replace_checked(config: T, **overrides: Any) -> T:
    """Return `config` with `overrides` applied, rejecting keys the dataclass does not have."""
    valid = [f.name for f in dataclasses.fields(config)]  # type: ignore[arg-type]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ConfigError(
            f"unknown {type(config).__name__} key(s) {unknown}; valid keys: {', '.join(valid)}"
        )
    optional = {
        f.name
        for f in dataclasses.fields(config)  # type: ignore[arg-type]
        if "None" in str(f.type)
    }
    for name, value in overrides.items():
        current = getattr(config, name)
        if value is None and name in optional:
            continue  # an optional field (`float | None`) switched off
        if isinstance(current, bool) and not isinstance(value, bool):
            raise ConfigError(f"{name} must be a bool, got {value!r}")
        if isinstance(current, (int, float)) and not isinstance(current, bool):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{name} must be a number, got {value!r}")
            if isinstance(current, int) and not isinstance(value, int):
                raise ConfigError(f"{name} must be an integer, got {value!r}")
    new = dataclasses.replace(config, **overrides)  # type: ignore[type-var]
    check = getattr(new, "validate", None)
    if check is not None:
        check()
    return new


def require(condition: bool, field: str, message: str) -> None:
    """Raise a ConfigError naming `field` unless `condition` holds."""
    if not condition:
        raise ConfigError(f"{field}: {message}")


def read_json_object(path: Path | str, what: str) -> dict[str, Any]:
    """The JSON object in file `path` (`what` it should hold, for the message); a ConfigError
    naming the file for one that is not readable text, not valid JSON or not an object."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        reason = f"{what}; truncated or corrupt?"
        raise ConfigError(f"{path} is not valid JSON ({reason}): {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a JSON object ({what})")
    return data

"""The generated sections of docs/observation.md, from the specs in safecav/envs/spaces.py and
the normalisation rules in safecav/envs/normalize.py.

    python -m safecav.envs.observation_doc           # rewrite the sections in place
    python -m safecav.envs.observation_doc --check   # exit 1 if a section is stale
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from safecav.docsections import replace_section, section_block
from safecav.envs.factory import make
from safecav.envs.normalize import feature_rule, scales_markdown
from safecav.envs.spaces import (
    BOUND_SYMBOLS,
    OBSERVATION_FIELDS,
    SHAPE_SYMBOLS,
    action_spec,
)
from safecav.files import atomic_write_bytes
from safecav.scenarios import SCENARIO_NAMES
from safecav.sim.features import FRAMES, QUANTITIES, UNITS
from safecav.sim.observation import num_map_nodes

DOC_PATH = Path(__file__).resolve().parents[2] / "docs" / "observation.md"


def _fmt_bound(bound: float | str) -> str:
    if isinstance(bound, str):
        return bound
    if math.isinf(bound):
        return "inf" if bound > 0 else "-inf"
    return f"{bound:g}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _fields_markdown() -> str:
    rows = []
    for key, f in OBSERVATION_FIELDS.items():
        shape = "[B, A" + "".join(f", {s}" for s in f.shape) + "]"
        if f.table is None:
            unit, bounds = f"`{f.unit}`", f"[{_fmt_bound(f.low)}, {_fmt_bound(f.high)}]"
        else:
            unit, bounds = "per feature", "per feature"
        dtype = str(f.dtype).removeprefix("torch.")
        rows.append((f"`{key}`", shape, dtype, unit, bounds, f.description))
    table = _table(("key", "shape", "dtype", "unit", "bounds", "what it is"), rows)
    sizes = "\n".join(f"- `{s}`: {text}" for s, text in SHAPE_SYMBOLS.items())
    return f"{table}\n\nB is `num_envs`, A the number of agents (CAVs);\n{sizes}."


def _sizes_markdown() -> str:
    rows = []
    for name in SCENARIO_NAMES:
        env = make(name)
        rows.append(
            (
                f"`{name}`",
                str(env.num_agents),
                str(env.num_vehicles),
                str(num_map_nodes(env.road)),
                str(env.road.num_roads),
                str(env.road.max_lanes),
                str(env.num_actions),
                "yes" if env.road.has_junction else "no",
                "yes" if env.road.radar_position is not None else "no",
            )
        )
    header = ("scenario", "A", "N", "M", "roads", "L", "K", "junction", "radar")
    return _table(header, rows) + "\n\n(Default settings; `k` sets K = 4 + k.)"


def _features_markdown(key: str) -> str:
    table = OBSERVATION_FIELDS[key].table
    assert table is not None
    rows = [
        (
            str(i),
            f"`{name}`",
            f"`{f.unit}`",
            f.frame,
            f"[{_fmt_bound(f.low)}, {_fmt_bound(f.high)}]",
            feature_rule(key, name, f.quantity),
            f.description,
        )
        for i, (name, f) in enumerate(table.items())
    ]
    header = ("#", "feature", "unit", "frame", "bounds", "normalised", "what it is")
    return _table(header, rows)


def _vocabulary_markdown() -> str:
    parts = []
    for title, vocabulary in (
        ("Units", UNITS),
        ("Frames", FRAMES),
        ("Bound symbols", BOUND_SYMBOLS),
        ("Quantities", QUANTITIES),
    ):
        items = "\n".join(f"- `{name}`: {text}" for name, text in vocabulary.items())
        parts.append(f"{title}:\n\n{items}")
    return "\n\n".join(parts)


def _actions_markdown() -> str:
    spec = action_spec(make("highway"))
    rows = [
        (str(i), f"`{name}`", f"{spec.lane_delta[i]:+d}", spec.descriptions[i])
        for i, name in enumerate(spec.all_names)
    ]
    table = _table(("index", "name", "lane", "what it does"), rows)
    return f"{table}\n\n{spec.description} (Default settings, k = {spec.num_actions - 4}.)"


def doc_sections() -> dict[str, str]:
    """Body of every generated section of docs/observation.md, by section name."""
    return {
        "obs_fields": _fields_markdown(),
        "obs_sizes": _sizes_markdown(),
        "ego_features": _features_markdown("ego"),
        "vehicle_features": _features_markdown("vehicles"),
        "map_features": _features_markdown("map"),
        "vocabulary": _vocabulary_markdown(),
        "actions": _actions_markdown(),
        "normalization": scales_markdown(),
    }


def render_doc(text: str, sections: dict[str, str] | None = None) -> str:
    """`text` with every generated section replaced by its current body; every section's
    markers must be in `text` once, in order."""
    sections = doc_sections() if sections is None else sections
    for name, body in sections.items():
        text = replace_section(text, name, body, append=False)
    return text


def stale_sections(path: Path | str = DOC_PATH) -> list[str]:
    """Names of the generated sections of `path` that differ from what the code says now."""
    text = Path(path).read_text(encoding="utf-8")
    return [name for name, body in doc_sections().items() if section_block(name, body) not in text]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m safecav.envs.observation_doc",
        description="Regenerate the generated sections of docs/observation.md.",
    )
    ap.add_argument("--path", default=str(DOC_PATH), help="the Markdown file")
    ap.add_argument("--check", action="store_true", help="only report stale sections")
    args = ap.parse_args(argv)
    path = Path(args.path)
    if args.check:
        stale = stale_sections(path)
        if stale:
            fix = "python -m safecav.envs.observation_doc"
            print(f"{path}: stale sections {', '.join(stale)}; run {fix}")
            return 1
        print(f"{path}: up to date")
        return 0
    atomic_write_bytes(path, render_doc(path.read_text(encoding="utf-8")).encode("utf-8"))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

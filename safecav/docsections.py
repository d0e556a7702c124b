"""Generated sections of Markdown documents: the text between `<!-- NAME:start -->` and
`<!-- NAME:end -->` belongs to the code that writes it (docs/observation.md from
`safecav.envs.observation_doc`, the pages of docs/benchmarks/ from the scripts in
benchmarks/), the rest is written by hand and left alone."""

from __future__ import annotations

import re

_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def markers(name: str) -> tuple[str, str]:
    """Start and end marker lines of section `name`."""
    if not _NAME.match(name):
        raise ValueError(f"section name must match [a-z][a-z0-9_]*, got {name!r}")
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def section_block(name: str, body: str) -> str:
    """Section `name` holding `body`, with its markers, as it stands in the document."""
    start, end = markers(name)
    return f"{start}\n{body.strip()}\n{end}"


def replace_section(text: str, name: str, body: str, append: bool = True) -> str:
    """`text` with section `name` set to `body`; a section that is not there yet is appended
    (`append`) or an error."""
    start, end = markers(name)
    n_start, n_end = text.count(start), text.count(end)
    if n_start == 0 and n_end == 0 and append:
        return text.rstrip("\n") + "\n\n" + section_block(name, body) + "\n"
    i, j = text.find(start), text.find(end)
    if n_start != 1 or n_end != 1 or j < i:
        raise ValueError(
            f"the section markers of {name!r} are malformed in the document: expected one "
            f"{start} followed by one {end}, found {n_start} and {n_end}"
        )
    return text[:i] + section_block(name, body) + text[j + len(end) :]

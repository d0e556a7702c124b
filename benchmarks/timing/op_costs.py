"""What one eager torch op costs per element on this CPU, for the op classes the shield uses.

The shield's verdict is about 1,300 eager ops on tensors of 20,000-200,000 elements
(docs/benchmarks/shield-latency.md, `shield_parts`), and which op a computation is written
with matters more than how many elements it touches: this prints and writes the nanoseconds
per element of each class, on float32 [512, 5, 3, 25] tensors (192,000 elements, a hidden-rows
sized block) and, for the reductions with an index, on [3, 512, 5, 13] (the QP's rows), one
thread, best of `--repeats` timings of 50 calls each.

    python -m benchmarks.timing.op_costs            # writes its section
    python -m benchmarks.timing.op_costs --no-write # prints only
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from benchmarks.common import (
    add_malloc_option,
    command_line,
    load_average,
    machine_line,
    page,
    set_malloc,
    utc_now,
    write_section,
)
from safecav.safety.reductions import first_true

SECTION = "op_costs"
PAGE = page("shield-latency")


def _ns_per_element(fn: Callable[[], object], elements: int, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(50):
            fn()
        best = min(best, (time.perf_counter() - t0) / 50)
    return 1e9 * best / elements


def cases() -> list[tuple[str, Callable[[], object], int]]:
    """(op, call, elements) for every op class timed."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(512, 5, 3, 25, generator=gen)
    b = torch.randn(512, 5, 3, 25, generator=gen)
    mask = a > 0
    out = torch.empty_like(a)
    rows = torch.randn(3, 512, 5, 13, generator=gen)
    table = torch.randn(4, 2, generator=gen)
    road = torch.randint(0, 4, (512, 5, 10), generator=gen)
    rows_first = rows.movedim(-1, 0).contiguous()  # [13, 3, 512, 5], the row axis leading
    pairs = torch.randn(43_000, 1, generator=gen)  # the sight lines' pairs, by a box or lane
    per_box = torch.randn(4, generator=gen)
    packed = torch.randn(512, 5, 10, 22, generator=gen)  # an observation's vehicle features
    fields = packed.movedim(-1, 0).contiguous()
    ego_x = torch.randn(512, 5, 1, generator=gen)
    n, m = a.numel(), rows.numel()
    return [
        ("`a * b`", lambda: a * b, n),
        ("`torch.maximum(a, b)`", lambda: torch.maximum(a, b), n),
        ("`a > b` (bool out)", lambda: a > b, n),
        ("`torch.gt(a, b, out=float32)`", lambda: torch.gt(a, b, out=out), n),
        ("`mask & mask`", lambda: mask & mask, n),
        ("`mask.to(float32)`", lambda: mask.to(torch.float32), n),
        ("`torch.where(mask, a, b)`", lambda: torch.where(mask, a, b), n),
        ("`b.masked_fill(mask, 0)`", lambda: b.masked_fill(mask, 0.0), n),
        ("`mask.to(uint8).argmax(-1)` (P = 25)", lambda: mask.to(torch.uint8).argmax(-1), n),
        ("`first_true(mask)` (byte max, P = 25)", lambda: first_true(mask), n),
        ("`rows.min(-1)` (J = 13)", lambda: rows.min(-1), m),
        ("`rows.amin(-1)` (J = 13)", lambda: rows.amin(-1), m),
        ("`rows_first.amin(0)` (J = 13 leading)", lambda: rows_first.amin(0), m),
        ("`rows_first.min(0)` (J = 13 leading)", lambda: rows_first.min(0), m),
        ("`per_box - pairs`, [43000, 1] by [4]", lambda: per_box - pairs, 4 * pairs.numel()),
        (
            "`per_box[:, None] - pairs.T`, [4, 1] by [1, 43000]",
            lambda: per_box[:, None] - pairs.T,
            4 * pairs.numel(),
        ),
        (
            "`packed[..., 12] - ego_x` (a feature of [512, 5, 10, 22])",
            lambda: packed[..., 12] - ego_x,
            packed[..., 0].numel(),
        ),
        ("`fields[12] - ego_x` (the same, fields first)", lambda: fields[12] - ego_x, 25_600),
        ("`table[road]` ([4, 2] table)", lambda: table[road], road.numel()),
        (
            "`table.index_select(0, road.view(-1))`",
            lambda: table.index_select(0, road.view(-1)),
            road.numel(),
        ),
    ]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="timings per op (best kept)")
    ap.add_argument("--no-write", action="store_true", help="print only, write no page")
    add_malloc_option(ap)
    args = ap.parse_args(argv)
    if args.repeats < 1:
        raise SystemExit(f"--repeats must be >= 1, got {args.repeats}")
    memory = set_malloc(args.malloc)
    torch.set_num_threads(1)
    load_before = load_average()
    rows = ["| op | ns per element |", "| --- | ---: |"]
    for name, fn, elements in cases():
        ns = _ns_per_element(fn, elements, args.repeats)
        rows.append(f"| {name} | {ns:.2f} |")
        print(f"{name}: {ns:.2f} ns per element", flush=True)
    text = "\n".join(
        [
            "## What one eager op costs per element",
            "",
            f"Command: `{command_line()}`; run {utc_now()}. "
            f"{machine_line(load_before, load_average())} {memory} One thread; float32 "
            "[512, 5, 3, 25] operands (bool masks from `a > 0`), the row reductions on "
            "[3, 512, 5, 13] and on the same rows laid out row axis first, the broadcasts of "
            "43,000 pairs by 4 boxes both ways round, a feature read from packed vehicle "
            "features and from the same features stored fields first, the gathers of a [4, 2] "
            "table by [512, 5, 10] road indices; best "
            f"of {args.repeats} timings of 50 calls.",
            "",
            *rows,
        ]
    )
    print()
    print(text)
    if not args.no_write:
        print(f"\nwrote {write_section(SECTION, text, PAGE)}")


if __name__ == "__main__":
    main()

"""The V2X channel's cost per step: `highway-hard` at B = 512 without a shield, the perfect
channel beside an impaired one (loss 0.3, latency 0.3 s, noise), interleaved so that both see
the same load, eager and compiled.

Run: python -m benchmarks.timing.v2x_overhead [--modes eager,compiled] [--note TEXT]; writes the
section "v2x_overhead" of docs/benchmarks/v2x-robustness.md.
"""

from __future__ import annotations

import argparse
import time

import safecav
from benchmarks.common import command_line, page, write_section
from benchmarks.studies.v2x_robustness import SEED


def overhead(batch: int, steps: int, repeats: int, compile: bool = False) -> dict:
    """Step time [ms] of `highway-hard` at `batch` without a shield, perfect channel beside an
    impaired one (loss 0.3, latency 0.3 s, noise), interleaved so that both see the same load;
    eager or compiled (`safecav.make(..., compile=True)`, warmed up before timing)."""
    import torch

    torch.set_num_threads(1)  # on a loaded 2-core machine one thread is the steadier
    impaired = dict(v2x_loss=0.3, v2x_latency=0.3, v2x_position_noise=1.0, v2x_speed_noise=0.5)
    common = dict(num_envs=batch, seed=SEED, compile=compile)
    envs = {
        "perfect": safecav.make("highway-hard", **common),
        "impaired": safecav.make("highway-hard", **common, **impaired),
    }
    best = {name: float("inf") for name in envs}
    act = torch.zeros(batch, envs["perfect"].num_agents, dtype=torch.long)
    for env in envs.values():
        env.reset()
        for _ in range(3 if compile else 0):  # compilation, then a warm graph
            env.step(act)
    for _ in range(repeats):
        for name, env in envs.items():
            start = time.perf_counter()
            for _ in range(steps):
                env.step(act)
            best[name] = min(best[name], 1000 * (time.perf_counter() - start) / steps)
    return {**best, "added": best["impaired"] / best["perfect"] - 1.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--modes",
        type=lambda text: text.split(","),
        default=["eager", "compiled"],
        help="eager, compiled or both (comma-separated)",
    )
    ap.add_argument("--note", default="", help="load / machine note")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    lines = []
    for mode in args.modes:
        res = overhead(batch=512, steps=10, repeats=7, compile=mode == "compiled")
        lines.append(
            f"- {mode}: perfect channel {res['perfect']:.1f} ms per step, impaired channel "
            f"{res['impaired']:.1f} ms per step: the channel adds "
            f"{100 * res['added']:.0f}% (goal: under 15%)."
        )
        print(lines[-1], flush=True)
    body = "\n".join(
        [
            f"Measured by `{command_line()}`: `highway-hard`, B = 512, no shield, 1 thread, "
            "best of 7 x 10 steps, perfect and impaired channel (loss 0.3, latency 0.3 s, "
            "noise 1 m / 0.5 m/s) interleaved" + (f"; {args.note}" if args.note else "") + ".",
            "",
            *lines,
        ]
    )
    if not args.no_write:
        write_section("v2x_overhead", body, page("v2x-robustness"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

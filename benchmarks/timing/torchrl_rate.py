"""The TorchRL env's step rate against the batched env it wraps, shield on, in one run.

Both step `highway-hard` (and `intersection`) at B = 512 with the mask shield, eager (the
default path), with random actions drawn from the same Discrete(K+1) mask
(`BatchedEnv.action_mask`). The TorchRL env runs TorchRL's own loop, `step_and_maybe_reset`,
so its rate includes the flattening and normalisation of observations, the tensordicts, the
action spec's mask update and the resets of finished lanes. Windows of the two alternate, so
that both see the same load. Goal (issue 31): the TorchRL env at >= 0.8 of the native rate.

    python -m benchmarks.timing.torchrl_rate            # writes the section `torchrl_env`
    python -m benchmarks.timing.torchrl_rate --quick    # smoke run, prints only

The section lands in docs/benchmarks/sim-throughput.md.
"""

from __future__ import annotations

import argparse
import time

import torch

import safecav
from benchmarks.common import (
    command_line,
    load_average,
    machine_line,
    page,
    utc_now,
    write_section,
)
from benchmarks.timing.sim_measure import sample_actions

PAGE = page("sim-throughput")
SECTION = "torchrl_env"
SCENARIOS = ("highway-hard", "intersection")


def compare(scenario: str, batch: int, window: float, rounds: int, seed: int = 0) -> dict:
    """Steps per second of the native env and of the TorchRL env, best window of `rounds`."""
    kw = dict(num_envs=batch, seed=seed, shield="mask")
    native = safecav.make(scenario, **kw)
    trl = safecav.torchrl_env(scenario, **kw)
    gen_n, gen_t = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    _, info = native.current()
    td = trl.reset()

    def native_steps(until: float) -> int:
        nonlocal info
        steps = 0
        while time.perf_counter() < until:
            _, _, _, _, _, info = native.step(sample_actions(native.action_mask(info), gen_n))
            steps += 1
        return steps

    def torchrl_steps(until: float) -> int:
        nonlocal td
        steps = 0
        while time.perf_counter() < until:
            td["agents", "action"] = sample_actions(td["agents", "action_mask"], gen_t)
            _, td = trl.step_and_maybe_reset(td)
            steps += 1
        return steps

    best = {"native": 0.0, "torchrl": 0.0}
    native_steps(time.perf_counter() + window / 2)  # warm-up
    torchrl_steps(time.perf_counter() + window / 2)
    for _ in range(rounds):
        for name, run in (("native", native_steps), ("torchrl", torchrl_steps)):
            start = time.perf_counter()
            steps = run(start + window)
            best[name] = max(best[name], steps / (time.perf_counter() - start))
    return {**best, "ratio": best["torchrl"] / best["native"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--window", type=float, default=6.0, help="timed window per round [s]")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="small run, prints only")
    ap.add_argument("--note", default="", help="free text appended to the section")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.batch, args.window, args.rounds, args.no_write = 16, 0.5, 1, True
    load_before = load_average()
    rows = [
        "| scenario | native steps / s | TorchRL steps / s | ratio (goal >= 0.8) |",
        "| --- | ---: | ---: | ---: |",
    ]
    for scenario in SCENARIOS:
        r = compare(scenario, args.batch, args.window, args.rounds)
        rows.append(f"| {scenario} | {r['native']:.2f} | {r['torchrl']:.2f} | {r['ratio']:.2f} |")
        print(rows[-1], flush=True)
    load_after = load_average()
    body = "\n".join(
        [
            "## The TorchRL env against the batched env",
            "",
            f"Command: `{command_line(argv)}`; run {utc_now()}. "
            f"{machine_line(load_before, load_after, packages=('torchrl', 'tensordict'))}",
            "",
            f"B = {args.batch}, mask shield, comm on, eager (the default), "
            f"{torch.get_num_threads()} threads; random actions from the Discrete(K+1) mask; "
            "the TorchRL env in `step_and_maybe_reset` (flat normalised observations, "
            f"tensordicts, the mask update, resets); best of {args.rounds} alternating "
            f"windows of {args.window:g} s.",
            "",
            *rows,
            *(["", args.note] if args.note else []),
        ]
    )
    print(body)
    if not args.no_write:
        write_section(SECTION, body, PAGE)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Determinism and threads under load: is training the same run bit for bit whatever the thread
count and whatever else loads the cores, and what do threads cost when the cores are busy?

Run: python -m benchmarks.timing.determinism [--cycles 8] [--num-envs 64] [--runs 3]

1. `--runs` gt-ca2c runs on highway with two torch threads, side by side (each one loads the
   cores for the others), plus one with one thread: a SHA-256 of every trained parameter.
2. Training throughput (agent-steps/s, rollout and updates) with one and two threads, on a
   quiet machine and beside a process that keeps both cores busy with torch work.
3. The cost of the deterministic window gather (`safecav.models.history.gather_windows`)
   against the advanced-indexing gather it replaced, forward and backward at training size.
Each measurement runs in a fresh process. Writes its section into docs/benchmarks/determinism.md.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import hashlib
import multiprocessing
import subprocess
import sys
import time

import torch

from benchmarks.common import (
    command_line,
    load_average,
    machine_line,
    page,
    utc_now,
    write_section,
)
from safecav.algo.config import method_config
from safecav.algo.trainer import Trainer

BUSY = (
    "import time, torch\n"
    "torch.set_num_threads(2)\n"
    "a = torch.randn(300, 300)\n"
    "while True:\n"
    "    a = torch.tanh(a @ a)\n"
)
"""A process that keeps two cores busy with torch work of its own."""


def _train(num_envs: int, cycles: int, threads: int) -> tuple[str, float]:
    """(hash of the trained parameters, agent-steps/s after one warm-up cycle)."""
    cfg = method_config(
        "gt-ca2c",
        scenario="highway",
        num_envs=num_envs,
        threads=threads,
        total_steps=num_envs * 16 * (cycles + 1),
    )
    trainer = Trainer(cfg)
    trainer.cycle()
    t0 = time.perf_counter()
    for _ in range(cycles):
        trainer.cycle()
    rate = cycles * cfg.rollout_steps * num_envs * trainer.env.num_agents
    rate /= time.perf_counter() - t0
    digest = hashlib.sha256()
    for tensor in trainer.agents.state_dict().values():
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16], rate


def _fresh(jobs: list[tuple[int, int, int]]) -> list[tuple[str, float]]:
    """`_train(*job)` for every job, side by side, each in a fresh process."""
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(len(jobs), ctx) as pool:
        return [f.result() for f in [pool.submit(_train, *job) for job in jobs]]


def _gather_cost(repeats: int = 200) -> tuple[float, float]:
    """Milliseconds per forward + backward of the old and the new window gather."""
    from safecav.models.history import gather_windows, window_index

    def indexed(frames, index):
        lane = torch.arange(frames.shape[1]).view(1, -1, 1)
        return frames[index, lane].transpose(2, 3)

    gen = torch.Generator().manual_seed(0)
    frames = torch.randn(20, 64, 3, 64, generator=gen, requires_grad=True)
    index = window_index(torch.rand(16, 64, generator=gen) < 0.05, 5)
    upstream = torch.randn(16, 64, 3, 5, 64, generator=gen)
    out = []
    for fn in (indexed, gather_windows):
        t0 = time.perf_counter()
        for _ in range(repeats):
            frames.grad = None
            (fn(frames, index) * upstream).sum().backward()
        out.append(1e3 * (time.perf_counter() - t0) / repeats)
    return out[0], out[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=8)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.cycles < 1 or args.num_envs < 1 or args.runs < 2:
        ap.error("--cycles and --num-envs must be positive, --runs at least 2")
    load0 = load_average()
    side = _fresh([(args.num_envs, args.cycles, 2)] * args.runs)
    ((one_hash, _),) = _fresh([(args.num_envs, args.cycles, 1)])
    hashes = [h for h, _ in side]
    print(f"{args.runs} two-thread runs side by side: {hashes}; one thread: {one_hash}")
    rates = {}
    for loaded in (False, True):
        busy = subprocess.Popen([sys.executable, "-c", BUSY]) if loaded else None
        try:
            for threads in (1, 2):
                ((h, rate),) = _fresh([(args.num_envs, args.cycles, threads)])
                rates[loaded, threads] = (rate, h)
                print(f"loaded {loaded} threads {threads}: {rate:,.0f} agent-steps/s ({h})")
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    torch.set_num_threads(2)
    old_ms, new_ms = _gather_cost()
    print(f"window gather forward + backward: indexing {old_ms:.2f} ms, gather {new_ms:.2f} ms")
    load1 = load_average()
    every = set(hashes) | {one_hash} | {h for _, h in rates.values()}
    verdict = (
        f"All {len(hashes) + 1 + len(rates)} runs trained the same parameters bit for bit "
        "(one hash), with one thread or two, side by side or beside the busy process."
        if len(every) == 1
        else f"The runs differ: {len(every)} different hashes."
    )
    body = "\n".join(
        [
            "## Determinism and threads under load",
            "",
            f"Measured by `{command_line(None if argv is None else ['determinism', *argv])}` "
            f"({utc_now()}): gt-ca2c on `highway`, B = {args.num_envs}, {args.cycles} timed "
            f"cycles after one warm-up, each run in a fresh process. {machine_line(load0, load1)}",
            "",
            f"- {args.runs} runs with two threads side by side, then one with one thread: "
            f"parameter hashes {', '.join(hashes)} and {one_hash}. {verdict}",
            "- The load-dependent source was the rollout's window gather: advanced indexing "
            "(`frames[index, lane]`), whose backward is an accumulating `index_put` that torch's "
            "CPU kernel runs with atomic float adds across threads, in scheduling order. "
            "`gather_windows` now gathers, and its backward adds in a fixed order "
            f"(forward + backward at training size: {old_ms:.2f} ms before, {new_ms:.2f} ms "
            "after, two threads). `torch.use_deterministic_algorithms(True)` fixed it too, by "
            "the same swap; it is not needed now.",
            "",
            "| cores | torch threads | agent-steps / s |",
            "| --- | ---: | ---: |",
            *(
                f"| {'busy (another process, 2 threads)' if loaded else 'quiet'} | {threads} "
                f"| {rate:,.0f} |"
                for (loaded, threads), (rate, _) in rates.items()
            ),
            "",
            "Threads change the speed, never the result: `--threads` (every command) picks "
            "them; the default is the cores other processes leave free (the 1-minute load "
            "average taken off the cores, `safecav.runtime.default_threads`), and `safecav "
            "reproduce` gives each of its jobs one thread (jobs x threads <= cores).",
        ]
    )
    if not args.no_write:
        write_section("determinism", body, page("determinism"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

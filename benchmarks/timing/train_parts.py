"""Where a CMAA2C training cycle spends its time, and what the padding-free graphs save.

Run: python -m benchmarks.timing.train_parts [--num-envs 256] [--cycles 5] [--threads 2]

Three measurements on `highway`, gt-ca2c, B = --num-envs, median over repeats:
  1. one training cycle split into its parts (`Trainer.cycle` with each part timed), eager and
     compiled (`compile=true`; compilation not timed);
  2. building one frame's graphs at the model's slot counts (19 nodes) against the scene's own
     (`models.graph_config`: 8 nodes);
  3. the GCN's forward and backward over a 20-frame rollout: the padded graphs with the agents
     moved first as a view, the same copied agents-first (what `PerAgent` does for the
     GCN-Transformer), and the graphs without their padding slots (`models.encoder_input`).
Writes its section into docs/benchmarks/train-throughput.md.
"""

from __future__ import annotations

import argparse
import functools
import statistics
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
from safecav.models import build_graph, encoder_input
from safecav.models.graph import Graph

PARTS = {  # label: (attribute path on the trainer, method name)
    "update": ("", "_update"),
    "env step (with the shield)": ("env", "step"),
    "acting (logits and draw)": ("", "act"),
    "graph of the new frame": ("", "_graph_of"),
    "frame tokens": ("", "_encode"),
}


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def cycle_split(num_envs: int, cycles: int, compiled: bool) -> tuple[float, dict[str, float]]:
    cfg = method_config(
        "gt-ca2c",
        scenario="highway",
        num_envs=num_envs,
        total_steps=num_envs * 16 * (cycles + 2),
        env={"compile": True} if compiled else {},
    )
    trainer = Trainer(cfg)
    spent: dict[str, float] = {}
    for label, (owner, name) in PARTS.items():
        obj = getattr(trainer, owner) if owner else trainer
        inner = getattr(obj, name)

        @functools.wraps(inner)
        def timed(*args, _inner=inner, _label=label, **kwargs):
            t0 = time.perf_counter()
            out = _inner(*args, **kwargs)
            spent[_label] = spent.get(_label, 0.0) + time.perf_counter() - t0
            return out

        setattr(obj, name, timed)
    trainer.cycle()  # warm-up (and compilation)
    spent.clear()
    t0 = time.perf_counter()
    for _ in range(cycles):
        trainer.cycle()
    total = (time.perf_counter() - t0) / cycles
    return 1000 * total, {k: 1000 * v / cycles for k, v in spent.items()}


def graph_and_gcn(num_envs: int, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    cfg = method_config("gt-ca2c", scenario="highway", num_envs=num_envs, total_steps=10**6)
    trainer = Trainer(cfg)
    trainer.cycle()
    obs, full, scene = trainer.obs, trainer.model_cfg, trainer.graphs.cfg
    building = {
        f"model's slot counts ({full.num_nodes} nodes)": median_ms(
            lambda: build_graph(obs, full), repeats
        ),
        f"scene's own ({scene.num_nodes} nodes)": median_ms(
            lambda: build_graph(obs, scene), repeats
        ),
    }
    # A 20-frame rollout [L, B, A, ...] at the model's slot counts, from the frame history.
    window = Graph(*(x.movedim(2, 0) for x in build_rollout(trainer, full)))
    agents, params = trainer.agents, list(trainer.agents.stacked)

    def fwd_bwd(graph: Graph, agent_dim: int, contiguous: bool):
        before = agents.contiguous_agents
        agents.contiguous_agents = contiguous
        try:
            tokens = agents.call("encoder.encode_frames", graph, agent_dim=agent_dim)
            torch.autograd.grad(tokens.square().sum(), params, allow_unused=True)
        finally:
            agents.contiguous_agents = before

    stacked = Graph(*(x.contiguous() for x in window))  # [L, B, A, ...]
    gcn = {
        "padded, agents first as a view (no copy)": median_ms(
            lambda: fwd_bwd(stacked, 2, contiguous=False), repeats
        ),
        "padded, agents first": median_ms(lambda: fwd_bwd(stacked, 2, contiguous=True), repeats),
        "without padding slots, agents first": median_ms(
            lambda: fwd_bwd(encoder_input(full, stacked), 2, contiguous=True), repeats
        ),
    }
    return building, gcn


def build_rollout(trainer: Trainer, cfg) -> Graph:
    """20 frames [B, A, L, ...]: the current frame 20 times, built at `cfg`'s slot counts."""
    frames = [build_graph(trainer.obs, cfg)] * 20
    return Graph(*(torch.stack(parts, dim=2) for parts in zip(*frames, strict=True)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--cycles", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error(f"--threads must be at least 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    load0 = load_average()
    splits = {}
    for mode in ("eager", "compiled"):
        splits[mode] = cycle_split(args.num_envs, args.cycles, mode == "compiled")
        total, parts = splits[mode]
        agent_steps = 16 * args.num_envs * 3 / (total / 1000)
        print(f"{mode}: {total:.0f} ms per cycle, {agent_steps:,.0f} agent-steps/s")
        for label, ms in parts.items():
            print(f"  {label}: {ms:.1f} ms")
    building, gcn = graph_and_gcn(args.num_envs, args.repeats)
    for label, ms in {**building, **gcn}.items():
        print(f"{label}: {ms:.1f} ms")
    load1 = load_average()
    lines = [
        f"Command: `{command_line()}`; run {utc_now()}, {args.threads} torch thread(s). "
        f"{machine_line(load0, load1)} gt-ca2c on `highway`, B = {args.num_envs}.",
        "",
        f"One training cycle (16 steps), mean over {args.cycles} cycles after a warm-up; the "
        "parts are timed inside it, the rest is the rollout's bookkeeping:",
        "",
        "| part | eager [ms / cycle] | compiled [ms / cycle] |",
        "| --- | ---: | ---: |",
        *(
            f"| {label} | {splits['eager'][1].get(label, 0):.1f} | "
            f"{splits['compiled'][1].get(label, 0):.1f} |"
            for label in PARTS
        ),
        f"| whole cycle | {splits['eager'][0]:.0f} | {splits['compiled'][0]:.0f} |",
        "",
        f"Building one frame's graphs (eager, median of {args.repeats}):",
        "",
        "| graphs built at | ms |",
        "| --- | ---: |",
        *(f"| {label} | {ms:.1f} |" for label, ms in building.items()),
        "",
        "The GCN's forward and backward over a 20-frame rollout [20, B, 3, ...] "
        f"(`encoder.encode_frames` through `PerAgent`, median of {args.repeats}):",
        "",
        "| input | ms |",
        "| --- | ---: |",
        *(f"| {label} | {ms:.1f} |" for label, ms in gcn.items()),
    ]
    if not args.no_write:
        body = "## Where a training cycle spends its time\n\n" + "\n".join(lines)
        write_section("train_parts", body, page("train-throughput"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

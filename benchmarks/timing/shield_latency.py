"""Shield latency: the whole batched shield per step, and per QP against OSQP one by one.

- Whole shield: `Shield.solve(obs, available)` for B = 512 episodes of `highway-hard` (5 agents,
  7 actions, 17,920 QPs per step), timed on 20 states a shielded random policy reaches (the
  median of 5 repetitions per state, then the median and best over states), with 1 and 2
  intra-op threads, eager and compiled (`safecav.compiling.compile_static`, as
  `safecav.make(..., compile=True)` compiles it; `--eager-only` skips it).
- Per QP: the same step's exported QPs (`export_qps`) solved by the batched closed form alone
  (`solve_interval_qp`), and a random sample of them solved one by one with OSQP through
  qpsolvers (dense matrices, rows with h = +inf dropped, default settings), side by side.

- Added cost per step: `env.step` with the mask shield minus the same step without it, on the
  same world states and actions, 1 and 2 threads, eager and compiled (`compile=True`).

Goals: whole shield under 5 ms per step and added cost per step under 2 ms (best mode and
thread count); at least 100x faster per QP than OSQP.
Writes its section into docs/benchmarks/shield-latency.md.

    python -m benchmarks.timing.shield_latency            # full run, writes its page
    python -m benchmarks.timing.shield_latency --quick    # smoke run, prints only
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
import warnings

import numpy as np
import torch

import safecav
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
from safecav.compiling import compile_static
from safecav.safety import Shield, ShieldConfig, export_qps, solve_interval_qp

SECTION = "shield_latency"
SCENARIO = "highway-hard"
"""Default scenario (`--scenario`); the section is written only for it."""


def states(scenario: str, batch: int, count: int, seed: int = 0):
    """`count` (env, obs, available) snapshots of a shielded random policy, 5 steps apart."""
    env = safecav.make(scenario, num_envs=batch, seed=seed)
    shield = Shield.of_env(env, ShieldConfig())
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(seed)
    out = []
    for t in range(5 * count):
        res = shield.solve(obs, info["available_actions"])
        if t % 5 == 4:
            out.append((obs, info["available_actions"]))
        score = torch.rand(res.safe.shape, generator=gen).masked_fill(~res.safe, -1.0)
        act = torch.where(res.emergency, env.emergency_stop, score.argmax(-1))
        obs, _, _, _, _, info = env.step(act)
    return env, shield, out


def time_calls(fn, snaps, repeats: int) -> tuple[float, float]:
    """(median over states of the per-state median, best) wall time of fn(obs, avail) [ms]."""
    per_state = []
    for obs, avail in snaps:
        fn(obs, avail)  # warm caches for this state
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(obs, avail)
            ts.append(time.perf_counter() - t0)
        per_state.append(statistics.median(ts))
    return 1e3 * statistics.median(per_state), 1e3 * min(per_state)


def step_cost(
    scenario: str, batch: int, count: int, repeats: int, compile: bool, seed: int = 0
) -> tuple[float, float]:
    """Median over states of `env.step` with the mask shield and without it [ms], on the same
    world states and actions (a shielded random policy's); the shield's verdict for the state
    is computed before the clock starts, as a running env has it from the previous step."""
    kw = {"num_envs": batch, "seed": seed, "compile": compile}
    shielded = safecav.make(scenario, shield="mask", **kw)
    bare = safecav.make(scenario, shield="off", **kw)
    _, info = shielded.reset()
    bare.reset()
    gen = torch.Generator().manual_seed(seed)
    snaps = []
    for t in range(5 * count):
        safe = info["safe_actions"]
        score = torch.rand(safe.shape, generator=gen).masked_fill(~safe, -1.0)
        act = torch.where(safe.any(-1), score.argmax(-1), shielded.emergency_stop)
        if t % 5 == 4:
            snaps.append((shielded.state.clone(), act))
        _, _, _, _, _, info = shielded.step(act)
    medians = {}
    for name, env in (("mask", shielded), ("off", bare)):
        per_state = []
        for state, act in snaps:
            ts = []
            for _ in range(repeats + 1):
                env.state = state.clone()
                env.decide(env.observe(), env.state)  # the state's verdict, before the clock
                t0 = time.perf_counter()
                env.step(act)
                ts.append(time.perf_counter() - t0)
            per_state.append(statistics.median(ts[1:]))
        medians[name] = 1e3 * statistics.median(per_state)
    return medians["mask"], medians["off"]


def osqp_per_qp(qp: dict[str, torch.Tensor], sample: int, seed: int = 0) -> tuple[float, int]:
    """Seconds per QP for `sample` exported QPs solved one by one with OSQP; agreement count."""
    import qpsolvers

    flat = {k: v.flatten(0, 2) for k, v in qp.items()}
    n = flat["u"].shape[0]
    idx = torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:sample]
    d = {k: v.double().numpy() for k, v in flat.items() if k not in ("feasible", "binding")}
    agree = 0
    warnings.simplefilter("ignore")  # OSQP warns on every infeasible QP
    t0 = time.perf_counter()
    for i in idx.tolist():
        keep = np.isfinite(d["h"][i])
        x = qpsolvers.solve_qp(
            d["P"][i],
            d["q"][i],
            d["G"][i][keep],
            d["h"][i][keep],
            lb=d["lb"][i],
            ub=d["ub"][i],
            solver="osqp",
        )
        agree += int((x is not None) == bool(flat["feasible"][i]))
    return (time.perf_counter() - t0) / len(idx), agree


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--states", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--osqp-sample", type=int, default=2000)
    ap.add_argument("--eager-only", action="store_true", help="skip the compiled variants")
    ap.add_argument(
        "--scenario",
        default=SCENARIO,
        choices=safecav.SCENARIO_NAMES,
        help=f"scenario (default {SCENARIO}; others print only)",
    )
    ap.add_argument("--quick", action="store_true", help="small run, prints only")
    add_malloc_option(ap)
    args = ap.parse_args()
    if importlib.util.find_spec("osqp") is None:
        # Checked first: the OSQP column comes after minutes of timing.
        raise SystemExit(
            "shield_latency compares against OSQP, which is not installed: "
            "pip install -c constraints.txt -e '.[bench]'"
        )
    memory_note = set_malloc(args.malloc)
    if args.quick:
        args.batch, args.states, args.repeats, args.osqp_sample = 64, 3, 2, 100
    load0 = load_average()
    started = utc_now()
    torch.set_num_threads(1)
    env, shield, snaps = states(args.scenario, args.batch, args.states)
    b, a, k = snaps[0][1].shape
    n_qp = b * a * k
    rows = []
    with torch.inference_mode():
        for threads in (1, 2):
            torch.set_num_threads(threads)
            med, best = time_calls(shield.solve, snaps, args.repeats)
            rows.append((f"eager, {threads} thread(s)", med, best))
        if not args.eager_only:
            t0 = time.perf_counter()
            compiled = compile_static(shield.solve, data_dependent=True, store_shared=True)
            compiled(*snaps[0])
            compile_s = time.perf_counter() - t0
            for threads in (1, 2):
                torch.set_num_threads(threads)
                med, best = time_calls(compiled, snaps, args.repeats)
                note = f" (compiling took {compile_s:.0f} s)" if threads == 1 else ""
                rows.append((f"compiled, {threads} thread(s){note}", med, best))
    step_rows = []
    for mode in ("eager",) if args.eager_only else ("eager", "compiled"):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            with torch.inference_mode():
                cost = step_cost(
                    args.scenario,
                    args.batch,
                    max(3, args.states // 4),
                    args.repeats,
                    mode == "compiled",
                )
            step_rows.append((mode, threads, *cost))
    torch.set_num_threads(1)
    qp = export_qps(shield, snaps[-1][0])
    g, h = qp["G"][..., 0], qp["h"]
    lb, ub, u_nom = qp["lb"][..., 0], qp["ub"][..., 0], -qp["q"][..., 0]
    ts = []
    for _ in range(10 * args.repeats):
        t0 = time.perf_counter()
        solve_interval_qp(g, h, lb, ub, u_nom)
        ts.append(time.perf_counter() - t0)
    closed = statistics.median(ts) / n_qp
    per_osqp, agree = osqp_per_qp(qp, args.osqp_sample)
    shield_ms = min(r[1] for r in rows)
    whole = shield_ms * 1e-3 / n_qp
    load1 = load_average()
    speedup = per_osqp / whole
    best_added = min(step_rows, key=lambda r: r[2] - r[3])
    added = best_added[2] - best_added[3]
    lines = [
        "## Shield latency",
        "",
        f"Command: `{command_line()}`; run {started}. {machine_line(load0, load1)} " + memory_note,
        "",
        f"Whole shield (`Shield.solve`), `{args.scenario}`, B = {b}, A = {a}, K = {k} "
        f"({n_qp:,} QPs per step), {len(snaps)} states of a shielded random policy, median of "
        f"{args.repeats} calls per state:",
        "",
        "| variant | median over states [ms] | best state [ms] |",
        "| --- | ---: | ---: |",
    ]
    lines += [f"| {name} | {med:.2f} | {best:.2f} |" for name, med, best in rows]
    lines += [
        "",
        f"Added cost per step: `env.step` of `{args.scenario}` at B = {b} with the mask shield "
        "minus the same step without it (same world states and actions; the shield's verdict for "
        "the next state is part of the step):",
        "",
        "| mode | threads | step with shield [ms] | step without [ms] | added [ms] |",
        "| --- | ---: | ---: | ---: | ---: |",
        *(f"| {m} | {t} | {w:.1f} | {o:.1f} | {w - o:.1f} |" for m, t, w, o in step_rows),
        "",
        "Per QP, the same step's exported QPs:",
        "",
        "| solver | time per QP [us] | x OSQP |",
        "| --- | ---: | ---: |",
        f"| OSQP via qpsolvers, one by one ({args.osqp_sample} sampled QPs; feasibility agrees "
        f"on {agree}) | {per_osqp * 1e6:.1f} | 1 |",
        f"| batched closed form `solve_interval_qp` on the exported rows | {closed * 1e6:.4f} | "
        f"{per_osqp / closed:,.0f} |",
        f"| whole shield (rows, bands and solve, best variant) per QP | {whole * 1e6:.4f} | "
        f"{per_osqp / whole:,.0f} |",
        "",
        f"Goals: whole shield under 5 ms per step: {shield_ms:.2f} ms, "
        f"{'met' if shield_ms < 5.0 else 'not met'}; added cost per step under 2 ms: "
        f"{added:.1f} ms ({best_added[0]}, {best_added[1]} thread(s)), "
        f"{'met' if added < 2.0 else 'not met'}; at least 100x "
        "faster per QP than OSQP: "
        f"{speedup:,.0f}x (whole shield), {'met' if speedup >= 100 else 'not met'}.",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.quick and args.scenario == SCENARIO:
        write_section(SECTION, body, page("shield-latency"))


if __name__ == "__main__":
    main()

"""Sim-to-sim episode by episode: where SUMO's return differs from the embedded simulator's.

`sim_to_sim.py` compares cells; this pairs the same episodes (same lane, same episode count,
so the same spawn) of one scenario and policy in both simulators and splits the return ratio by
whether non-CAVs collided (the red-light runner and a UCV) in either simulator: the embedded
UCVs yield to crossing traffic that will enter, runners included, while SUMO's on green do not.

Run: python -m benchmarks.studies.sim_to_sim_pairs [--scenario intersection] [--policy gt-ca2c
--checkpoint RUN] [--episodes 100]; writes the section "sim_to_sim_pairs" of
docs/benchmarks/sim-to-sim.md.
"""

from __future__ import annotations

import argparse
import sys

import torch

from benchmarks.common import command_line, page, write_section
from benchmarks.studies.sim_to_sim import run_in
from safecav.protocol import TEST_SEED_BASE


def by_episode(metrics: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Metrics ordered by (lane, episode count): the same order in both simulators."""
    order = torch.argsort(metrics["lane"] * (1 << 32) + metrics["episode"])
    return {k: v[order] for k, v in metrics.items()}


def split(embedded: dict[str, torch.Tensor], sumo: dict[str, torch.Tensor]) -> dict:
    """Return ratios over all paired episodes and over those without a non-CAV collision."""
    if not (
        torch.equal(embedded["lane"], sumo["lane"])
        and torch.equal(embedded["episode"], sumo["episode"])
    ):
        raise ValueError("the two simulators ran different episodes")
    crash_e, crash_s = embedded["noncav_collision"] > 0, sumo["noncav_collision"] > 0
    clean = ~crash_e & ~crash_s

    def ratio(mask: torch.Tensor) -> float:
        if not mask.any():
            return float("nan")
        return float(sumo["return"][mask].mean() / embedded["return"][mask].mean())

    return {
        "episodes": int(clean.numel()),
        "clean": int(clean.sum()),
        "noncav_embedded": int(crash_e.sum()),
        "noncav_sumo": int(crash_s.sum()),
        "ratio_all": ratio(torch.ones_like(clean)),
        "ratio_clean": ratio(clean),
        "ratio_noncav": ratio(crash_s),
        "cav_collisions": (int(embedded["collided"].sum()), int(sumo["collided"].sum())),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--policy", default="gt-ca2c", help="random, idm-mobil or gt-ca2c")
    ap.add_argument("--checkpoint", default="runs/learning/intersection-gt-ca2c")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--num-envs", type=int, default=20, help="batch lanes (spawn layout)")
    ap.add_argument("--seed", type=int, default=TEST_SEED_BASE + 13, help="test seed")
    ap.add_argument("--comm", default="on", choices=["on", "off"])
    ap.add_argument("--jobs", type=int, default=1, help="SUMO processes")
    ap.add_argument("--note", default="", help="load / machine note for the section")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    checkpoint = args.checkpoint if args.policy == "gt-ca2c" else None
    comm = args.comm == "on"
    args.shield, args.ucv_model = "mask", "idm"
    embedded, sumo = (
        run_in(simulator, args.scenario, args.policy, checkpoint, comm, args).metrics
        for simulator in ("embedded", "sumo")
    )
    res = split(by_episode(embedded), by_episode(sumo))
    body = (
        f"Measured by `{command_line()}`"
        + (f" ({args.note})" if args.note else "")
        + f": {args.policy} on `{args.scenario}`, comm {args.comm}, shield mask, "
        f"{res['episodes']} episodes paired by spawn. Non-CAV collisions (the HAZV and a UCV): "
        f"{res['noncav_embedded']} embedded, {res['noncav_sumo']} in SUMO. SUMO / embedded "
        f"return: {res['ratio_all']:.2f} over all episodes, {res['ratio_clean']:.2f} over the "
        f"{res['clean']} without a non-CAV collision in either, "
        f"{res['ratio_noncav']:.2f} over those with one in SUMO. "
        f"CAV collisions (embedded, SUMO): {res['cav_collisions']}."
    )
    print(body)
    if not args.no_write:
        print(f"wrote {write_section('sim_to_sim_pairs', body, page('sim-to-sim'))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

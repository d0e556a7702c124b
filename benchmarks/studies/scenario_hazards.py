"""Measure how the spawn ranges make each hazard avoidable with V2X and not always without.

Intersection: CAVs drive keep-lane; for every CAV, the first step at which it knows the HAZV,
and whether it can still stop before the junction from there (full brake after one 0.1 s
decision step), with and without communication; plus how often keep-lane ends in a CAV-HAZV
collision (the hazard is real).
Highway: at the hazard onset, the gap between the HAZV and CAV 0 right behind it against the
distance a full brake after a reaction delay needs (both at worst-case decelerations), for the
delays of one decision step (a CAV that knows) and longer ones (a CAV that learns late); and
whether the CAVs further back in the HAZV's lane know the HAZV at onset, with and without V2X.

Run: python -m benchmarks.studies.scenario_hazards [--episodes 1000]; writes docs/scenarios.md's
section "scenario_hazards".
"""

from __future__ import annotations

import argparse
import sys

import torch

import safecav
from benchmarks.common import ROOT, write_section

DOC = ROOT / "docs" / "scenarios.md"


def stop_distance(v: torch.Tensor, decel: float, reaction: float) -> torch.Tensor:
    return v * reaction + v * v / (2 * decel)


def intersection(episodes: int, seed: int) -> dict[str, float]:
    out: dict[str, float] = {}
    for comm in (True, False):
        env = safecav.make("intersection", num_envs=episodes, seed=seed, comm=comm)
        env.reset()
        a = env.num_agents
        decel = env.config.vehicle.max_decel
        entry = float(env.road.junction_entry_s[0])
        learned = torch.zeros(episodes, a, dtype=torch.bool)
        can_stop = torch.zeros(episodes, a, dtype=torch.bool)
        known_at_start = None
        hazard_collision = torch.zeros(episodes, dtype=torch.bool)
        live = torch.ones(episodes, dtype=torch.bool)
        keep = torch.zeros(episodes, a, dtype=torch.long)
        for _ in range(env.config.horizon_steps):
            st = env.state
            know = env.knowledge(st).known[:, :, -1]  # [B, A] HAZV known
            if known_at_start is None:
                known_at_start = know.clone()
            dist = entry - (st.s[:, :a] + 0.5 * st.length[:, :a])
            first = know & ~learned & live.unsqueeze(1)
            ok = dist >= stop_distance(st.speed[:, :a], decel, env.config.dt)
            can_stop |= first & ok
            learned |= first
            _, _, _, _, _, info = env.step(keep)
            if "final_index" in info:
                idx = info["final_index"]
                fs = info["final_state"]
                hit = fs.crashed[:, :a].any(1) & fs.crashed[:, -1]
                hazard_collision[idx] |= hit & live[idx]
                live[idx] = False
            if not live.any():
                break
        tag = "comm" if comm else "no_comm"
        out[f"{tag}_known_at_start"] = float(known_at_start.float().mean())
        out[f"{tag}_can_stop"] = float(can_stop.float().mean())
        out[f"{tag}_hazard_collision"] = float(hazard_collision.float().mean())
    return out


def highway(episodes: int, seed: int) -> dict[str, float]:
    out: dict[str, float] = {}
    for comm in (True, False):
        env = safecav.make("highway", num_envs=episodes, seed=seed, comm=comm)
        env.reset()
        vp = env.config.vehicle
        a = env.num_agents
        onset = env.state.hazard_onset
        keep = torch.zeros(episodes, a, dtype=torch.long)
        captured = torch.zeros(episodes, dtype=torch.bool)
        gap = torch.zeros(episodes)
        v_c = torch.zeros(episodes)
        v_h = torch.zeros(episodes)
        rear_total = torch.zeros(episodes)
        rear_known = torch.zeros(episodes)
        for _ in range(env.config.horizon_steps):
            st = env.state
            now = (st.time >= onset) & ~captured & (st.episode == 0)
            if now.any():
                know = env.knowledge(st).known[:, :, -1]  # [B, A]
                gap = torch.where(now, st.s[:, -1] - st.s[:, 0] - st.length[:, 0], gap)
                v_c = torch.where(now, st.speed[:, 0], v_c)
                v_h = torch.where(now, st.speed[:, -1], v_h)
                same = (st.lane[:, 1:a] == st.lane[:, -1:]) & (st.s[:, 1:a] < st.s[:, :1])
                rear_total = torch.where(now, same.sum(1).float(), rear_total)
                rear_known = torch.where(now, (same & know[:, 1:]).sum(1).float(), rear_known)
                captured |= now
            if captured.all():
                break
            env.step(keep)
        tag = "comm" if comm else "no_comm"
        out[f"{tag}_rear_known"] = float(rear_known.sum() / rear_total.sum().clamp(min=1))
        out["rear_in_lane"] = float(rear_total.sum())
        roll = vp.rolling_resistance * 9.81
        hazard_decel = env.scenario.config.hazard_brake[1] * vp.max_brake_decel + roll
        for reaction in (0.1, 0.5, 1.0):
            need = stop_distance(v_c, vp.max_decel, reaction) - v_h * v_h / (2 * hazard_decel)
            margin = gap - need
            out[f"margin_min_{reaction}"] = float(margin.min())
            out[f"unavoidable_{reaction}"] = float((margin < 0).float().mean())
        brake_only = env.config.brake_band[1] * vp.max_brake_decel + roll
        need = stop_distance(v_c, brake_only, 0.1) - v_h * v_h / (2 * hazard_decel)
        out["unavoidable_brake_action"] = float((gap - need < 0).float().mean())
        out["captured"] = float(captured.float().mean())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    it = intersection(args.episodes, args.seed)
    hw = highway(args.episodes, args.seed)
    body = "\n".join(
        [
            "Measured by `python -m benchmarks.studies.scenario_hazards "
            f"--episodes {args.episodes} "
            f"--seed {args.seed}` ({args.episodes} episodes per scenario, keep-lane CAVs).",
            "",
            "| intersection | with V2X | without V2X |",
            "| --- | ---: | ---: |",
            f"| CAVs that know the HAZV at spawn | {it['comm_known_at_start']:.1%} | "
            f"{it['no_comm_known_at_start']:.1%} |",
            f"| CAVs that can still stop before the junction when they first know the HAZV | "
            f"{it['comm_can_stop']:.1%} | {it['no_comm_can_stop']:.1%} |",
            "| keep-lane episodes ending in a CAV-HAZV collision | "
            f"{it['comm_hazard_collision']:.1%} | "
            f"{it['no_comm_hazard_collision']:.1%} |",
            "",
            "| highway, at the hazard onset | value |",
            "| --- | ---: |",
            f"| smallest margin gap - needed distance, full brake after 0.1 s (one decision) | "
            f"{hw['margin_min_0.1']:.2f} m |",
            f"| episodes unavoidable with full brake after 0.1 s | {hw['unavoidable_0.1']:.1%} |",
            f"| episodes unavoidable with full brake after 0.5 s | {hw['unavoidable_0.5']:.1%} |",
            f"| episodes unavoidable with full brake after 1.0 s | {hw['unavoidable_1.0']:.1%} |",
            f"| episodes unavoidable with the BRAKE action (brake 0.5) after 0.1 s | "
            f"{hw['unavoidable_brake_action']:.1%} |",
            f"| CAVs behind CAV 0 in the HAZV's lane that know the HAZV, with V2X | "
            f"{hw['comm_rear_known']:.1%} |",
            f"| the same without V2X | {hw['no_comm_rear_known']:.1%} |",
            f"| (such CAVs counted over all episodes) | {hw['rear_in_lane']:.0f} |",
        ]
    )
    print(body)
    if not args.no_write:
        write_section("scenario_hazards", body, DOC)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Simultaneous decisions of the CAVs: the rows one CAV drops are kept by the other.

With cav_protocol="responsibility" a CAV drops its rear row of a linked CAV behind it (and its
row of a linked crossing CAV that yields to it), because that CAV's own shield checks the pair
as its front row, with the ego at its emergency stop, whatever action it takes. The property:
every dropped row is kept from the other side, in every action group of the other CAV.
"""

from __future__ import annotations

import pytest
import torch
from conftest import safe_random_actions

import safecav
import safecav.safety.relevant as relevant
from safecav.safety import Shield, ShieldConfig
from safecav.sim.features import VEH

SCENARIOS = ["intersection", "highway", "highway-hard"]


def _snapshots(
    name: str, steps: int = 120, b: int = 24, seed: int = 11, every: int = 6, comm: bool = True
):
    """Observations of real states under the shielded random policy."""
    env = safecav.make(name, num_envs=b, seed=seed, comm=comm, shield="mask")
    obs, info = env.reset()
    gen = torch.Generator().manual_seed(seed)
    snaps = []
    for t in range(steps):
        act = safe_random_actions(info, env, gen)
        obs, _, _, _, _, info = env.step(act)
        if t % every == 0:
            snaps.append(obs)
    return env, snaps


def _valid(rows, a: int) -> torch.Tensor:
    j = rows.pen.shape[-1]
    return rows.valid.expand(3, rows.pen.shape[1], a, j)


def unkept_drops(env, obs) -> tuple[int, int]:
    """(dropped rows that the other CAV does not keep in all its groups, dropped rows)."""
    a = env.num_agents
    # The protocol alone: unconnected vehicles behind keep their rows in both shields.
    resp = Shield.of_env(env, ShieldConfig(rear_vehicles="worst-case")).qp_data(obs)
    worst = Shield.of_env(env, ShieldConfig(cav_protocol="worst-case", rear_vehicles="worst-case"))
    worst = worst.qp_data(obs)
    front = _valid(resp["front"], a)  # [G, B, A, J]
    dropped = _valid(worst["rear"], a) & ~_valid(resp["rear"], a)
    # Crossing rows may switch block between the two shields only through the role split, which
    # does not depend on the protocol: what left the rear block was dropped.
    blocks = [0] + ([env.shield.same_road_columns] if env.road.has_junction else [])
    bad = total = 0
    for off in blocks:
        d = dropped[..., off : off + a]  # rows of the other agents, [G, B, A, A]
        # The other agent's front row of the ego, in every one of its groups: [B, A(other), A(ego)].
        kept = front[..., off : off + a].all(0)
        kept_for_pair = kept.transpose(1, 2)  # [B, A(ego), A(other)]
        total += int(d.sum())
        bad += int((d & ~kept_for_pair.unsqueeze(0)).sum())
    return bad, total


@pytest.mark.parametrize("comm", [True, False], ids=["comm", "no-comm"])
@pytest.mark.parametrize("name", SCENARIOS)
def test_every_dropped_row_is_kept_by_the_other_cav(name, comm):
    # Without communication the CAV behind is known as one by sight and keeps the pair's
    # barrier by its own sensors (symmetric detection).
    env, snaps = _snapshots(name, comm=comm)
    bad = total = 0
    for obs in snaps:
        b_, t_ = unkept_drops(env, obs)
        bad, total = bad + b_, total + t_
    assert total > 20, total  # the handover happens in these rollouts
    assert bad == 0, (bad, total)


def test_a_broken_handover_is_caught(monkeypatch):
    # A shield that drops the rear row of every linked CAV, whether or not that CAV sees the
    # ego in its lanes, leaves pairs that nobody checks.
    env, snaps = _snapshots("highway")
    monkeypatch.setattr(relevant, "follower_keeps", relevant.linked)
    bad = sum(unkept_drops(env, obs)[0] for obs in snaps)
    assert bad > 0


def test_a_broken_handover_without_communication_is_caught(monkeypatch):
    # Without communication: dropping the row of every CAV the ego knows, seen in its lanes
    # or not, leaves pairs that nobody checks.
    env, snaps = _snapshots("highway", comm=False)
    monkeypatch.setattr(
        relevant,
        "follower_keeps",
        lambda obs, st: obs["known"] & (obs["vehicles"][..., VEH["connected"]] > 0.5),
    )
    bad = sum(unkept_drops(env, obs)[0] for obs in snaps)
    assert bad > 0

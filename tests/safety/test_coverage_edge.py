"""The chain of covered stretches (`relevant.chain_end`) against a plain loop over intervals,
and `coverage_edge` against the sorted chain it replaced, on the states of a shielded drive."""

from __future__ import annotations

import pytest
import torch

import safecav
from safecav.policies.reference import random_policy
from safecav.safety import relevant
from safecav.safety.relevant import chain_end


def _loop_chain(start: list[float], end: list[float], on: list[bool]) -> float:
    """Plain reference: grow the chain from stretch 0 while some stretch starts inside it."""
    if not on[0]:
        return float("inf")
    edge = end[0]
    grown = True
    while grown:
        grown = False
        for s, e, o in zip(start, end, on, strict=True):
            if o and s <= edge and e > edge:
                edge, grown = e, True
    return edge


def test_chain_end_against_a_loop():
    gen = torch.Generator().manual_seed(2)
    c, n = 8, 4000
    # Starts on a 1 m grid so that touching and tied stretches are common.
    start = torch.randint(0, 60, (c, n), generator=gen).to(torch.float32)
    end = start + torch.randint(1, 15, (c, n), generator=gen).to(torch.float32)
    on = torch.rand(c, n, generator=gen) < 0.8
    got = chain_end(start, end, on)
    want = torch.tensor(
        [_loop_chain(start[:, i].tolist(), end[:, i].tolist(), on[:, i].tolist()) for i in range(n)]
    )
    assert torch.equal(got, want)
    # The cases decide something: chains that grew, touched, and stretch 0 switched off.
    assert (got > end[0]).any() and (want == float("inf")).any()
    touching = (start[1:] == end[:1]) & on[1:] & on[:1]
    assert touching.any()


def _sorted_chain_edge(start, end, on, s_e):
    """The sorted chain `coverage_edge` computed before chain_end, [B, A, L], from its
    stretches [C, B, A, L]: sorted by their start (sensors last, as it laid them out), a
    running maximum of their ends, the first break at or after the ego's own stretch."""
    start, end, on = (x.movedim(0, -1) for x in (start, end, on))
    start = torch.where(on, start, torch.inf)
    end = torch.where(on, end, -torch.inf)
    start, order = start.sort(-1)
    end = end.gather(-1, order).cummax(-1).values
    nxt = torch.cat([start[..., 1:], torch.full_like(start[..., :1], torch.inf)], -1)
    brk = nxt > end
    after = (order == 0).to(torch.int8).cummax(-1).values.bool()
    first = (brk & after).to(torch.int8).argmax(-1, keepdim=True)
    edge = end.gather(-1, first).squeeze(-1)
    return torch.where(on[..., 0], edge, s_e.unsqueeze(-1))


@pytest.mark.parametrize(
    ("scenario", "kwargs"),
    [
        ("highway-hard", {}),
        ("highway", {"comm": False}),
        ("intersection", {}),
        ("highway-hard", {"v2x_loss": 0.3, "v2x_latency": 0.3}),
    ],
)
def test_coverage_edge_equals_the_sorted_chain(scenario, kwargs, monkeypatch):
    env = safecav.make(scenario, num_envs=64, seed=5, shield="mask", **kwargs)
    driver = random_policy(env, 5)
    obs, info = env.reset()
    st = env.shield._setting()
    lanes = torch.arange(env.shield.road.max_lanes)
    stretches = {}  # the last call's (start, end, on), [C, B, A, L]

    def recording(start, end, on):
        stretches.update(start=start, end=end, on=on)
        return chain_end(start, end, on)

    monkeypatch.setattr(relevant, "chain_end", recording)
    grown = 0
    for _ in range(30):
        obs, _, _, _, _, info = env.step(driver(obs, info))
        got = relevant.coverage_edge(obs, st, lanes)
        start, end, on = stretches["start"], stretches["end"], stretches["on"]
        want = _sorted_chain_edge(start, end, on, relevant.ego(obs, "s"))
        assert torch.equal(got, want)
        grown += int((got > torch.where(on[0], end[0], torch.inf)).sum())
    # Some chains reach beyond the ego's own stretch (linked CAVs extend what it knows), except
    # without communication, where the ego's stretch is all there is.
    assert (grown > 0) == env.comm

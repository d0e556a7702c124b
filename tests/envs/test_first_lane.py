"""`first_lane`: a smaller env replays the seeded episodes of any lane of a larger batch (the
SUMO backend plays lane b of `--num-envs` lanes at B = 1)."""

import pytest
import torch

import safecav


@pytest.mark.parametrize("name", ["highway", "intersection"])
def test_first_lane_replays_the_lanes_of_a_larger_batch(name):
    big = safecav.make(name, num_envs=4, seed=1_000_000)
    small = safecav.make(name, num_envs=2, seed=1_000_000, first_lane=2)
    big.reset()
    small.reset()
    start = small.state.pos.clone()
    actions = torch.zeros(4, big.num_agents, dtype=torch.long)
    for _ in range(5):
        assert torch.equal(big.state.pos[2:], small.state.pos)
        assert torch.equal(big.state.hazard_onset[2:], small.state.hazard_onset)
        big.step(actions)
        small.step(actions[2:])
    other = safecav.make(name, num_envs=2, seed=1_000_000)
    other.reset()
    assert not torch.equal(other.state.pos, start)  # lanes 0-1 are other episodes


def test_first_lane_must_be_a_non_negative_integer():
    with pytest.raises(ValueError, match="first_lane must be a non-negative integer"):
        safecav.make("highway", first_lane=-1)

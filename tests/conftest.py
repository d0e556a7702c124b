import torch

import safecav


def random_actions(info, gen):
    """Uniform among available actions, [B, A]."""
    avail = info["available_actions"].float()
    b, a, k = avail.shape
    return torch.multinomial(avail.view(-1, k), 1, generator=gen).view(b, a)


def make(name, **kw):
    return safecav.make(name, **kw)


# The suite runs on 2 shared cores: small tensor ops are fastest (and least disturbed by
# other processes) on one intra-op thread.
torch.set_num_threads(1)

import torch

import safecav


def random_actions(info, gen):
    """Uniform among available actions, [B, A]."""
    avail = info["available_actions"].float()
    b, a, k = avail.shape
    return torch.multinomial(avail.view(-1, k), 1, generator=gen).view(b, a)


def make(name, **kw):
    return safecav.make(name, **kw)

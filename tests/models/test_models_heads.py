"""masked_distribution: no mass outside the safe set, epsilon mixing, no NaN anywhere."""

import pytest
import torch

from safecav.models import masked_distribution


def cases(seed=0, rows=400, k=7):
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(rows, k, generator=gen) * torch.tensor([1.0, 30.0, 1e4]).repeat(rows)[
        :rows
    ].unsqueeze(-1)
    safe = torch.rand(rows, k, generator=gen) < 0.5
    safe[:10] = False  # rows with no safe action
    safe[10:20] = True
    safe[20:30] = False
    safe[20:30, 3] = True  # exactly one safe action
    return logits.requires_grad_(True), safe


@pytest.mark.parametrize("eps", [0.0, 0.1, 1.0])
def test_no_mass_outside_the_safe_set_and_no_nan(eps):
    logits, safe = cases()
    dist = masked_distribution(logits, safe, eps)
    p = dist.probs
    has = safe.any(-1)
    assert torch.isfinite(p).all() and torch.allclose(p.sum(-1), torch.ones(len(p)))
    assert (p[has][~safe[has]] == 0).all()
    assert torch.allclose(p[~has], torch.full_like(p[~has], 1 / safe.shape[-1]))
    assert torch.allclose(p[20:30, 3], torch.ones(10))
    a = dist.sample((20,))
    assert safe[has].gather(1, a[:, has].T).all()
    logp = dist.log_prob(a)
    assert torch.isfinite(logp).all()
    (logp.sum() + dist.entropy().sum()).backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[~has] == 0).all()  # no-safe rows carry no gradient
    if eps < 1.0:
        assert (logits.grad[has & (logits.abs().amax(-1) < 10)] != 0).any()


def test_epsilon_mixing_values():
    torch.manual_seed(0)
    logits = torch.randn(50, 7)
    safe = torch.rand(50, 7) < 0.6
    safe[:, 0] = True
    pi = torch.softmax(logits.masked_fill(~safe, -torch.inf), -1)
    uniform = safe.float() / safe.sum(-1, keepdim=True)
    for eps in (0.0, 0.25, 1.0):
        p = masked_distribution(logits, safe, eps).probs
        assert torch.allclose(p, (1 - eps) * pi + eps * uniform, atol=1e-6)
    eps = torch.linspace(0, 1, 50)  # per-row epsilon
    p = masked_distribution(logits, safe, eps).probs
    assert torch.allclose(p, (1 - eps[:, None]) * pi + eps[:, None] * uniform, atol=1e-6)


def test_batched_shapes_and_bad_input():
    logits = torch.randn(4, 3, 7)
    safe = torch.ones(4, 3, 7, dtype=torch.bool)
    d = masked_distribution(logits, safe, 0.05)
    assert d.sample().shape == (4, 3) and d.probs.shape == (4, 3, 7)
    with pytest.raises(ValueError, match="epsilon"):
        masked_distribution(logits, safe, 1.5)
    with pytest.raises(ValueError, match="safe_mask"):
        masked_distribution(logits, safe[..., :6], 0.1)

"""Counter-based random numbers for reproducible batched episodes.

A global `torch.Generator` would make an episode depend on how many other episodes were reset
before it and on the batch size. Instead every random number is a hash of integer keys
(seed, episode lane, episode index, step, vehicle, stream), so episode `e` of lane `b` is the
same film whatever else the batch is doing. torch has no counter-based generator for integer
key tensors, so the hash is written here: a few rounds of multiply-xorshift on 32-bit values
kept in int64 (all products stay below 2**63, so nothing overflows).
"""

from __future__ import annotations

import torch

_MASK32 = 0xFFFFFFFF
_M1 = 0x7FEB352D
_M2 = 0x5A6CA68B
_GOLDEN = 0x1E3779B9


def _mix(x: torch.Tensor) -> torch.Tensor:
    x = x & _MASK32
    x = x ^ (x >> 16)
    x = (x * _M1) & _MASK32
    x = x ^ (x >> 15)
    x = (x * _M2) & _MASK32
    x = x ^ (x >> 16)
    return x


def hash_keys(*keys: torch.Tensor | int) -> torch.Tensor:
    """Hash broadcastable integer keys into uniform 32-bit integers (int64 tensor)."""
    h: torch.Tensor | None = None
    device = next((k.device for k in keys if isinstance(k, torch.Tensor)), None)
    for k in keys:
        kt = k if isinstance(k, torch.Tensor) else torch.tensor(k, dtype=torch.int64, device=device)
        kt = kt.to(torch.int64) & _MASK32
        h = _mix(kt + _GOLDEN) if h is None else _mix(h ^ _mix(kt + _GOLDEN))
    assert h is not None, "hash_keys needs at least one key"
    return h


def uniform(*keys: torch.Tensor | int) -> torch.Tensor:
    """Uniform floats in [0, 1) from integer keys; shape is the broadcast of the keys.

    The result lies on the device of the first tensor key.
    """
    h = hash_keys(*keys)
    # 24 random bits: exactly representable in float32, so the value stays below 1.
    return (h >> 8).to(torch.float32) * (1.0 / (1 << 24))


def uniform_range(
    low: float | torch.Tensor, high: float | torch.Tensor, *keys: torch.Tensor | int
) -> torch.Tensor:
    """Uniform floats in [low, high) from integer keys."""
    u = uniform(*keys)
    return low + (high - low) * u

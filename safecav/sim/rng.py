"""Counter-based random numbers for reproducible batched episodes.

A global `torch.Generator` would make an episode depend on how many other episodes were reset
before it and on the batch size. Instead every random number is a hash of integer keys
(seed, episode lane, episode index, step, vehicle, stream), so episode `e` of lane `b` is the
same film whatever else the batch is doing. torch has no counter-based generator for integer
key tensors, so the hash is written here: a few rounds of multiply-xorshift on 32-bit values
kept in int64 (all products stay below 2**63, so nothing overflows).

Cost: the simulator is dispatch-bound, so the hash is arranged to take few tensor ops: keys that
are Python ints (the seed, stream numbers) are mixed in Python, and `hash_streams` hashes many
streams of one prefix in one broadcast instead of one call per stream.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

_MASK32 = 0xFFFFFFFF
_M1 = 0x7FEB352D
_M2 = 0x5A6CA68B
_GOLDEN = 0x1E3779B9
_UNIT = 1.0 / (1 << 24)
"""Scale of 24 random bits onto [0, 1) [-]."""


def _mix(x: torch.Tensor) -> torch.Tensor:
    x = x & _MASK32
    x = x ^ (x >> 16)
    x = (x * _M1) & _MASK32
    x = x ^ (x >> 15)
    x = (x * _M2) & _MASK32
    x = x ^ (x >> 16)
    return x


def mix_int(x: int) -> int:
    """`_mix` of one Python integer, in Python (the same value as the tensor version)."""
    x &= _MASK32
    x ^= x >> 16
    x = (x * _M1) & _MASK32
    x ^= x >> 15
    x = (x * _M2) & _MASK32
    x ^= x >> 16
    return x


def mix_key(k: torch.Tensor | int) -> torch.Tensor | int:
    """The mixed form of one key, `_mix((k & mask) + golden)`; Python ints stay Python ints."""
    if isinstance(k, torch.Tensor):
        kt = k if k.dtype == torch.int64 else k.to(torch.int64)
        return _mix((kt & _MASK32) + _GOLDEN)
    return mix_int((int(k) & _MASK32) + _GOLDEN)


def combine(h: torch.Tensor | int, mixed_key: torch.Tensor | int) -> torch.Tensor | int:
    """The running hash `h` extended by an already mixed key (see `mix_key`)."""
    if isinstance(h, int) and isinstance(mixed_key, int):
        return mix_int(h ^ mixed_key)
    return _mix(h ^ mixed_key)


def hash_keys(*keys: torch.Tensor | int) -> torch.Tensor:
    """Hash broadcastable integer keys into uniform 32-bit integers (int64 tensor)."""
    assert keys, "hash_keys needs at least one key"
    device = next((k.device for k in keys if isinstance(k, torch.Tensor)), None)
    h: torch.Tensor | int | None = None
    for k in keys:
        mk = mix_key(k)
        h = mk if h is None else combine(h, mk)
    if isinstance(h, int):
        return torch.tensor(h, dtype=torch.int64, device=device)
    assert h is not None
    return h


def to_unit(h: torch.Tensor) -> torch.Tensor:
    """Uniform floats in [0, 1) from hashed 32-bit integers.

    24 random bits: exactly representable in float32, so the value stays below 1 (the int-to-
    float conversion and the power-of-two scale are both exact).
    """
    return (h >> 8) * _UNIT


def uniform(*keys: torch.Tensor | int) -> torch.Tensor:
    """Uniform floats in [0, 1) from integer keys; shape is the broadcast of the keys.

    The result lies on the device of the first tensor key.
    """
    return to_unit(hash_keys(*keys))


_STREAM_CACHE: dict[tuple[tuple[int, ...], torch.device], torch.Tensor] = {}


def mixed_streams(streams: Sequence[int], device: torch.device) -> torch.Tensor:
    """Mixed stream keys [S] int64 on `device` (cached: they are constants)."""
    if torch.compiler.is_compiling():
        # A constant of the graph. Reading the cache while tracing guards on its contents,
        # and the first trace's own insertion then failed that guard: one recompilation of
        # every graph that draws from a new stream.
        return torch.tensor([mix_key(int(s)) for s in streams], dtype=torch.int64, device=device)
    key = (tuple(int(s) for s in streams), torch.device(device))
    cached = _STREAM_CACHE.get(key)
    if cached is None:
        values = [mix_key(s) for s in key[0]]
        cached = torch.tensor(values, dtype=torch.int64, device=device)
        _STREAM_CACHE[key] = cached
    return cached


def hash_streams(
    prefix: torch.Tensor, streams: Sequence[int], extra: torch.Tensor | None = None
) -> torch.Tensor:
    """`hash_keys(prefix, s)` for every stream s at once, [..., S]; with `extra` [M] keys,
    `hash_keys(prefix, s, extra)` as [..., S, M]. Same values as the one-stream calls."""
    h = mix_key(prefix)
    assert isinstance(h, torch.Tensor)
    h = _mix(h.unsqueeze(-1) ^ mixed_streams(streams, prefix.device))
    if extra is not None:
        h = _mix(h.unsqueeze(-1) ^ mix_key(extra))
    return h

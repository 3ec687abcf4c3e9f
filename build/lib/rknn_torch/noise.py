"""Counter-based Gaussian noise: environment i's stream does not depend on the batch size.

A per-environment ``torch.Generator`` would need a Python loop over B environments every step.
Instead every draw is a pure function of ``(seed, environment id, step, channel)``: a
SplitMix64 hash of that counter gives two uniforms and Box–Muller turns them into a standard
normal. Vectorised over any batch, identical for environment i whatever B is, and a resumed run
needs no RNG state — only the step counter.
"""

from __future__ import annotations

import math

import torch

_M1 = -4658895280553007687  # 0xBF58476D1CE4E5B9 as int64
_M2 = -7723592293110705685  # 0x94D049BB133111EB as int64
_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as int64


def _lshr(x: torch.Tensor, s: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's >> is arithmetic)."""
    return (x >> s) & ((1 << (64 - s)) - 1)


def splitmix64(x: torch.Tensor) -> torch.Tensor:
    """The SplitMix64 finaliser on int64 tensors (wrapping arithmetic)."""
    x = x + _GOLDEN
    x = (x ^ _lshr(x, 30)) * _M1
    x = (x ^ _lshr(x, 27)) * _M2
    return x ^ _lshr(x, 31)


def _uniform(h: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Top 53 bits of a hash → a uniform in (0, 1)."""
    return (_lshr(h, 11).to(torch.float64) + 0.5) * (1.0 / 9007199254740992.0)


def counter_normal(
    seed: int, env_ids: torch.Tensor, step: int, dim: int, stream: int = 0, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Standard normals ``(B, dim)`` for environments ``env_ids (B,)`` at ``step``.

    ``stream`` separates independent uses (measurement noise, initial-state draws, …).
    """
    ids = env_ids.to(torch.int64)
    chan = torch.arange(dim, device=ids.device, dtype=torch.int64)
    key = splitmix64(torch.full_like(ids, int(seed)) * 1_000_003 + int(stream))
    key = splitmix64(key + ids * 2_654_435_761)
    key = splitmix64(key.unsqueeze(1) + int(step) * 40_503 + chan.unsqueeze(0) * 97)
    u1 = _uniform(key, dtype)
    u2 = _uniform(splitmix64(key), dtype)
    z = torch.sqrt(-2.0 * torch.log(u1)) * torch.cos(2.0 * math.pi * u2)
    return z.to(dtype)

"""Weighted dataset choice per sample: a pure function of (weights, seed, rank, global sample counter).

Sample ``n`` (counted from 0 over everything a rank ever yields, ``n = batch * batch_size + slot``)
draws from dataset ``d`` where ``u_n`` falls in ``[C_{d-1}, C_d)``, ``C`` the cumulative normalised
weights and

    u_n = frac(c_rank + n * g),   g = (sqrt(5) - 1) / 2   (the golden-ratio sequence)

computed exactly in 64-bit integer arithmetic (``u = x / 2**64``). ``c_rank`` is a seeded offset per
rank, so ranks draw different sequences. The golden-ratio sequence has the lowest discrepancy of
its kind: over any ``m`` consecutive samples every dataset's count is within ``O(log m)`` of
``share * m``, so even one batch holds the datasets in their shares (far tighter than i.i.d. draws,
whose error is ``sqrt(m)``). Because it depends on nothing but ``n``, a loader restarted at batch
``k`` makes the same choices as one that never stopped, whatever its worker count.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# round(2**64 * (sqrt(5) - 1) / 2), odd: the golden-ratio increment on the 64-bit circle.
_GOLDEN_U64 = np.uint64(0x9E3779B97F4A7C15)
_TWO64 = float(2**64)


def normalised_weights(weights: Sequence[float]) -> np.ndarray:
    """Weights as float64 shares summing to 1; ValueError unless all are positive and finite."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.size == 0:
        raise ValueError(f"mixing weights: expected a non-empty list, got {list(weights)!r}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"mixing weights: expected positive finite numbers, got {list(weights)!r}")
    return w / w.sum()


def rank_offset(seed: int, rank: int) -> np.uint64:
    """The seeded starting point ``c_rank`` (as a 64-bit integer) of rank ``rank``'s sequence."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x6D6978, int(rank)]).generate_state(2, dtype=np.uint32)
    return np.uint64((int(state[0]) << 32) | int(state[1]))


def mix_choices(weights: Sequence[float], *, seed: int, rank: int, start: int, count: int) -> np.ndarray:
    """Dataset index (int64) of samples ``start .. start + count - 1`` of rank ``rank``."""
    if start < 0 or count < 0:
        raise ValueError(f"mix_choices: start and count must be >= 0, got start={start} count={count}")
    shares = normalised_weights(weights)
    # Boundaries on the 64-bit circle; the last is pinned so that every u < 2**64 finds a dataset.
    bounds = np.cumsum(shares) * _TWO64
    bounds[-1] = np.inf
    n = np.arange(start, start + count, dtype=np.uint64)
    with np.errstate(over="ignore"):
        x = rank_offset(seed, rank) + n * _GOLDEN_U64  # wraps mod 2**64: exactly frac(c + n g)
    return np.searchsorted(bounds, x.astype(np.float64), side="right").astype(np.int64)


def batch_choices(weights: Sequence[float], *, seed: int, rank: int, batch: int, batch_size: int) -> np.ndarray:
    """Dataset index of every slot of rank ``rank``'s batch number ``batch``."""
    return mix_choices(weights, seed=seed, rank=rank, start=batch * batch_size, count=batch_size)

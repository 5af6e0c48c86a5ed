"""Normalisation of actions and proprio from dataset statistics, and its inverse.

On dims where ``mask`` is True and ``q01 < q99``::

    y = clip(2 * (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)

(OpenVLA's and Octo's bounds-q99 rule). Dims with ``q01 == q99`` (constant in the data) map to 0;
dims where ``mask`` is False (grippers, kept absolute 0/1) pass through untouched, constant or not.
OpenVLA instead zeroes a dim only where ``min == max`` (masked or not), so a dim constant on all but
under 1% of its values goes to -1/+1 there and to 0 here (docs/formats.md).

``unnormalize`` inverts this exactly (up to float rounding) for values inside ``[q01, q99]``.
Values outside were clipped to -1 or 1 and come back as ``q01`` or ``q99 + 1e-8``: what was
clipped cannot be recovered. Inputs to ``unnormalize`` are clipped to ``[-1, 1]`` first, so a
model's output can never leave the range seen in the data; a constant dim comes back as ``q01``.

Arrays are ``[..., D]``; the statistics are ``[D]``. Arithmetic is float64; the result has the
input's float dtype (float32 stays float32).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

EPS = 1e-8
"""Added to the denominator, as the anchors do, so a near-constant dim does not blow up."""


def _prepare(
    x: np.ndarray,
    q01: Sequence[float] | np.ndarray,
    q99: Sequence[float] | np.ndarray,
    mask: Sequence[bool] | np.ndarray,
    what: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.dtype]:
    x = np.asarray(x)
    lo = np.asarray(q01, dtype=np.float64)
    hi = np.asarray(q99, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    d = x.shape[-1] if x.ndim else 0
    if lo.shape != (d,) or hi.shape != (d,) or m.shape != (d,):
        raise ValueError(
            f"{what}: q01, q99 and mask must have shape [{d}] to match x [..., {d}]; "
            f"got {list(lo.shape)}, {list(hi.shape)}, {list(m.shape)}"
        )
    if (hi < lo).any():
        bad = int(np.flatnonzero(hi < lo)[0])
        raise ValueError(f"{what}: q99 < q01 at dim {bad} ({hi[bad]} < {lo[bad]})")
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.dtype(np.float64)
    scaled = m & (hi > lo)
    constant = m & (hi == lo)
    return x.astype(np.float64), lo, hi, scaled, constant, dtype


def normalize(
    x: np.ndarray,
    q01: Sequence[float] | np.ndarray,
    q99: Sequence[float] | np.ndarray,
    mask: Sequence[bool] | np.ndarray,
) -> np.ndarray:
    """Map raw values ``x [..., D]`` into [-1, 1] on masked dims (module docstring)."""
    xf, lo, hi, scaled, constant, dtype = _prepare(x, q01, q99, mask, "normalize")
    y = np.clip(2.0 * (xf - lo) / (hi - lo + EPS) - 1.0, -1.0, 1.0)
    out = np.where(scaled, y, xf)
    out = np.where(constant, 0.0, out)
    return out.astype(dtype)


def unnormalize(
    y: np.ndarray,
    q01: Sequence[float] | np.ndarray,
    q99: Sequence[float] | np.ndarray,
    mask: Sequence[bool] | np.ndarray,
) -> np.ndarray:
    """Inverse of :func:`normalize` for values that were inside ``[q01, q99]``."""
    yf, lo, hi, scaled, constant, dtype = _prepare(y, q01, q99, mask, "unnormalize")
    x = (np.clip(yf, -1.0, 1.0) + 1.0) / 2.0 * (hi - lo + EPS) + lo
    out = np.where(scaled, x, yf)
    out = np.where(constant, lo, out)
    return out.astype(dtype)

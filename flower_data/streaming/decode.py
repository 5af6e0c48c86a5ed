"""A raw sample's way into a batch row, up to the pixels: parse, check values, decode JPEG (no I/O, no randomness).

A sample that cannot be used raises :class:`SampleError` with the :class:`SkipReason` it is counted
under: ``bad_jpeg``, ``bad_npy``, ``bad_json``, ``bad_sample`` (any other format fault, from
:func:`flower_data.shards.decode_sample`, the format's one decoder), ``wrong_shape`` (image size,
action or proprio dims that disagree with the soup index) or ``bad_values`` (:func:`check_values`
and :func:`bad_rows`: values outside the sample contract).
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image

from flower_data.images import jpeg_rgb_into, jpeg_rgbx, rgbx_image
from flower_data.shards import ShardFormatError, ShardSample, decode_sample
from flower_data.skip_reasons import SkipReason


class SampleError(Exception):
    """A sample that cannot be used; ``reason`` is the stats counter it goes to."""

    def __init__(self, reason: SkipReason, message: str):
        super().__init__(message)
        self.reason = reason


def _format_reason(e: ShardFormatError) -> SkipReason:
    member = e.member or ""
    if member.endswith(".jpg"):
        return SkipReason.BAD_JPEG
    if member.endswith(".npy"):
        return SkipReason.BAD_NPY
    if member.endswith(".json"):
        return SkipReason.BAD_JSON
    return SkipReason.BAD_SAMPLE


def parse_sample(raw: Mapping[str, Any]) -> ShardSample:
    """A shard sample from its raw members (:func:`flower_data.shards.decode_sample`); its
    :class:`~flower_data.shards.ShardFormatError`, which names the member, becomes a :class:`SampleError`."""
    try:
        return decode_sample(raw)
    except ShardFormatError as e:
        raise SampleError(_format_reason(e), str(e)) from e


# --- the value contract ---------------------------------------------------------------------------

VALUE_TOLERANCE = 1e-5
"""Slack on the [-1, 1] bound of normalised dims (normalisation clips to exactly +-1 in float64)."""
_F32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class ValueBounds:
    """Per-dim bounds on ``abs(value)`` of one dataset's arrays: ``1 + VALUE_TOLERANCE`` on the
    normalised dims, the largest float32 elsewhere (so only finiteness is required there)."""

    actions: np.ndarray
    """float32 [D]."""
    proprio: np.ndarray | None
    """float32 [P], or None where the dataset has no proprio."""


def value_bounds(action_mask: Any, proprio_mask: Any | None) -> ValueBounds:
    """Bounds from the statistics' normalisation masks (True = normalised dim)."""

    def bound(mask: Any) -> np.ndarray:
        return np.where(np.asarray(mask, dtype=bool), 1.0 + VALUE_TOLERANCE, _F32_MAX).astype(np.float32)

    return ValueBounds(actions=bound(action_mask), proprio=None if proprio_mask is None else bound(proprio_mask))


def _out_of_bounds(a: np.ndarray, bound: np.ndarray) -> tuple[int, ...] | None:
    # One comparison covers NaN (never <=), inf (above the float32 maximum) and the [-1, 1] range.
    ok = np.abs(a) <= bound
    if ok.all():
        return None
    return tuple(int(i) for i in np.argwhere(~ok)[0])


def _value_fault(where: str, member: str, a: np.ndarray, at: tuple[int, ...], bound: np.ndarray) -> SampleError:
    rule = "normalised dims must be within [-1, 1]" if bound[at[-1]] < 2 else "values must be finite"
    return SampleError(SkipReason.BAD_VALUES, f"{where}: {member} holds {a[at]} at {list(at)}; {rule}")


def _flag_fault(where: str, flags: np.ndarray) -> SampleError:
    return SampleError(
        SkipReason.BAD_VALUES, f"{where}: actions_valid.npy holds byte {int(flags.max())}, not a boolean"
    )


def check_values(s: ShardSample, bounds: ValueBounds, *, where: str) -> None:
    """Raise ``SampleError(bad_values)`` unless the sample's values keep the contract: actions and
    proprio finite, normalised dims within [-1, 1] (``VALUE_TOLERANCE``), ``actions_valid`` bytes 0
    or 1. Arrays whose shape disagrees with the bounds are left to ``fill_row`` (wrong_shape)."""
    for member, a, bound in (
        ("actions.npy", s.actions, bounds.actions),
        ("proprio.npy", s.proprio, bounds.proprio),
    ):
        if a is None or bound is None or a.shape[-1:] != bound.shape:
            continue
        at = _out_of_bounds(a, bound)
        if at is not None:
            raise _value_fault(where, member, a, at, bound)
    flags = s.actions_valid.view(np.uint8)
    if flags.size and flags.max() > 1:
        raise _flag_fault(where, flags)


@dataclass(frozen=True)
class BoundTable:
    """:class:`ValueBounds` of every dataset of a soup, padded to the batch's widths, to check whole
    batches at once (a few numpy calls per batch instead of per sample). Padding columns get
    ``1 + VALUE_TOLERANCE`` (they hold zeros)."""

    actions: np.ndarray
    """float32 [datasets, Dmax]."""
    proprio: np.ndarray
    """float32 [datasets, Pmax]."""


def bound_table(bounds: list[ValueBounds], max_action_dim: int, max_proprio_dim: int) -> BoundTable:
    """The table for a batch whose action and proprio widths are ``max_action_dim`` / ``max_proprio_dim``."""
    pad = 1.0 + VALUE_TOLERANCE
    acts = np.full((len(bounds), max_action_dim), pad, dtype=np.float32)
    prop = np.full((len(bounds), max_proprio_dim), pad, dtype=np.float32)
    for i, b in enumerate(bounds):
        acts[i, : b.actions.size] = b.actions
        if b.proprio is not None:
            prop[i, : b.proprio.size] = b.proprio
    return BoundTable(actions=acts, proprio=prop)


def bad_rows(batch: Mapping[str, Any], table: BoundTable) -> list[int]:
    """Rows of a filled batch (``empty_batch`` arrays) whose values break the contract of
    :func:`check_values` (their dataset's bounds; actions_valid bytes 0 or 1)."""
    d = batch["dataset"]
    ok = (np.abs(batch["actions"]) <= table.actions[d][:, None, :]).all(axis=(1, 2))
    if table.proprio.shape[1]:
        ok &= (np.abs(batch["proprio"]) <= table.proprio[d]).all(axis=1)
    if batch["actions_valid"].size:
        ok &= batch["actions_valid"].view(np.uint8).max(axis=1) <= 1
    return [int(j) for j in np.flatnonzero(~ok)]


def row_fault(batch: Mapping[str, Any], j: int, table: BoundTable, *, where: str) -> SampleError:
    """The ``bad_values`` error for row ``j`` of a batch that :func:`bad_rows` named."""
    d = int(batch["dataset"][j])
    for member, row, bound in (
        ("actions.npy", batch["actions"][j], table.actions[d]),
        ("proprio.npy", batch["proprio"][j], table.proprio[d]),
    ):
        at = _out_of_bounds(row, bound)
        if at is not None:
            return _value_fault(where, member, row, at, bound)
    return _flag_fault(where, batch["actions_valid"][j].view(np.uint8))


# --- pixels ---------------------------------------------------------------------------------------


def decode_rgbx(data: bytes, size: tuple[int, int], *, where: str) -> np.ndarray:
    """uint8 RGBX pixels ``[h, w, 4]`` of a JPEG of exactly ``size`` (h, w); SampleError otherwise.

    simplejpeg decodes it where it can (:func:`flower_data.images.jpeg_rgbx`: Pillow's pixels,
    1.6-2x as fast), Pillow otherwise, and Pillow alone decides that a JPEG is damaged."""
    px = jpeg_rgbx(data)
    if px is None:
        try:
            img: Image.Image = Image.open(io.BytesIO(data))
            img.load()
            if img.mode != "RGB":
                img = img.convert("RGB")
        except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError... on damaged data
            raise SampleError(SkipReason.BAD_JPEG, f"{where}: JPEG does not decode ({e})") from e
        px = np.frombuffer(img.tobytes("raw", "RGBX"), dtype=np.uint8).reshape(img.height, img.width, 4)
    if px.shape[:2] != tuple(size):
        raise SampleError(
            SkipReason.WRONG_SHAPE,
            f"{where}: image is {px.shape[0]}x{px.shape[1]}, soup index says {size[0]}x{size[1]}",
        )
    return px


def decode_jpeg(data: bytes, size: tuple[int, int], *, where: str) -> Image.Image:
    """An RGB image of exactly ``size`` (h, w); SampleError otherwise (:func:`decode_rgbx`, as a
    Pillow image over the same pixels, for :func:`~flower_data.streaming.augment.augment`)."""
    return rgbx_image(decode_rgbx(data, size, where=where))


def decode_into(data: bytes, out: np.ndarray, *, where: str) -> None:
    """Decode a JPEG of exactly ``out``'s size into ``out`` (uint8 ``[h, w, 3]``, C-contiguous: a
    batch row's pixels, see ``batch.empty_batch``); SampleError otherwise, with ``out`` then possibly
    partly written. simplejpeg decodes straight into it where it can (Pillow's pixels), else
    :func:`decode_rgbx` (Pillow alone decides that a JPEG is damaged) and one copy."""
    if not jpeg_rgb_into(data, out):
        out[...] = decode_rgbx(data, out.shape[:2], where=where)[:, :, :3]

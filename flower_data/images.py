"""Image decode, resize and encode for shards: ``decode_resize`` and ``encode_jpeg``.

``decode_resize(frame, (h, w))`` takes encoded bytes (JPEG, PNG, anything Pillow reads) or a uint8
array ``[H, W, 3]`` (also ``[H, W]`` grey or ``[H, W, 4]`` RGBA) and returns uint8 ``[h, w, 3]``
RGB, resized with Lanczos (Pillow's ``LANCZOS`` filter, which widens its support when shrinking,
so it antialiases). Input that cannot be decoded raises :class:`ImageDecodeError`, a ValueError the
build turns into a skipped episode.

JPEG draft mode
---------------
Pillow can decode a JPEG at 1/2, 1/4 or 1/8 scale inside the IDCT (``Image.draft``), which is
several times faster for large frames, but that scaling is a box-like filter, not Lanczos.

Drafting all the way to the target size aliases visibly, so we draft only as far as keeps at
least twice the target size in both dimensions (``draft(None, (2w, 2h))``) and let Lanczos do the
last reduction of 2x or more: the result stays within a few levels of the full decode, about the
size of JPEG re-encoding noise itself. Frames smaller than 4x the target (all the paper's
datasets: 128-320 px) are not drafted at all and give exactly the full-decode result.
``draft=False`` turns it off.

``resize_encode(frame, (h, w), quality)`` is ``encode_jpeg(decode_resize(frame, (h, w)), quality)`` in
one step: it hands the resized Pillow image straight to the encoder instead of going through a
numpy array and back, and gives the same bytes (the build uses it; so does the throughput floor).

``encode_jpeg`` uses fixed settings (baseline, 4:2:0 chroma subsampling, no optimisation, no
EXIF/ICC), so the same pixels give the same bytes with the same Pillow/libjpeg build.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
from PIL import Image, UnidentifiedImageError

DEFAULT_QUALITY = 95


class ImageDecodeError(ValueError):
    """A frame that cannot be decoded (corrupt, truncated, unknown format, wrong array layout)."""


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    h, w = (int(v) for v in size)
    if h < 1 or w < 1:
        raise ValueError(f"image size must be (h, w) with positive ints, got {size}")
    return h, w


def _open(frame: bytes | bytearray | memoryview | np.ndarray, target_wh: tuple[int, int] | None) -> Image.Image:
    if isinstance(frame, np.ndarray):
        if frame.dtype != np.uint8:
            raise ImageDecodeError(f"expected a uint8 image array, got dtype {frame.dtype}")
        if frame.ndim == 3 and frame.shape[2] == 1:
            frame = frame[:, :, 0]
        if not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] in (3, 4))) or 0 in frame.shape:
            raise ImageDecodeError(
                f"expected an image array [H, W], [H, W, 3] or [H, W, 4], got shape {list(frame.shape)}"
            )
        return Image.fromarray(np.ascontiguousarray(frame))
    if not isinstance(frame, bytes | bytearray | memoryview):
        raise ImageDecodeError(f"expected encoded image bytes or a uint8 array, got {type(frame).__name__}")
    data = bytes(frame)
    if not data:
        raise ImageDecodeError("empty image bytes")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data))
            if target_wh is not None and im.format == "JPEG":
                im.draft(None, (2 * target_wh[0], 2 * target_wh[1]))
            im.load()  # decode now, so corrupt or truncated data fails here and not later
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombWarning) as e:
        raise ImageDecodeError(f"cannot decode image ({len(data)} bytes, starts {data[:4].hex()}): {e}") from e
    return im


def decode(frame: bytes | np.ndarray) -> np.ndarray:
    """uint8 ``[H, W, 3]`` RGB at the stored size."""
    return np.asarray(_open(frame, None).convert("RGB"))


def _resized(frame: bytes | np.ndarray, size: tuple[int, int], draft: bool) -> Image.Image:
    h, w = _check_size(size)
    im = _open(frame, (w, h) if draft else None)
    if im.mode != "RGB":  # convert() of an RGB image would only copy it
        im = im.convert("RGB")
    if im.size != (w, h):
        im = im.resize((w, h), Image.Resampling.LANCZOS)
    return im


def decode_resize(frame: bytes | np.ndarray, size: tuple[int, int], *, draft: bool = True) -> np.ndarray:
    """uint8 ``[h, w, 3]`` RGB of ``frame`` resized to ``size = (h, w)`` with Lanczos (module docstring)."""
    return np.asarray(_resized(frame, size, draft))


def _save_jpeg(im: Image.Image, quality: int) -> bytes:
    if not 1 <= quality <= 100:
        raise ValueError(f"encode_jpeg: quality must be in [1, 100], got {quality}")
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality, subsampling=2, optimize=False, progressive=False)
    return buf.getvalue()


def resize_encode(
    frame: bytes | np.ndarray, size: tuple[int, int], quality: int = DEFAULT_QUALITY, *, draft: bool = True
) -> bytes:
    """``encode_jpeg(decode_resize(frame, size, draft=draft), quality)`` without the numpy round trip (same bytes)."""
    return _save_jpeg(_resized(frame, size, draft), quality)


def encode_jpeg(img: np.ndarray, quality: int = DEFAULT_QUALITY) -> bytes:
    """Baseline JPEG of uint8 ``[h, w, 3]`` RGB with fixed settings (deterministic bytes)."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"encode_jpeg: expected uint8 [h, w, 3], got {img.dtype} {list(img.shape)}")
    return _save_jpeg(Image.fromarray(np.ascontiguousarray(img)), quality)

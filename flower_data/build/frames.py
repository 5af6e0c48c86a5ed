"""The write pass's frame handling: every frame decoded, checked and re-encoded once.

The statistics pass reads no pixels (``stats_pass``), so this is where a frame is looked at:
``encode_frames`` resizes and JPEG-encodes every frame of an episode (``images.resize_encode``) and
raises ``EpisodeError`` (``undecodable_image``, naming the field and the step) for the first frame
that does not decode or whose size is not the one the source declares (``declared_frame_sizes``:
RLDS features, zarr arrays). The build turns that into a skip of the whole episode.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from flower_data.episode import Episode, EpisodeError
from flower_data.images import ImageDecodeError, resize_encode
from flower_data.manifest import DatasetEntry
from flower_data.skip_reasons import SkipReason
from flower_data.sources import Source


def declared_frame_sizes(src: Source, entry: DatasetEntry) -> dict[str, tuple[int, int]]:
    """View -> (height, width) the source declares for its frames (RLDS features, zarr arrays); views
    whose source declares no size are left out (any size is then resized)."""
    specs = getattr(src, "step_specs", None) or {}
    out: dict[str, tuple[int, int]] = {}
    for view, key in entry.images.items():
        spec = specs.get(key)
        shape = tuple(getattr(spec, "shape", ()) or ())
        if getattr(spec, "kind", None) == "image" and len(shape) >= 2:
            out[view] = (int(shape[0]), int(shape[1]))
    return out


def _frame_size(frame: bytes | np.ndarray) -> tuple[int, int] | None:
    """(height, width) of a pixel array or of a JPEG from its SOF header (no decode); None if unknown."""
    if isinstance(frame, np.ndarray):
        return (int(frame.shape[0]), int(frame.shape[1])) if frame.ndim >= 2 else None
    return jpeg_size(frame)


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's first SOF marker, None if ``data`` is not a JPEG or has none.
    Reads only the marker segments before the first frame header (a few hundred bytes), a small
    fraction of what PIL's ``Image.open`` costs for the same answer."""
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if 0xD0 <= marker <= 0xD9 or marker == 0x01:  # markers without a length
            i += 2
            continue
        length = (data[i + 2] << 8) | data[i + 3]
        # SOF0..SOF15 except DHT (C4), JPG (C8), DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            return (data[i + 5] << 8) | data[i + 6], (data[i + 7] << 8) | data[i + 8]
        i += 2 + length
    return None


def encode_frames(
    ep: Episode, entry: DatasetEntry, declared: Mapping[str, tuple[int, int]], size: tuple[int, int], quality: int
) -> dict[str, list[bytes]]:
    """View -> the resized JPEG of every frame. A frame that does not decode or whose size is not the
    declared one raises ``EpisodeError`` (``undecodable_image``) naming the field and the step."""
    jpegs: dict[str, list[bytes]] = {}
    for view, frames in ep.images.items():
        key, want = entry.images.get(view, view), declared.get(view)
        out: list[bytes] = []
        for t, frame in enumerate(frames):
            if want is not None:
                got = _frame_size(frame)
                if got is not None and got != want:
                    raise EpisodeError(
                        ep.dataset,
                        ep.episode_id,
                        key,
                        SkipReason.UNDECODABLE_IMAGE,
                        f"step {t}: frame is {got[1]}x{got[0]} (WxH), the source declares {want[1]}x{want[0]}",
                    )
            try:
                out.append(resize_encode(frame, size, quality))
            except ImageDecodeError as e:
                raise EpisodeError(
                    ep.dataset, ep.episode_id, key, SkipReason.UNDECODABLE_IMAGE, f"step {t}: {e}"
                ) from None
        jpegs[view] = out
    return jpegs

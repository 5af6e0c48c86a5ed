"""Damage one packet of an mp4 in place, the way a bad sector or a cut transfer would: the packet's
payload after its first 4 bytes is overwritten with a fixed pattern, its size and place kept."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np


def damage_frame(path: Path, frame: int, fps: int = 30) -> None:
    """Overwrite the packet of frame number ``frame`` (presentation time ``frame / fps``) of ``path``."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        tb = float(s.time_base or 0)
        packets = [(round(float(p.pts or 0) * tb * fps), int(p.pos or 0), p.size) for p in c.demux(s) if p.size]
    _, pos, size = next(p for p in packets if p[0] == frame)
    data = bytearray(path.read_bytes())
    data[pos + 4 : pos + size] = bytes((np.arange(size - 4) * 37 % 251).astype(np.uint8))
    path.write_bytes(bytes(data))

"""Photo-like frames for the synthetic twins (``python -m flower_data.synth --images photo``).

The default twins' frames (:func:`flower_data.synth.values.frames`) are smooth gradients with one
flat square: they compress to a few KB and decode faster than camera frames, which flatters any
benchmark that decodes them. These frames look like a robot camera's instead: a wall and a wooden
table under a spot light (gradients, multi-octave texture, wood grain), a few shaded objects with
soft shadows, a gripper arm that moves with the step and carries a block after its grasp, and
per-frame sensor noise. At 256x256, JPEG quality 95 with 4:2:0 chroma (what TFDS and the build
write) a frame is about 20 KB, like a real 256x256 Open X-Embodiment frame, and it decodes in
about the time a photograph of that size does (benchmarks/jpeg_codecs.py measures both).

Which style a twin gets is chosen per :func:`flower_data.synth.generate` call: inside
:func:`photo_images` the shared frame generator returns these frames; outside it (the default)
it returns the gradients, bit for bit as before. Frames depend only on (seed, episode, view, step,
size), never on the other generators' random draws, so a photo twin's non-image values equal the
default twin's.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from contextvars import ContextVar

import numpy as np
from PIL import Image

#: Image styles of ``flower_data.synth``: the default gradients and these photo-like frames.
IMAGE_STYLES: tuple[str, ...] = ("gradient", "photo")

_ACTIVE: ContextVar[tuple[int, ...] | None] = ContextVar("flower_synth_photo", default=None)

SENSOR_NOISE = 1.7
"""Standard deviation of the per-frame sensor noise in 0-255 levels (luma; chroma gets half)."""


@contextlib.contextmanager
def photo_images(seed: Sequence[int]) -> Iterator[None]:
    """Within the block, :func:`flower_data.synth.values.frames` returns photo-like frames drawn
    from ``seed`` (non-negative ints, e.g. ``[seed, dataset number]``)."""
    token = _ACTIVE.set(tuple(int(s) for s in seed))
    try:
        yield
    finally:
        _ACTIVE.reset(token)


def active_seed() -> tuple[int, ...] | None:
    """The seed of the enclosing :func:`photo_images` block, or None outside one."""
    return _ACTIVE.get()


# --- texture helpers -------------------------------------------------------------------------------


def _smooth(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """float32 [h, w], unit-variance-ish noise smooth over ``min(h, w) / cells`` pixels (bicubic)."""
    g = rng.standard_normal((cells + 1, cells + 1)).astype(np.float32)
    return np.asarray(Image.fromarray(g).resize((w, h), Image.Resampling.BICUBIC), dtype=np.float32)


def _fractal(rng: np.random.Generator, h: int, w: int, octaves: Sequence[tuple[int, float]]) -> np.ndarray:
    out = np.zeros((h, w), np.float32)
    for cells, amp in octaves:
        out += amp * _smooth(rng, h, w, cells)
    return out


def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None],
        np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :],
    )


def _paint(img: np.ndarray, alpha: np.ndarray, colour: np.ndarray, y0: int, x0: int) -> None:
    """Blend ``colour`` ([hh, ww, 3] or [3]) into ``img[y0:, x0:]`` with coverage ``alpha`` [hh, ww]."""
    hh, ww = alpha.shape
    region = img[y0 : y0 + hh, x0 : x0 + ww]
    a = alpha[: region.shape[0], : region.shape[1], None]
    c = colour if colour.ndim == 1 else colour[: region.shape[0], : region.shape[1]]
    region += a * (c - region)


def _box(h: int, w: int, cy: float, cx: float, ry: float, rx: float) -> tuple[int, int, int, int]:
    y0, y1 = max(0, int(cy - ry) - 2), min(h, math.ceil(cy + ry) + 3)
    x0, x1 = max(0, int(cx - rx) - 2), min(w, math.ceil(cx + rx) + 3)
    return y0, y1, x0, x1


def _blob(
    img: np.ndarray, cy: float, cx: float, ry: float, rx: float, colour: np.ndarray, *, ellipse: bool, light: float
) -> None:
    """A shaded ellipse or box (anti-aliased edge, lit from the side ``light`` points to)."""
    h, w = img.shape[:2]
    y0, y1, x0, x1 = _box(h, w, cy, cx, ry, rx)
    if y1 <= y0 or x1 <= x0:
        return
    y = (np.arange(y0, y1, dtype=np.float32)[:, None] - cy) / ry
    x = (np.arange(x0, x1, dtype=np.float32)[None, :] - cx) / rx
    if ellipse:
        d = np.sqrt(x * x + y * y)
        alpha = np.clip((1.0 - d) * min(rx, ry) + 0.5, 0.0, 1.0)
        shade = 1.05 + 0.28 * (light * x - 0.6 * y) - 0.25 * d * d
    else:
        alpha = np.clip(np.minimum((1.0 - np.abs(x)) * rx, (1.0 - np.abs(y)) * ry) + 0.5, 0.0, 1.0)
        shade = 1.0 + 0.18 * (light * x - 0.5 * y) + 0.12 * (np.abs(y) < 0.15)
    _paint(img, alpha, colour[None, None, :] * shade[:, :, None], y0, x0)


def _shadow(img: np.ndarray, cy: float, cx: float, ry: float, rx: float, depth: float) -> None:
    h, w = img.shape[:2]
    y0, y1, x0, x1 = _box(h, w, cy, cx, 1.6 * ry, 1.6 * rx)
    if y1 <= y0 or x1 <= x0:
        return
    y = (np.arange(y0, y1, dtype=np.float32)[:, None] - cy) / ry
    x = (np.arange(x0, x1, dtype=np.float32)[None, :] - cx) / rx
    img[y0:y1, x0:x1] *= (1.0 - depth * np.exp(-1.5 * (x * x + y * y)))[:, :, None]


# --- the scene -------------------------------------------------------------------------------------


def _scene(rng: np.random.Generator, h: int, w: int) -> tuple[np.ndarray, float]:
    """The static part of one camera's view: float32 [h, w, 3] and the table's top row (pixels)."""
    yy, xx = _grid(h, w)
    horizon = h * float(rng.uniform(0.28, 0.5))
    tilt = h * float(rng.uniform(-0.06, 0.06))
    wall_col = rng.uniform(110, 200, 3).astype(np.float32)
    wall = wall_col * (0.8 + 0.3 * (1.0 - yy))[:, :, None] * np.ones((1, w, 1), np.float32)
    wall += 14.0 * _fractal(rng, h, w, ((3, 1.0), (8, 0.5), (24, 0.3)))[:, :, None]
    wood_col = np.array([150, 105, 70], np.float32) * rng.uniform(0.75, 1.2, 3).astype(np.float32)
    warp = _fractal(rng, h, w, ((3, 1.0), (6, 0.5)))
    grain = np.sin(2 * math.pi * (xx * float(rng.uniform(6, 14)) + 0.8 * warp + 0.3 * yy))
    fine = _fractal(rng, h, w, ((32, 1.0), (64, 0.8)))
    wood = wood_col * (1.0 + 0.13 * grain + 0.05 * fine)[:, :, None]
    top = horizon + tilt * (xx - 0.5) * 2.0
    table = np.clip(yy * h - top + 0.5, 0.0, 1.0)[:, :, None]
    img = wall + table * (wood - wall)
    edge = np.abs(yy * h - top) < 1.5  # the table's front edge catches the light
    img[edge] *= 1.25
    ly, lx = float(rng.uniform(0.1, 0.6)), float(rng.uniform(0.2, 0.8))
    light = 0.62 + 0.55 * np.exp(-((xx - lx) ** 2 + (yy - ly) ** 2) / (2 * 0.3**2))
    img *= light[:, :, None]
    for _ in range(int(rng.integers(3, 7))):  # objects on the table, shadow first
        ry, rx = h * float(rng.uniform(0.04, 0.12)), w * float(rng.uniform(0.04, 0.14))
        cy = float(rng.uniform(horizon + ry, h - 0.3 * ry))
        cx = float(rng.uniform(0.05, 0.95)) * w
        _shadow(img, cy + 0.5 * ry, cx + 0.3 * rx, ry, rx, 0.35)
        colour = rng.uniform(30, 235, 3).astype(np.float32)
        _blob(img, cy, cx, ry, rx, colour, ellipse=bool(rng.integers(0, 2)), light=float(rng.uniform(-1, 1)))
    for _ in range(int(rng.integers(2, 5))):  # things on the wall: shelves, a poster, a socket
        ry, rx = h * float(rng.uniform(0.01, 0.06)), w * float(rng.uniform(0.03, 0.2))
        cy, cx = float(rng.uniform(0.05, 0.9)) * horizon, float(rng.uniform(0.0, 1.0)) * w
        _blob(img, cy, cx, ry, rx, rng.uniform(40, 240, 3).astype(np.float32), ellipse=False, light=0.0)
    return img, horizon


def _gripper(img: np.ndarray, gy: float, gx: float, opening: float, scale: float, block: np.ndarray | None) -> None:
    """The arm from the top edge down to (gy, gx), two fingers, and the held block if any."""
    h, w = img.shape[:2]
    arm = np.array([70, 72, 78], np.float32)
    rx = 0.045 * w * scale
    _shadow(img, gy + 0.12 * h, gx + 0.06 * w, 0.05 * h * scale, 2.2 * rx, 0.3)
    _blob(img, gy / 2 - 2, gx, gy / 2 + 2, rx, arm, ellipse=False, light=0.8)
    _blob(img, gy, gx, 0.03 * h * scale, 2.0 * rx, arm * 1.3, ellipse=False, light=0.8)
    for side in (-1.0, 1.0):
        fx = gx + side * (0.6 + 1.2 * opening) * rx
        _blob(img, gy + 0.06 * h * scale, fx, 0.045 * h * scale, 0.25 * rx, arm * 0.8, ellipse=False, light=side)
    if block is not None:
        _blob(img, gy + 0.08 * h * scale, gx, 0.04 * h * scale, 0.8 * rx, block, ellipse=False, light=0.5)


def _noise(rng: np.random.Generator, h: int, w: int, pad: int) -> np.ndarray:
    """Sensor noise [h + pad, w + pad, 3]: luma noise in all channels plus weaker chroma noise,
    slightly correlated between neighbours (a demosaiced sensor's), float32 levels."""
    n = rng.standard_normal((h + pad + 1, w + pad + 1, 4), dtype=np.float32)
    n = 0.5 * (n[1:, 1:] + n[:-1, :-1])  # neighbour correlation; variance 1/2
    luma = SENSOR_NOISE * math.sqrt(2.0) * n[:, :, :1]
    chroma = 0.5 * SENSOR_NOISE * math.sqrt(2.0) * n[:, :, 1:]
    return luma + chroma


def frames(length: int, h: int, w: int, *, episode: int, view: int, seed: Sequence[int] = ()) -> np.ndarray:
    """uint8 [T, h, w, 3] photo-like frames of one camera over one episode (module docstring)."""
    rng = np.random.default_rng([*(int(s) for s in seed), int(episode), int(view), 0x50484F54])
    bg, horizon = _scene(rng, h, w)
    pad = max(8, min(h, w) // 8)
    noise = _noise(rng, h, w, pad)
    offsets = rng.integers(0, pad + 1, (length, 2))
    phase = rng.uniform(0, 2 * math.pi, 4)
    grasp = int(rng.integers(length // 3, max(length // 3 + 1, 2 * length // 3 + 1))) if length > 1 else length
    block = rng.uniform(40, 230, 3).astype(np.float32)
    scale = min(h, w) / 256.0
    out = np.empty((length, h, w, 3), np.uint8)
    for t in range(length):
        img = bg.copy()
        gx = w * (0.5 + 0.32 * math.sin(0.13 * t + phase[0]))
        gy = horizon + (h - horizon) * (0.35 + 0.25 * math.sin(0.11 * t + phase[1]))
        opening = 0.5 + 0.5 * math.cos(0.3 * t + phase[2]) if t < grasp else 0.1
        _gripper(img, gy, gx, opening, scale, block if t >= grasp else None)
        img *= 1.0 + 0.015 * math.sin(0.7 * t + phase[3])  # exposure flicker
        oy, ox = (int(v) for v in offsets[t])
        img += noise[oy : oy + h, ox : ox + w]
        np.clip(img, 0.0, 255.0, out=img)
        out[t] = img
    return out

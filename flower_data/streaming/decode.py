"""Turning raw shard samples into batch rows: decode, augment, collate (no I/O, no randomness of its own).

Decoding goes through :func:`flower_data.shards.decode_sample` (the format's single reader) and
Pillow (libjpeg-turbo) for JPEG. A sample that cannot be decoded raises :class:`SampleError` with a
reason: ``bad_jpeg``, ``bad_npy``, ``bad_json``, ``bad_sample`` (any other format fault) or
``wrong_shape`` (image size, action or proprio dims that disagree with the soup index).

Training augmentation (FLOWER's recipe, FLOWER.md): random-resized crop back to the stored size
with scale [0.8, 1.0] and aspect ratio [0.9, 1.1], then brightness, contrast and saturation factors
in [0.9, 1.1] and a hue shift in [-0.05, 0.05] turns, in a random order (as torchvision's
ColorJitter). The random draws come from a generator the caller seeds, so batches are reproducible.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageEnhance

from flower_data.shards import ShardFormatError, ShardSample, decode_sample

CROP_SCALE = (0.8, 1.0)
CROP_RATIO = (0.9, 1.1)
BRIGHTNESS = 0.1
CONTRAST = (0.9, 1.1)
SATURATION = (0.9, 1.1)
HUE = 0.05


class SampleError(Exception):
    """A sample that cannot be used; ``reason`` is the stats counter it goes to."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _format_reason(e: ShardFormatError) -> str:
    member = e.member or ""
    if member.endswith(".jpg"):
        return "bad_jpeg"
    if member.endswith(".npy"):
        return "bad_npy"
    if member.endswith(".json"):
        return "bad_json"
    return "bad_sample"


def parse_sample(raw: Mapping[str, Any]) -> ShardSample:
    """:func:`decode_sample` with faults turned into :class:`SampleError`."""
    try:
        return decode_sample(raw)
    except ShardFormatError as e:
        raise SampleError(_format_reason(e), str(e)) from e


def decode_jpeg(data: bytes, size: tuple[int, int], *, where: str) -> Image.Image:
    """An RGB image of exactly ``size`` (h, w); SampleError otherwise."""
    try:
        img: Image.Image = Image.open(io.BytesIO(data))
        img.load()
        if img.mode != "RGB":
            img = img.convert("RGB")
    except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError... on damaged data
        raise SampleError("bad_jpeg", f"{where}: JPEG does not decode ({e})") from e
    if (img.height, img.width) != tuple(size):
        raise SampleError(
            "wrong_shape", f"{where}: image is {img.height}x{img.width}, soup index says {size[0]}x{size[1]}"
        )
    return img


@dataclass(frozen=True, kw_only=True)
class AugmentParams:
    """One draw of the training augmentation for one image."""

    box: tuple[int, int, int, int]
    """Crop (left, top, right, bottom) in pixels, resized back to the full size."""
    brightness: float
    """Brightness factor (1 = unchanged)."""
    contrast: float
    """Contrast factor (1 = unchanged)."""
    saturation: float
    """Saturation factor (1 = unchanged)."""
    hue: float
    """Hue shift in turns (0 = unchanged)."""
    order: tuple[int, ...]
    """Order of the four colour ops: 0 brightness, 1 contrast, 2 saturation, 3 hue."""


def sample_augment(rng: np.random.Generator, h: int, w: int) -> AugmentParams:
    """Draw crop and colour parameters (torchvision's RandomResizedCrop rule: 10 tries, then centre)."""
    area = h * w
    box = (0, 0, w, h)
    for _ in range(10):
        target = area * rng.uniform(*CROP_SCALE)
        ratio = math.exp(rng.uniform(math.log(CROP_RATIO[0]), math.log(CROP_RATIO[1])))
        cw, ch = round(math.sqrt(target * ratio)), round(math.sqrt(target / ratio))
        if 0 < cw <= w and 0 < ch <= h:
            x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
            box = (x0, y0, x0 + cw, y0 + ch)
            break
    return AugmentParams(
        box=box,
        brightness=float(rng.uniform(1 - BRIGHTNESS, 1 + BRIGHTNESS)),
        contrast=float(rng.uniform(*CONTRAST)),
        saturation=float(rng.uniform(*SATURATION)),
        hue=float(rng.uniform(-HUE, HUE)),
        order=tuple(int(i) for i in rng.permutation(4)),
    )


def shift_hue(img: Image.Image, hue: float) -> Image.Image:
    if hue == 0.0:
        return img
    hsv = np.asarray(img.convert("HSV")).copy()
    hsv[..., 0] = (hsv[..., 0].astype(np.int16) + round(hue * 256)).astype(np.uint8)  # hue wraps around
    return Image.fromarray(hsv, "HSV").convert("RGB")


def augment(img: Image.Image, p: AugmentParams) -> Image.Image:
    """Apply one draw; all ops are Pillow's C kernels."""
    w, h = img.size
    if p.box != (0, 0, w, h):
        img = img.resize((w, h), Image.Resampling.BILINEAR, box=p.box)
    for op in p.order:
        if op == 0:
            img = ImageEnhance.Brightness(img).enhance(p.brightness)
        elif op == 1:
            img = ImageEnhance.Contrast(img).enhance(p.contrast)
        elif op == 2:
            img = ImageEnhance.Color(img).enhance(p.saturation)
        else:
            img = shift_hue(img, p.hue)
    return img


@dataclass(frozen=True, kw_only=True)
class Layout:
    """Fixed shapes of a soup's batches."""

    views: tuple[str, ...]
    """Image views in every batch (a sample without a view gets zeros and image_mask False)."""
    image_size: tuple[int, int]
    """(h, w)."""
    horizon: int
    """H."""
    max_action_dim: int
    """Dmax over the soup's action spaces."""
    max_proprio_dim: int
    """Pmax over the soup's datasets (0 when none has proprio)."""


def empty_batch(layout: Layout, batch_size: int) -> dict[str, Any]:
    """Preallocated numpy arrays for one batch (images channel-last until :func:`finish_batch`)."""
    h, w = layout.image_size
    b = batch_size
    return {
        "images": {v: np.zeros((b, h, w, 3), np.uint8) for v in layout.views},
        "image_mask": {v: np.zeros(b, np.bool_) for v in layout.views},
        "language": [""] * b,
        "prompt": [""] * b,
        "actions": np.zeros((b, layout.horizon, layout.max_action_dim), np.float32),
        "action_dim_mask": np.zeros((b, layout.max_action_dim), np.bool_),
        "actions_valid": np.zeros((b, layout.horizon), np.bool_),
        "action_space": np.zeros(b, np.int64),
        "dataset": np.zeros(b, np.int64),
        "control_hz": np.zeros(b, np.float32),
        "proprio": np.zeros((b, layout.max_proprio_dim), np.float32),
        "proprio_mask": np.zeros((b, layout.max_proprio_dim), np.bool_),
        "key": [""] * b,
    }


def prompt(robot_type: str, action_space: str, instruction: str) -> str:
    """FLOWER's prompt; robot type and action space come from the soup index, never from code."""
    return f"Agent Type: {robot_type}, Action Space: {action_space}, Task: {instruction}"


def fill_row(
    batch: dict[str, Any],
    j: int,
    s: ShardSample,
    *,
    layout: Layout,
    dataset_index: int,
    dataset_name: str,
    robot_type: str,
    action_space: str,
    action_space_index: int,
    action_dim: int,
    proprio_dim: int,
    control_hz: float,
    rng: np.random.Generator | None,
) -> None:
    """Decode sample ``s`` into row ``j``; raises SampleError before writing anything on a bad sample."""
    where = f"dataset {dataset_name} sample {s.key}"
    if s.actions.shape != (layout.horizon, action_dim):
        raise SampleError(
            "wrong_shape", f"{where}: actions {list(s.actions.shape)}, expected [{layout.horizon}, {action_dim}]"
        )
    if s.proprio is not None and s.proprio.shape != (proprio_dim,):
        raise SampleError("wrong_shape", f"{where}: proprio {list(s.proprio.shape)}, expected [{proprio_dim}]")
    images = {}
    for v in layout.views:
        if v in s.images:
            img = decode_jpeg(s.images[v], layout.image_size, where=f"{where} view {v}")
            if rng is not None:
                img = augment(img, sample_augment(rng, img.height, img.width))
            images[v] = img
    for v, img in images.items():
        batch["images"][v][j] = np.asarray(img)
        batch["image_mask"][v][j] = True
    instruction = str(s.meta.get("language", ""))
    batch["language"][j] = instruction
    batch["prompt"][j] = prompt(robot_type, action_space, instruction)
    batch["actions"][j, :, :action_dim] = s.actions
    batch["action_dim_mask"][j, :action_dim] = True
    batch["actions_valid"][j] = s.actions_valid
    batch["action_space"][j] = action_space_index
    batch["dataset"][j] = dataset_index
    batch["control_hz"][j] = control_hz
    if s.proprio is not None:
        batch["proprio"][j, :proprio_dim] = s.proprio
        batch["proprio_mask"][j, :proprio_dim] = True
    batch["key"][j] = f"{dataset_name}/{s.key}"


def finish_batch(batch: dict[str, Any]) -> dict[str, Any]:
    """numpy -> torch, images to [B, 3, h, w]."""
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if k == "images":
            out[k] = {view: torch.from_numpy(a).permute(0, 3, 1, 2).contiguous() for view, a in v.items()}
        elif k == "image_mask":
            out[k] = {view: torch.from_numpy(a) for view, a in v.items()}
        elif isinstance(v, np.ndarray):
            out[k] = torch.from_numpy(v)
        else:
            out[k] = v
    return out


def views_of(names: Sequence[str]) -> tuple[str, ...]:
    """Canonical views first (primary, secondary, wrist), then any others sorted."""
    canon = ("primary", "secondary", "wrist")
    return tuple(v for v in canon if v in names) + tuple(sorted(set(names) - set(canon)))

"""Turning raw shard samples into batch rows: decode, augment, collate (no I/O, no randomness of its own).

Decoding goes through :func:`flower_data.shards.decode_sample` (the format's single reader) and
Pillow (libjpeg-turbo) for JPEG. A sample that cannot be decoded raises :class:`SampleError` with a
reason: ``bad_jpeg``, ``bad_npy``, ``bad_json``, ``bad_sample`` (any other format fault),
``wrong_shape`` (image size, action or proprio dims that disagree with the soup index) or
``bad_values`` (:func:`check_values`: values outside the sample contract).

Training augmentation (FLOWER's recipe, FLOWER.md): random-resized crop back to the stored size
with scale [0.8, 1.0] and aspect ratio [0.9, 1.1], then brightness, contrast and saturation factors
in [0.9, 1.1] and a hue rotation in [-0.05, 0.05] turns, in a random order (as torchvision's
ColorJitter), composed into one affine colour map (see :func:`colour_affine`). The random draws come from a generator the caller seeds, so batches are reproducible.
"""

from __future__ import annotations

import io
import json
import math
import mmap
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from PIL import Image

from flower_data.shards import ARRAY_MEMBERS, IMAGE_EXT, ShardFormatError, ShardSample, decode_sample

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


_NPY_HEADER = re.compile(r"^\{'descr': '(<f4|\|b1)', 'fortran_order': False, 'shape': \(([0-9, ]*)\), \}\s*$")
_NPY_DTYPES = {"<f4": np.float32, "|b1": np.bool_}


_npy_headers: dict[bytes, tuple[np.dtype, tuple[int, ...]] | None] = {}  # header -> dtype, shape (None: not plain)


def _fast_npy(data: bytes) -> np.ndarray | None:
    """The common case of ``np.load`` (v1.0 header, float32 or bool, C order) without its literal_eval;
    None for anything else, which then goes through the format's own reader. A dataset's arrays
    share a handful of headers, so each distinct header is parsed once."""
    if data[:8] != b"\x93NUMPY\x01\x00" or len(data) < 10:
        return None
    end = 10 + int.from_bytes(data[8:10], "little")
    header = data[10:end]
    if header in _npy_headers:
        parsed = _npy_headers[header]
    else:
        m = _NPY_HEADER.match(header.decode("latin1"))
        parsed = None
        if m is not None:
            shape = tuple(int(x) for x in m.group(2).replace(" ", "").split(",") if x)
            parsed = np.dtype(_NPY_DTYPES[m.group(1)]), shape
        if len(_npy_headers) < 256:  # bounded: damaged data must not grow it without limit
            _npy_headers[header] = parsed
    if parsed is None:
        return None
    dtype, shape = parsed
    if len(data) - end != dtype.itemsize * math.prod(shape):
        return None
    return np.frombuffer(data, dtype=dtype, offset=end).reshape(shape)


def _fast_sample(raw: Mapping[str, Any]) -> ShardSample | None:
    images: dict[str, bytes] = {}
    arrays: dict[str, np.ndarray] = {}
    meta = None
    for member, data in raw.items():
        if member == "__key__":
            continue
        if member.endswith(IMAGE_EXT) and data[:3] == b"\xff\xd8\xff":
            images[member[: -len(IMAGE_EXT)]] = data
        elif member in ARRAY_MEMBERS:
            arr = _fast_npy(data)
            if arr is None:
                return None
            arrays[member] = arr
        elif member == "meta.json":
            try:
                meta = json.loads(data)
            except ValueError:
                return None
            if not isinstance(meta, dict):
                return None
        else:
            return None
    key = raw.get("__key__")
    if key is None or meta is None or "actions.npy" not in arrays or "actions_valid.npy" not in arrays:
        return None  # decode_sample names what is missing
    return ShardSample(
        key=key.decode() if isinstance(key, bytes) else str(key),
        images=images,
        actions=arrays["actions.npy"],
        actions_valid=arrays["actions_valid.npy"],
        proprio=arrays.get("proprio.npy"),
        meta=meta,
    )


def parse_sample(raw: Mapping[str, Any]) -> ShardSample:
    """A shard sample from its raw members; faults become :class:`SampleError`.

    Well-formed samples take a fast path (the same checks, as ShardSample validates itself); anything
    unusual goes through :func:`flower_data.shards.decode_sample`, whose error names the member."""
    try:
        fast = _fast_sample(raw)
        return fast if fast is not None else decode_sample(raw)
    except ShardFormatError as e:
        raise SampleError(_format_reason(e), str(e)) from e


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


def check_values(s: ShardSample, bounds: ValueBounds, *, where: str) -> None:
    """Raise ``SampleError("bad_values")`` unless the sample's values keep the contract: actions and
    proprio finite, normalised dims within [-1, 1] (``VALUE_TOLERANCE``), ``actions_valid`` bytes 0
    or 1. Arrays whose shape disagrees with the bounds are left to :func:`fill_row` (wrong_shape)."""
    for member, a, bound in (
        ("actions.npy", s.actions, bounds.actions),
        ("proprio.npy", s.proprio, bounds.proprio),
    ):
        if a is None or bound is None or a.shape[-1:] != bound.shape:
            continue
        at = _out_of_bounds(a, bound)
        if at is not None:
            rule = "normalised dims must be within [-1, 1]" if bound[at[-1]] < 2 else "values must be finite"
            raise SampleError("bad_values", f"{where}: {member} holds {a[at]} at {list(at)}; {rule}")
    flags = s.actions_valid.view(np.uint8)
    if flags.size and flags.max() > 1:
        raise SampleError("bad_values", f"{where}: actions_valid.npy holds byte {int(flags.max())}, not a boolean")


@dataclass(frozen=True)
class BoundTable:
    """:class:`ValueBounds` of every dataset of a soup, padded to the batch's widths, to check whole
    batches at once (per sample, the checks' numpy calls cost ~15 us; per batch, under 1 us a row).
    Padding columns get ``1 + VALUE_TOLERANCE`` (they hold zeros)."""

    actions: np.ndarray
    """float32 [datasets, Dmax]."""
    proprio: np.ndarray
    """float32 [datasets, Pmax]."""


def bound_table(bounds: list[ValueBounds], layout: Layout) -> BoundTable:
    pad = 1.0 + VALUE_TOLERANCE
    acts = np.full((len(bounds), layout.max_action_dim), pad, dtype=np.float32)
    prop = np.full((len(bounds), layout.max_proprio_dim), pad, dtype=np.float32)
    for i, b in enumerate(bounds):
        acts[i, : b.actions.size] = b.actions
        if b.proprio is not None:
            prop[i, : b.proprio.size] = b.proprio
    return BoundTable(actions=acts, proprio=prop)


def bad_rows(batch: Mapping[str, Any], table: BoundTable) -> list[int]:
    """Rows of a filled batch (:func:`empty_batch` arrays) whose values break the contract of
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
            rule = "normalised dims must be within [-1, 1]" if bound[at[-1]] < 2 else "values must be finite"
            return SampleError("bad_values", f"{where}: {member} holds {row[at]} at {list(at)}; {rule}")
    flags = batch["actions_valid"][j].view(np.uint8)
    return SampleError("bad_values", f"{where}: actions_valid.npy holds byte {int(flags.max())}, not a boolean")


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


def to_chw(img: Image.Image, out: np.ndarray) -> None:
    """Write an RGB image into ``out`` (uint8 [3, h, w]).

    Pillow keeps RGB as 4-byte RGBX pixels: exporting them as they are is a plain copy (RGB export
    packs every pixel), and as little-endian 32-bit words the channels are the low three bytes, so
    three shift-and-truncate copies make the planes. 35% cheaper than ``np.asarray(img)`` and a
    strided transpose (59 vs 90 us per 224x224 image)."""
    h, w = out.shape[1:]
    px = np.frombuffer(img.tobytes("raw", "RGBX"), dtype="<u4").reshape(h, w)
    out[0] = px  # assignment to uint8 keeps the low byte
    out[1] = px >> 8
    out[2] = px >> 16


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


_LUMA = np.array([0.299, 0.587, 0.114])
_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = np.linalg.inv(_RGB_TO_YIQ)
_EYE = np.eye(3)
_GREY = np.outer(np.ones(3), _LUMA)  # x -> grey(x) in every channel
_LEVELS = np.arange(256, dtype=np.int64)


def colour_affine(p: AugmentParams, mean_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The four colour ops in ``p.order`` composed into one affine map ``x -> A x + t`` on RGB.

    brightness ``b x``; contrast ``c x + (1 - c) m`` with ``m`` the mean grey of the image at that
    point; saturation ``s x + (1 - s) grey(x)``; hue a rotation of the chroma plane (YIQ) by
    ``2 pi h``. Composing them (no clamping in between) makes the whole jitter one Pillow matrix
    conversion; the hue rotation approximates torchvision's HSV shift (same angle, same range).
    """
    a_total, t_total, mean = _EYE, np.zeros(3), np.asarray(mean_rgb, dtype=np.float64)
    for op in p.order:
        if op == 0:
            a, t = p.brightness * _EYE, np.zeros(3)
        elif op == 1:
            m = float(_LUMA @ mean)
            a, t = p.contrast * _EYE, np.full(3, (1 - p.contrast) * m)
        elif op == 2:
            a, t = p.saturation * _EYE + (1 - p.saturation) * _GREY, np.zeros(3)
        else:
            c, sn = math.cos(2 * math.pi * p.hue), math.sin(2 * math.pi * p.hue)
            rot = np.array([[1, 0, 0], [0, c, sn], [0, -sn, c]])  # positive h turns red towards yellow, as HSV
            a, t = _YIQ_TO_RGB @ rot @ _RGB_TO_YIQ, np.zeros(3)
        a_total, t_total, mean = a @ a_total, a @ t_total + t, a @ mean + t
    return a_total, t_total


def _mean_rgb(img: Image.Image) -> np.ndarray:
    """Per-channel mean, exactly as ``ImageStat.Stat(img).mean`` (integer sums of Pillow's histogram,
    one true division), without its Python loop over 768 bins (half of its cost)."""
    h = np.asarray(img.histogram(), dtype=np.int64).reshape(-1, 256)
    sums, counts = h @ _LEVELS, h.sum(axis=1)
    return np.array([int(s) / int(c) if c else 0 for s, c in zip(sums, counts, strict=True)])


def _is_identity(a: np.ndarray, t: np.ndarray) -> bool:
    # np.allclose(a, I) and np.allclose(t, 0) (rtol 1e-5, atol 1e-8), without allclose's overhead
    return bool(np.all(np.abs(a - _EYE) <= 1e-8 + 1e-5 * _EYE) and np.all(np.abs(t) <= 1e-8))


def augment(img: Image.Image, p: AugmentParams) -> Image.Image:
    """Apply one draw: a crop resized back (bilinear) and one matrix colour conversion, both Pillow C code."""
    w, h = img.size
    if p.box != (0, 0, w, h):
        img = img.resize((w, h), Image.Resampling.BILINEAR, box=p.box)
    a, t = colour_affine(p, _mean_rgb(img))
    if not _is_identity(a, t):
        matrix = tuple(float(v) for row in np.concatenate([a, t[:, None]], axis=1) for v in row)
        img = img.convert("RGB", matrix)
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


#: The batch dict's keys, in order (DESIGN.md batch contract).
BATCH_KEYS = (
    "images",
    "image_mask",
    "language",
    "prompt",
    "actions",
    "action_dim_mask",
    "actions_valid",
    "action_space",
    "dataset",
    "control_hz",
    "proprio",
    "proprio_mask",
    "key",
)
_ALIGN = 64  # every array of a batch starts on a cache line inside the one buffer


def _batch_specs(layout: Layout, b: int) -> list[tuple[str, str | None, tuple[int, ...], torch.dtype]]:
    h, w = layout.image_size
    specs: list[tuple[str, str | None, tuple[int, ...], torch.dtype]] = []
    for v in layout.views:
        specs.append(("images", v, (b, 3, h, w), torch.uint8))
        specs.append(("image_mask", v, (b,), torch.bool))
    specs += [
        ("actions", None, (b, layout.horizon, layout.max_action_dim), torch.float32),
        ("action_dim_mask", None, (b, layout.max_action_dim), torch.bool),
        ("actions_valid", None, (b, layout.horizon), torch.bool),
        ("action_space", None, (b,), torch.int64),
        ("dataset", None, (b,), torch.int64),
        ("control_hz", None, (b,), torch.float32),
        ("proprio", None, (b, layout.max_proprio_dim), torch.float32),
        ("proprio_mask", None, (b, layout.max_proprio_dim), torch.bool),
    ]
    return specs


def new_storage(nbytes: int, shared: bool) -> torch.Tensor:
    """A uint8 tensor of ``nbytes`` (in shared memory when ``shared``: a DataLoader worker's batch)."""
    if shared:
        try:
            # Straight into shared memory: sending the batch to the main process then copies nothing.
            return torch.empty(0, dtype=torch.uint8).set_(torch.UntypedStorage._new_shared(nbytes))
        except (AttributeError, RuntimeError):  # private API gone: share_memory_ at pickling copies once
            pass
    return torch.empty(nbytes, dtype=torch.uint8)


def _plan(
    layout: Layout, batch_size: int
) -> tuple[list[tuple[str, str | None, tuple[int, ...], torch.dtype]], list[int], int]:
    specs = _batch_specs(layout, batch_size)
    offsets, total = [], 0
    for _, _, shape, dtype in specs:
        offsets.append(total)
        nbytes = math.prod(shape) * dtype.itemsize
        total += -(-nbytes // _ALIGN) * _ALIGN
    return specs, offsets, max(total, 1)


def batch_nbytes(layout: Layout, batch_size: int) -> int:
    """Size of the one buffer a batch lives in (see :func:`empty_batch`)."""
    return _plan(layout, batch_size)[2]


def empty_batch(
    layout: Layout, batch_size: int, *, shared: bool = False, buffer: torch.Tensor | None = None
) -> dict[str, Any]:
    """One batch to fill: numpy views (images [B, 3, h, w]) of a single torch buffer.

    All arrays of a batch live in one storage, so handing the batch from a worker process to the
    main process passes one shared-memory file instead of one per array (each costs a round trip to
    the worker's fd server: most of the main process's time per batch). ``shared``
    allocates it in shared memory directly (in a DataLoader worker); ``buffer`` (uint8, at least
    :func:`batch_nbytes` long) reuses one instead of allocating. Everything but the images is
    zeroed; :func:`fill_row` writes every image row whole (zeros for a missing view)."""
    specs, offsets, total = _plan(layout, batch_size)
    if buffer is None:
        buf = new_storage(total, shared)
    else:
        assert buffer.dtype == torch.uint8 and buffer.numel() >= total, (buffer.dtype, buffer.numel(), total)
        buf = buffer
    tensors: dict[str, Any] = {"images": {}, "image_mask": {}}
    for off, (key, view, shape, dtype) in zip(offsets, specs, strict=True):
        n = math.prod(shape) * dtype.itemsize
        t = buf[off : off + n].view(dtype).view(shape)
        if key != "images":
            t.zero_()
        if view is None:
            tensors[key] = t
        else:
            tensors[key][view] = t
    b = batch_size
    arrays: dict[str, Any] = {
        k: ({v: t.numpy() for v, t in x.items()} if isinstance(x, dict) else x.numpy()) for k, x in tensors.items()
    }
    arrays.update({"language": [""] * b, "prompt": [""] * b, "key": [""] * b, "_tensors": tensors})
    return arrays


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
    images: dict[str, Image.Image] = {}
    for v in layout.views:
        if v in s.images:
            img = decode_jpeg(s.images[v], layout.image_size, where=f"{where} view {v}")
            if rng is not None:
                img = augment(img, sample_augment(rng, img.height, img.width))
            images[v] = img
    for v in layout.views:
        got = images.get(v)
        if got is None:
            batch["images"][v][j] = 0  # the buffer is not zeroed (see empty_batch)
            batch["image_mask"][v][j] = False
        else:
            to_chw(got, batch["images"][v][j])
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
    """The torch batch: views of the batch's one buffer (no copies) and the string lists."""
    t = batch["_tensors"]
    return {k: t[k] if k in t else batch[k] for k in BATCH_KEYS}


def _batch_tensors(batch: Mapping[str, Any]) -> list[tuple[str, str | None, torch.Tensor]]:
    out: list[tuple[str, str | None, torch.Tensor]] = []
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out.append((k, None, v))
        elif isinstance(v, dict):
            out += [(k, view, t) for view, t in v.items() if isinstance(t, torch.Tensor)]
    return out


def _private_mapping(nbytes: int) -> mmap.mmap:
    """Anonymous memory of its own for one batch copy, not torch.empty's malloc: glibc moves repeated
    allocations of this size onto its heap, where the small allocations between batches fragment
    it, and the main process grew by 20-40 MB per 2-worker loader it ran (six in a row, measured);
    a mapping goes back to the OS when the batch is freed. MAP_POPULATE faults its pages in with
    the one call (1.1 ms per 4.8 MB copy against 2.2 ms touching them one by one; malloc 0.5)."""
    populate = getattr(mmap, "MAP_POPULATE", 0)
    if populate:
        return mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | populate)
    return mmap.mmap(-1, nbytes)


def own_batch(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch with its tensors moved out of their one (shared) buffer into private memory of this
    process: one copy of the whole buffer, the tensors views of the copy at the same offsets. After
    it nothing the caller gets refers to the old buffer, which its worker may then refill."""
    tensors = _batch_tensors(batch)
    src = tensors[0][2].untyped_storage()
    assert all(t.untyped_storage().data_ptr() == src.data_ptr() for _, _, t in tensors)  # empty_batch's layout
    own = torch.frombuffer(_private_mapping(src.nbytes()), dtype=torch.uint8)
    # numpy's copy, not torch's: torch splits a copy this size over its intra-op threads, and in the
    # main process beside busy workers a thread's share waits for a core (5.6 ms for 4.8 MB, not 1).
    np.copyto(own.numpy(), torch.empty(0, dtype=torch.uint8).set_(src).numpy())
    st = own.untyped_storage()
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in batch.items()}
    for k, view, t in tensors:
        copy = torch.empty(0, dtype=t.dtype).set_(st, t.storage_offset(), t.size(), t.stride())
        if view is None:
            out[k] = copy
        else:
            out[k][view] = copy
    return out

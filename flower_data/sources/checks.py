"""Checks every reader applies to an episode before yielding it, and the raise-or-skip plumbing.

    StepSpec                     what one flattened field must be (kind, per-step shape, dtype, encoding)
    check_episode(steps, specs)  ──► EpisodeError(reason, field) on the first problem found
    guarded, check_keys, check_errors_arg, check_options, episode_ranges, flatten   shared plumbing

Reasons (``Skip.reason`` / ``EpisodeError.reason``, members of ``flower_data.skip_reasons.SkipReason``),
counted per reason in the build report:

* ``empty_episode``       no steps
* ``inconsistent_length`` step fields of different lengths
* ``missing_key``         a field the source declares is absent from this episode
* ``wrong_dtype``         a field's dtype differs from the declared one
* ``wrong_shape``         a field's per-step shape (or an image's size) differs from the declared one
* ``nan_action``          NaN/inf in an action field (``action``, ``actions``, ``action/...``, ``action_dict/...``)
* ``non_finite``          NaN/inf in any other float field
* ``undecodable_image``   an encoded frame that does not decode
* ``corrupt_record``      bytes that cannot be read or parsed (a damaged TFRecord, HDF5 or zarr chunk)
"""

from __future__ import annotations

import io
from collections.abc import Callable, Collection, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from flower_data.episode import EpisodeError, RawEpisode, ReadSlice, Skip
from flower_data.skip_reasons import SkipReason

Kind = Literal["tensor", "image", "text"]


@dataclass(frozen=True, kw_only=True)
class StepSpec:
    """What a reader expects of one flattened field, per step (or per episode, for episode fields).
    The synthetic twins are written from the same specs (``flower_data.synth.specs``)."""

    kind: Kind
    """``tensor`` (numeric array; a scalar when ``shape == ()``), ``image`` (encoded bytes or uint8
    pixels) or ``text``."""
    shape: tuple[int, ...] = ()
    """Per-step (or per-episode) shape; for images (H, W, 3)."""
    dtype: str = ""
    """NumPy dtype name; empty = any numeric dtype (formats without a declared schema)."""
    encoding: str | None = None
    """``jpeg``/``png`` for encoded images, None for pixel arrays."""


def flatten(nested: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": x}}`` -> ``{"a/b": x}``."""
    out: dict[str, Any] = {}
    for k, v in nested.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{key}/"))
        else:
            out[key] = v
    return out


def is_action_key(key: str) -> bool:
    return key in ("action", "actions") or key.startswith(("action/", "action_dict/", "actions/"))


def check_frames(frames: list[bytes], spec: StepSpec) -> tuple[SkipReason, str] | None:
    """None if every encoded frame decodes at the declared size, else (reason, detail).

    JPEG frames decode in draft mode (DCT-domain downscaling): every entropy-coded byte is
    still read, so truncation and corruption surface, at a fraction of a full decode."""
    from PIL import Image

    h, w = spec.shape[0], spec.shape[1]
    for t, raw in enumerate(frames):
        try:
            with Image.open(io.BytesIO(raw)) as im:
                if im.size != (w, h):
                    return SkipReason.WRONG_SHAPE, f"frame {t} is {im.size[0]}x{im.size[1]} (WxH), expected {w}x{h}"
                if im.format == "JPEG":
                    im.draft("RGB", (max(1, w // 8), max(1, h // 8)))
                im.load()
        except Exception as e:  # PIL raises many types (OSError, SyntaxError, ValueError, ...)
            return SkipReason.UNDECODABLE_IMAGE, f"frame {t} does not decode ({type(e).__name__}: {e})"
    return None


def check_episode(
    dataset: str,
    episode_id: str,
    steps: Mapping[str, Any],
    specs: Mapping[str, StepSpec],
    *,
    verify_images: bool = True,
) -> None:
    """Raise ``EpisodeError`` for the first problem in ``steps`` (see module docstring)."""

    def fail(key: str | None, reason: SkipReason, detail: str) -> EpisodeError:
        return EpisodeError(dataset, episode_id, key, reason, detail)

    for key in specs:
        if key not in steps:
            raise fail(key, SkipReason.MISSING_KEY, f"declared step field {key!r} is absent; present: {sorted(steps)}")
    lengths = {k: len(v) for k, v in steps.items()}
    if not lengths or max(lengths.values()) == 0:
        raise fail(None, SkipReason.EMPTY_EPISODE, "the episode has no steps")
    if len(set(lengths.values())) > 1:
        raise fail(None, SkipReason.INCONSISTENT_LENGTH, f"step fields differ in length: {lengths}")
    for key, value in steps.items():
        spec = specs.get(key)
        if spec is None:
            continue
        if spec.kind == "image" and isinstance(value, list):
            if verify_images and spec.encoding is not None:
                problem = check_frames(value, spec)
                if problem is not None:
                    raise fail(key, *problem)
            continue
        if spec.kind == "text":
            continue
        arr = np.asarray(value)
        if spec.kind == "image":
            if arr.dtype != np.uint8:
                raise fail(key, SkipReason.WRONG_DTYPE, f"image pixels are {arr.dtype}, expected uint8")
        elif spec.dtype and arr.dtype != np.dtype(spec.dtype):
            raise fail(key, SkipReason.WRONG_DTYPE, f"dtype {arr.dtype}, expected {spec.dtype}")
        elif not spec.dtype and arr.dtype.kind not in "biuf":
            raise fail(key, SkipReason.WRONG_DTYPE, f"dtype {arr.dtype}, expected a numeric dtype")
        if tuple(arr.shape[1:]) != spec.shape:
            raise fail(key, SkipReason.WRONG_SHAPE, f"per-step shape {tuple(arr.shape[1:])}, expected {spec.shape}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))
            t = int(bad[0, 0])
            raise fail(
                key,
                SkipReason.NAN_ACTION if is_action_key(key) else SkipReason.NON_FINITE,
                f"{len(bad)} NaN/inf value(s), first at step {t}: {arr[t].tolist()}",
            )


def guarded(errors: str, index: int, make: Callable[[], RawEpisode]) -> Iterator[RawEpisode | Skip]:
    """Yield ``make()``; on ``EpisodeError`` re-raise (``errors="raise"``) or yield its ``Skip``."""
    try:
        ep = make()
    except EpisodeError as e:
        if errors == "raise":
            raise
        yield e.to_skip(index)
        return
    yield ep


def check_keys(
    dataset: str, path: str, step_keys: Collection[str], keys: Collection[str] | None
) -> frozenset[str] | None:
    """``read(keys=...)`` checked against the source's step fields (None = all of them)."""
    if keys is None:
        return None
    if isinstance(keys, str):
        raise ValueError(f"dataset {dataset!r}: read(keys=...) takes a collection of step keys, not a str")
    wanted = frozenset(keys)
    unknown = wanted - set(step_keys)
    if unknown:
        raise ValueError(
            f"dataset {dataset!r}: read(keys=...) names step fields {sorted(unknown)} that {path} "
            f"does not have; its step fields: {sorted(step_keys)}"
        )
    return wanted


def check_errors_arg(errors: str) -> None:
    if errors not in ("raise", "skip"):
        raise ValueError(f"errors must be 'raise' or 'skip', got {errors!r}")


def check_options(dataset: str, fmt: str, options: Mapping[str, Any], known: Mapping[str, type]) -> None:
    for key, value in options.items():
        if key not in known:
            raise ValueError(f"dataset {dataset!r}: unknown {fmt} source option {key!r}; known: {sorted(known)}")
        if not isinstance(value, known[key]):
            raise ValueError(
                f"dataset {dataset!r}: {fmt} source option {key!r} must be {known[key].__name__}, got {value!r}"
            )


def episode_ranges(dataset: str, counts: list[tuple[str, int]], max_episodes: int) -> list[tuple[str, int, int]]:
    """Cut files of ``counts`` episodes (in split order) into (file, start, stop) ranges of at most
    ``max_episodes``, with start/stop global within the split."""
    if max_episodes < 1:
        raise ValueError(f"dataset {dataset!r}: plan(max_episodes) needs max_episodes >= 1, got {max_episodes}")
    out = []
    offset = 0
    for name, n in counts:
        for a in range(0, n, max_episodes):
            out.append((name, offset + a, offset + min(n, a + max_episodes)))
        offset += n
    return out


def plan_slices(source: Any, counts: list[tuple[str, int]], max_episodes: int) -> list[ReadSlice]:
    """A reader's ``plan``: the :func:`episode_ranges` of its files as slices of ``source`` (a reader
    with ``dataset``, ``format``, ``path`` and ``split``)."""
    return [
        ReadSlice(
            dataset=source.dataset, format=source.format, path=source.path, split=source.split, start=a, stop=b, file=f
        )
        for f, a, b in episode_ranges(source.dataset, counts, max_episodes)
    ]


def read_specs(
    source: Any, part: ReadSlice, *, images: bool, errors: str, keys: Collection[str] | None
) -> tuple[frozenset[str] | None, dict[str, StepSpec]]:
    """What a reader's ``read`` checks first (``errors``, ``keys``, a slice within the source's
    episodes): the step keys asked for (None = all) and the specs of the fields to read (image
    fields only with ``images``)."""
    check_errors_arg(errors)
    wanted = check_keys(source.dataset, source.path, source.step_specs, keys)
    if part.stop > source.num_episodes():
        raise ValueError(
            f"dataset {source.dataset!r}: slice {part.label()} runs past the {source.num_episodes()} episodes"
        )
    specs = {
        k: s for k, s in source.step_specs.items() if (images or s.kind != "image") and (wanted is None or k in wanted)
    }
    return wanted, specs

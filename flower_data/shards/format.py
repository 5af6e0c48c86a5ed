"""The shard sample format: one time step of one episode, stored as WebDataset tar members.

A shard is a plain (uncompressed, USTAR) tar of samples of one dataset. Each sample is a group of
members that share the key ``{episode:09d}_{step:05d}`` (no dots):

============================  =====================================================================
member                        content
============================  =====================================================================
``<key>.<view>.jpg``          RGB JPEG already resized to the soup's image size, one per canonical
                              view (``primary``, ``secondary``, ``wrist``)
``<key>.actions.npy``         float32 ``[H, D]``: the normalised chunk ``a[t .. t+H-1]``
``<key>.actions_valid.npy``   bool ``[H]``: False where the chunk ran past the episode end (padded)
``<key>.proprio.npy``         float32 ``[P]``, normalised; only where the dataset has proprio
``<key>.meta.json``           dataset, robot_type, action_space, language, episode, step,
                              episode_length, control_hz (UTF-8 JSON, sorted keys)
============================  =====================================================================

Arrays are ``numpy.save``-d with ``allow_pickle=False`` and read back with ``allow_pickle=False``
semantics: nothing in a shard is ever unpickled. This module holds the format itself: the names,
:class:`ShardSample` and its checks, :class:`ShardInfo`, and the members' encoding
(:func:`encode_sample`) and decoding (:func:`decode_sample`, the one sample decoder).
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Fields every sample's ``meta.json`` carries.
META_FIELDS: tuple[str, ...] = (
    "dataset",
    "robot_type",
    "action_space",
    "language",
    "episode",
    "step",
    "episode_length",
    "control_hz",
)
#: Array members and the file extension every image member has.
ARRAY_MEMBERS: tuple[str, ...] = ("actions.npy", "actions_valid.npy", "proprio.npy")
IMAGE_EXT = ".jpg"

_KEY_RE = re.compile(r"^\d{9}_\d{5}$")
_VIEW_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_JPEG_MAGIC = b"\xff\xd8\xff"


class ShardFormatError(ValueError):
    """A shard or sample that does not follow the format; names the shard, key and member."""

    def __init__(self, message: str, *, key: str | None = None, member: str | None = None, shard: str | None = None):
        self.detail = message
        self.key = key
        self.member = member
        self.shard = shard
        where = []
        if shard is not None:
            where.append(f"shard {shard}")
        if key is not None:
            where.append(f"sample {key!r}")
        if member is not None:
            where.append(f"member {member!r}")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)

    def in_shard(self, shard: str) -> ShardFormatError:
        """The same error (same class) naming ``shard`` as well."""
        return type(self)(self.detail, key=self.key, member=self.member, shard=shard)


def sample_key(episode: int, step: int) -> str:
    """The shard key of step ``step`` of episode ``episode``."""
    if not (0 <= episode < 10**9 and 0 <= step < 10**5):
        raise ValueError(f"sample key needs 0 <= episode < 1e9 and 0 <= step < 1e5, got episode={episode} step={step}")
    return f"{episode:09d}_{step:05d}"


@dataclass(frozen=True, kw_only=True)
class ShardSample:
    """One time step of one episode, ready to store (see the module docstring for the members)."""

    key: str
    """``f"{episode:09d}_{step:05d}"``."""
    images: Mapping[str, bytes]
    """Canonical view -> JPEG bytes (already resized)."""
    actions: np.ndarray
    """float32 ``[H, D]``, normalised."""
    actions_valid: np.ndarray
    """bool ``[H]``; False on padded steps past the episode end."""
    proprio: np.ndarray | None
    """float32 ``[P]``, normalised, or None where the dataset has no proprio."""
    meta: Mapping[str, Any] = field(default_factory=dict)
    """dataset, robot_type, action_space, language, episode, step, episode_length, control_hz."""

    def __post_init__(self) -> None:
        _check_sample(self)

    @property
    def episode(self) -> int:
        return int(self.meta["episode"])

    @property
    def step(self) -> int:
        return int(self.meta["step"])


def _check_sample(s: ShardSample) -> None:
    def bad(msg: str, member: str | None = None) -> ShardFormatError:
        return ShardFormatError(msg, key=s.key, member=member)

    if not isinstance(s.key, str) or not _KEY_RE.match(s.key):
        raise bad("key must look like '000000012_00034' ({episode:09d}_{step:05d})")
    for view, data in s.images.items():
        if not _VIEW_RE.match(view):
            raise bad(f"image view name {view!r} must be lower-case letters, digits and '_' (no dots)")
        if not isinstance(data, bytes | bytearray | memoryview):
            raise bad(f"expected JPEG bytes, got {type(data).__name__}", f"{view}{IMAGE_EXT}")
    if not isinstance(s.actions, np.ndarray) or s.actions.dtype != np.float32 or s.actions.ndim != 2:
        raise bad(f"expected float32 [H, D], got {_describe(s.actions)}", "actions.npy")
    horizon = s.actions.shape[0]
    if (
        not isinstance(s.actions_valid, np.ndarray)
        or s.actions_valid.dtype != np.bool_
        or s.actions_valid.shape != (horizon,)
    ):
        raise bad(f"expected bool [{horizon}], got {_describe(s.actions_valid)}", "actions_valid.npy")
    if s.proprio is not None and (
        not isinstance(s.proprio, np.ndarray) or s.proprio.dtype != np.float32 or s.proprio.ndim != 1
    ):
        raise bad(f"expected float32 [P] or None, got {_describe(s.proprio)}", "proprio.npy")
    missing = [k for k in META_FIELDS if k not in s.meta]
    if missing:
        raise bad(f"meta lacks {missing}; expected all of {list(META_FIELDS)}", "meta.json")
    if s.key != f"{s.meta['episode']:09d}_{s.meta['step']:05d}":
        raise bad(f"key does not match meta episode={s.meta['episode']} step={s.meta['step']}")


def _describe(x: object) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} array of shape {list(x.shape)}"
    return type(x).__name__


def shard_name(dataset: str, split: str, index: int) -> str:
    """A shard's path relative to the soup folder: ``<dataset>/<dataset>-<split>-<index:06d>.tar``."""
    for what, v in (("dataset", dataset), ("split", split)):
        if not v or "/" in v or "\\" in v or v.startswith("."):
            raise ValueError(f"shard_name: {what} {v!r} must be non-empty, contain no '/' and not start with '.'")
    if not 0 <= index < 10**6:
        raise ValueError(f"shard_name: index must be in [0, 999999], got {index}")
    return f"{dataset}/{dataset}-{split}-{index:06d}.tar"


@dataclass(frozen=True, kw_only=True)
class ShardInfo:
    """What the soup index records about one finished shard."""

    name: str
    """Path relative to the soup folder, as :func:`shard_name` gives it."""
    samples: int
    """Number of samples in the shard."""
    bytes: int
    """File size in bytes."""
    sha256: str
    """Hex SHA-256 of the whole file."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or self.name.startswith("/") or ".." in self.name.split("/"):
            raise ValueError(f"ShardInfo.name must be a relative path without '..', got {self.name!r}")
        if not isinstance(self.samples, int) or self.samples < 0:
            raise ValueError(f"ShardInfo {self.name}: samples must be an int >= 0, got {self.samples!r}")
        if not isinstance(self.bytes, int) or self.bytes < 0:
            raise ValueError(f"ShardInfo {self.name}: bytes must be an int >= 0, got {self.bytes!r}")
        if not isinstance(self.sha256, str) or not re.fullmatch(r"[0-9a-f]{64}", self.sha256):
            raise ValueError(f"ShardInfo {self.name}: sha256 must be 64 lower-case hex digits, got {self.sha256!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "samples": self.samples, "bytes": self.bytes, "sha256": self.sha256}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ShardInfo:
        return cls(name=d["name"], samples=d["samples"], bytes=d["bytes"], sha256=d["sha256"])


# --- encoding -------------------------------------------------------------------------------------

# .npy headers by (dtype, shape): a shard's arrays share a few shapes, and numpy's header writer
# costs more than copying the data of a small array.
_NPY_HEADERS: dict[tuple[str, tuple[int, ...]], bytes] = {}


def _npy_bytes(a: np.ndarray) -> bytes:
    """``np.save(..., allow_pickle=False)``'s bytes: numpy's own header (cached), then the data."""
    a = np.ascontiguousarray(a)
    if a.dtype.kind not in "biuf":  # np.save refuses object arrays without pickle; let it say so
        buf = io.BytesIO()
        np.save(buf, a, allow_pickle=False)
        return buf.getvalue()
    key = (a.dtype.str, a.shape)
    header = _NPY_HEADERS.get(key)
    if header is None:
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(a))
        header = buf.getvalue()
        if len(_NPY_HEADERS) < 256:
            _NPY_HEADERS[key] = header
    return header + a.tobytes()


def _meta_bytes(meta: Mapping[str, Any]) -> bytes:
    return json.dumps(dict(meta), sort_keys=True, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode()


def encode_sample(s: ShardSample) -> dict[str, str | bytes]:
    """The sample's tar members: ``{"__key__": key (str), "<view>.jpg": ..., "actions.npy": ..., ...}``."""
    out: dict[str, str | bytes] = {"__key__": s.key}
    for view, data in s.images.items():
        out[f"{view}{IMAGE_EXT}"] = bytes(data)
    out["actions.npy"] = _npy_bytes(s.actions)
    out["actions_valid.npy"] = _npy_bytes(s.actions_valid)
    if s.proprio is not None:
        out["proprio.npy"] = _npy_bytes(s.proprio)
    out["meta.json"] = _meta_bytes(s.meta)
    return out


# --- decoding -------------------------------------------------------------------------------------

_NPY_HEADER = re.compile(r"^\{'descr': '(<f4|\|b1)', 'fortran_order': False, 'shape': \(([0-9, ]*)\), \}\s*$")
_NPY_DTYPES = {"<f4": np.float32, "|b1": np.bool_}
_npy_headers: dict[bytes, tuple[np.dtype, tuple[int, ...]] | None] = {}  # header -> dtype, shape (None: not plain)


def _fast_npy(data: bytes) -> np.ndarray | None:
    """The common case of ``np.load`` (v1.0 header, float32 or bool, C order) without its
    ``ast.literal_eval`` of the header: a read-only view of ``data``. None for anything else, which
    then goes through ``np.load``. A dataset's arrays share a handful of headers, so each distinct
    header is parsed once."""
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


def _load_npy(data: bytes, key: str, member: str) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # numpy raises ValueError, OSError, EOFError... for damaged data
        raise ShardFormatError(f"not a readable .npy without pickle ({e})", key=key, member=member) from e
    if not isinstance(arr, np.ndarray):
        raise ShardFormatError("expected a single .npy array", key=key, member=member)
    return arr


def decode_sample(d: Mapping[str, Any]) -> ShardSample:
    """Inverse of :func:`encode_sample`: a sample from its raw members (the tar reader's
    ``{"__key__": ..., "<member>": bytes}``, or a WebDataset sample dict; ``__url__`` and other
    ``__``-keys are ignored). JPEG bytes are checked for the JPEG signature but not decoded. Plain
    float32/bool arrays come back as read-only views of their member's bytes (see
    :func:`_fast_npy`), anything else through ``np.load(allow_pickle=False)``. Raises
    :class:`ShardFormatError` naming the key and member."""
    raw_key = d.get("__key__")
    if raw_key is None:
        raise ShardFormatError("sample has no '__key__'")
    key = raw_key.decode() if isinstance(raw_key, bytes) else str(raw_key)
    images: dict[str, bytes] = {}
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] | None = None
    for member, data in d.items():
        if member.startswith("__"):
            continue
        if type(data) is not bytes:  # the tar reader's members are bytes: one check for them
            if not isinstance(data, bytes | bytearray | memoryview):
                raise ShardFormatError(f"expected raw bytes, got {type(data).__name__}", key=key, member=member)
            data = bytes(data)
        if member.endswith(IMAGE_EXT):
            if data[:3] != _JPEG_MAGIC:
                raise ShardFormatError("not JPEG data (missing the FF D8 FF signature)", key=key, member=member)
            images[member[: -len(IMAGE_EXT)]] = data
        elif member in ARRAY_MEMBERS:
            arr = _fast_npy(data)
            arrays[member] = arr if arr is not None else _load_npy(data, key, member)
        elif member == "meta.json":
            try:
                loaded = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise ShardFormatError(f"not UTF-8 JSON ({e})", key=key, member=member) from e
            if not isinstance(loaded, dict):
                raise ShardFormatError(f"expected a JSON object, got {type(loaded).__name__}", key=key, member=member)
            meta = loaded
        else:
            raise ShardFormatError(
                f"unknown member; expected <view>.jpg, {', '.join(ARRAY_MEMBERS)} or meta.json", key=key, member=member
            )
    for required in ("actions.npy", "actions_valid.npy"):
        if required not in arrays:
            raise ShardFormatError("missing", key=key, member=required)
    if meta is None:
        raise ShardFormatError("missing", key=key, member="meta.json")
    return ShardSample(
        key=key,
        images=images,
        actions=arrays["actions.npy"],
        actions_valid=arrays["actions_valid.npy"],
        proprio=arrays.get("proprio.npy"),
        meta=meta,
    )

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

Arrays are ``numpy.save``-d with ``allow_pickle=False`` and read back with ``allow_pickle=False``:
nothing in a shard is ever unpickled. Members of a sample are written in sorted order, samples in
the order given, and every tar header field is fixed (mtime 0, uid/gid 0, fixed user/group names,
mode 0444), so the same samples always give the same bytes. A shard is written under a temporary
name in its own folder and renamed into place: it is either complete or absent.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tarfile
import uuid
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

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
# Fixed tar header metadata: with these, a shard's bytes depend on its samples alone.
_TAR_USER = "flower"
_TAR_MODE = 0o444
_TAR_MTIME = 0  # an int: a float mtime makes tarfile add a PAX header to every member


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


# .npy headers by (dtype, shape): a shard's arrays share a few shapes, and numpy's header writer
# costs more than the data (about 5 us of np.save's 7 per small array).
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


def _load_npy(data: bytes, key: str, member: str) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # numpy raises ValueError, OSError, EOFError... for damaged data
        raise ShardFormatError(f"not a readable .npy without pickle ({e})", key=key, member=member) from e
    if not isinstance(arr, np.ndarray):
        raise ShardFormatError("expected a single .npy array", key=key, member=member)
    return arr


def decode_sample(d: Mapping[str, Any]) -> ShardSample:
    """Inverse of :func:`encode_sample`. Accepts a WebDataset sample dict (``__url__`` and other
    ``__``-keys are ignored). JPEG bytes are checked for the JPEG signature but not decoded.
    Raises :class:`ShardFormatError` naming the key and member."""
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
        if not isinstance(data, bytes | bytearray | memoryview):
            raise ShardFormatError(f"expected raw bytes, got {type(data).__name__}", key=key, member=member)
        data = bytes(data)
        if member.endswith(IMAGE_EXT):
            if not data.startswith(_JPEG_MAGIC):
                raise ShardFormatError("not JPEG data (missing the FF D8 FF signature)", key=key, member=member)
            images[member[: -len(IMAGE_EXT)]] = data
        elif member in ARRAY_MEMBERS:
            arrays[member] = _load_npy(data, key, member)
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


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class _HashingWriter:
    """A write-only file that hashes and counts what goes through it, so the shard's SHA-256 and
    size are known when the last byte is written (no second read of the file)."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.sha256 = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        self.sha256.update(data)
        self.size += len(data)
        return self._f.write(data)

    def tell(self) -> int:
        return self.size


def _tar_template() -> tarfile.TarInfo:
    """The fixed metadata every member shares (name and size are set per member)."""
    ti = tarfile.TarInfo()
    ti.mtime = _TAR_MTIME
    ti.mode = _TAR_MODE
    ti.uname = ti.gname = _TAR_USER
    return ti


def write_shard(path: str | os.PathLike[str], samples: Iterable[ShardSample], *, name: str | None = None) -> ShardInfo:
    """Write ``samples`` (in the order given) as one tar at ``path``, atomically.

    ``name`` is what the returned :class:`ShardInfo` records (the path relative to the soup folder,
    :func:`shard_name`); it defaults to the file's base name. The same samples give the same bytes.

    The bytes are those of ``webdataset.TarWriter`` with the fixed metadata above (members of a
    sample in sorted name order; tests/test_shards.py compares the two), written through
    ``tarfile`` directly (its archive framing, its end-of-archive padding): no ``BytesIO`` per
    member, and the SHA-256 taken while writing instead of re-reading the file. Member headers come
    from :class:`_Headers`, which splices name and size into a header ``tarfile`` built.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    count = 0
    seen: set[str] = set()
    try:
        with open(tmp, "wb") as f:
            out = _HashingWriter(f)
            # Plain "w" on a file object writes straight to it, the same bytes as TarWriter's "w|" stream.
            tar = tarfile.open(fileobj=out, mode="w")  # type: ignore[call-overload]  # noqa: SIM115
            try:
                headers = _Headers(tar)
                for s in samples:
                    if s.key in seen:
                        raise ValueError(f"write_shard {path}: sample key {s.key!r} appears twice")
                    seen.add(s.key)
                    members = encode_sample(s)
                    del members["__key__"]
                    for member in sorted(members):
                        data = members[member]
                        assert isinstance(data, bytes)
                        _add_member(tar, headers.header(f"{s.key}.{member}", len(data)), data)
                    count += 1
            finally:
                tar.close()  # also on failure, so the tar stream does not write into a closed file later
            f.flush()
            os.fsync(f.fileno())
        if count == 0:
            raise ValueError(f"write_shard {path}: no samples given; an empty shard is a planning error")
        size, digest = out.size, out.sha256.hexdigest()
        assert size == tmp.stat().st_size
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return ShardInfo(name=name if name is not None else path.name, samples=count, bytes=size, sha256=digest)


def _add_member(tar: tarfile.TarFile, header: bytes, data: bytes) -> None:
    """``tar.addfile(ti, io.BytesIO(data))`` without the BytesIO, the TarInfo copy, the chunked copy and
    the member list a writer never reads: the header, the data, the zero padding to the next
    512-byte block."""
    write = tar.fileobj.write
    write(header)
    write(data)
    pad = -len(data) % tarfile.BLOCKSIZE
    if pad:
        write(_ZEROS[:pad])
    tar.offset += len(header) + len(data) + pad


class _Headers:
    """Member headers of one tar: ``tarfile``'s bytes for our fixed metadata, at a tenth of its cost.

    Written by hand because neither ``tarfile`` nor ``webdataset`` (whose ``TarWriter`` wraps it)
    builds a header cheaply: ``TarInfo.tobuf``, which both run per member, costs 15-16 us in Python per
    header, 75-80 us per five-member sample, which was 40% of ``write_shard``'s 0.17 ms per sample
    and the largest cost of the build above its per-image floor after the frames themselves
    (benchmarks/RESULTS.md, Build). A header differs between members only in the name, the size
    and the checksum; so ``tarfile`` builds one header with the fixed fields, and each member's is
    that header with the name (USTAR field 0-99, NUL-padded) and the size (124-135, 11 octal digits
    and NUL) spliced in and the checksum (148-155: the byte sum with the checksum field as spaces,
    6 octal digits, NUL, space) recomputed, as ``tarfile`` formats them. Names that are not short
    ASCII, and sizes of 8 GiB and more, take ``tarfile``'s own path (they need PAX or base-256
    fields); the constructor checks the spliced bytes against ``tarfile``'s once, and
    tests/test_shards.py checks many names and sizes, so the bytes cannot drift from ``tarfile``'s.
    """

    def __init__(self, tar: tarfile.TarFile) -> None:
        self._ti = _tar_template()
        self._args = (tar.format, tar.encoding, tar.errors)
        base = self._tobuf("", 0)
        assert len(base) == tarfile.BLOCKSIZE
        self._mid = base[100:124]  # mode, uid, gid
        self._mtime = base[136:148]
        self._tail = base[156:]  # type, link name, magic, version, user and group names, devices
        self._fixed = sum(self._mid) + sum(self._mtime) + 8 * ord(" ") + sum(self._tail)
        probe = ("000000000_00000.meta.json", 1234)
        assert self.header(*probe) == self._tobuf(*probe), "spliced tar header differs from tarfile's"

    def _tobuf(self, name: str, size: int) -> bytes:
        self._ti.name, self._ti.size = name, size
        return self._ti.tobuf(*self._args)

    def header(self, name: str, size: int) -> bytes:
        raw = name.encode("ascii", errors="replace")
        if len(raw) > 100 or not name.isascii() or not 0 <= size < 8**11:
            return self._tobuf(name, size)
        size_field = b"%011o\0" % size
        chksum = self._fixed + sum(raw) + sum(size_field)
        return b"".join(
            (raw, bytes(100 - len(raw)), self._mid, size_field, self._mtime, b"%06o\0 " % chksum, self._tail)
        )


_ZEROS = bytes(tarfile.BLOCKSIZE)


def read_shard(path: str | os.PathLike[str]) -> Iterator[ShardSample]:
    """The samples of one shard, in stored order; :class:`ShardFormatError` names the shard on bad data."""
    shard = str(path)
    try:
        tf = tarfile.open(shard, mode="r:")  # noqa: SIM115 (closed by the with below; open errors need their own message)
    except (OSError, tarfile.TarError) as e:
        raise ShardFormatError(f"not a readable tar ({e})", shard=shard) from e
    with tf:
        current: dict[str, Any] | None = None
        done: set[str] = set()
        for info in tf:
            if not info.isfile():
                continue
            base = info.name.rsplit("/", 1)[-1]
            if "." not in base:
                raise ShardFormatError("member name has no '.<member>' part", member=info.name, shard=shard)
            key, member = base.split(".", 1)
            extracted = tf.extractfile(info)
            assert extracted is not None  # regular files always extract
            data = extracted.read()
            if current is not None and current["__key__"] != key:
                yield _decode_in(current, shard)
                done.add(current["__key__"])
                current = None
            if current is None:
                if key in done:
                    raise ShardFormatError("members of this sample are not contiguous", key=key, shard=shard)
                current = {"__key__": key}
            if member in current:
                raise ShardFormatError("member appears twice", key=key, member=member, shard=shard)
            current[member] = data
        if current is not None:
            yield _decode_in(current, shard)


def _decode_in(d: Mapping[str, Any], shard: str) -> ShardSample:
    try:
        return decode_sample(d)
    except ShardFormatError as e:
        raise ShardFormatError(e.detail, key=e.key, member=e.member, shard=shard) from e


def verify_shard(path: str | os.PathLike[str], expected: ShardInfo) -> bool:
    """True when ``path`` exists with the expected size and SHA-256 (used to keep finished shards on resume)."""
    p = Path(path)
    try:
        if not p.is_file() or p.stat().st_size != expected.bytes:
            return False
        return sha256_file(p) == expected.sha256
    except OSError:
        return False

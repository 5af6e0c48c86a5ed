"""The RLDS reader's fast parse: a record's ``tf.train.Example`` read with the protobuf library.

    parser, why = fast_parser(reading)   once per (images, keys) reader; None + the reason = use TFDS
    parser.parse(raw)                    {step key: array}, {episode key: array}, or None = use TFDS

``RldsSource`` parses a record with TFDS's ``FeaturesDict.deserialize_example``: that runs
``tf.io.parse_single_example`` and then a reshape and often a cast per feature, each a TensorFlow
op dispatched from Python, costing more per feature and episode than the parse itself.
This module returns what that parse returns (``value.numpy()`` of each feature: same keys in the
same order, dtypes, shapes and values) without TensorFlow, for the feature types whose
serialization it mirrors exactly (TFDS ``example_serializer`` / ``example_parser``):

* ``Tensor``/``Scalar``/``Text`` leaves with ``encoding: none``, a static shape and a plain dtype.
  Integers and bool are stored as ``int64_list`` and cast after the parse (C casts, as NumPy's
  ``astype``: ``!= 0`` for bool, wrap-around for narrow ints); float32 and float64 as
  ``float_list`` (float32 on the wire, float64 cast up after the parse); strings as ``bytes_list``.
* Step fields under the one ``steps`` ``Sequence``: ``FixedLenSequenceFeature(allow_missing)``,
  ``[T, *shape]`` with T = values / prod(shape). Episode fields: ``FixedLenFeature``, exactly
  prod(shape) values.

Anything else (another feature class, an ``encoding``, a dynamic or zero-size shape, a nested
sequence, a default value, an unusual dtype) makes ``fast_parser`` decline the whole reader.
``parse`` declines (returns None) a record it cannot vouch for, and the caller re-parses it with
TFDS, which then gives today's result or today's classified error: a record that does not decode,
that is not in canonical encoding (unknown fields, a feature map key twice, a ``Feature`` with two
lists: TensorFlow's parser and protobuf's disagree on those), a feature that is absent or holds
another list kind, a value count that does not fit the shape, a step field with no values, or step
fields of different lengths. So the fast path never accepts a record TFDS rejects, nor the reverse.

Records on object storage (``records_through_layer``): TensorFlow's record readers read through
TensorFlow's own filesystems (no ``s3://`` in TensorFlow 2.x, and their own credentials for
``gs://``), so a remote TFRecord file is read here, through ``flower_data.fs``, with the framing
and checks TensorFlow's reader applies: length (uint64 LE), masked CRC-32C of the length, payload,
masked CRC-32C of the payload; a mismatch or a cut is a ``TFRecordError``, as a ``DataLossError``
would be locally. Reads are ranged requests that grow (1 MiB, doubling to 16 MiB) while the
reader goes on through the file, so a slice costs a few requests, not one per record.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from flower_data import fs

#: dtype TFDS returns -> the ``tf.train.Feature`` list it is stored in.
_LIST_OF: dict[np.dtype, str] = {
    **{np.dtype(t): "int64_list" for t in ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32")},
    np.dtype("float32"): "float_list",
    np.dtype("float64"): "float_list",
    np.dtype(object): "bytes_list",
}
_TF_DTYPE = {"int64_list": "int64", "float_list": "float32", "bytes_list": "string"}
_F32 = np.dtype("<f4")


class Unsupported(Exception):
    """A feature the fast parse does not mirror exactly: the reader uses TFDS."""


@dataclass(frozen=True)
class Field:
    """One leaf feature as the fast parse reads it."""

    key: str
    """Flattened key as returned (``observation/state``, ``episode_metadata/file_path``)."""
    name: str
    """The ``tf.train.Example`` feature name (``steps/observation/state``)."""
    kind: str
    """``int64_list``, ``float_list`` or ``bytes_list``."""
    dtype: np.dtype
    """The dtype TFDS's parse returns (object for strings)."""
    shape: tuple[int, ...]
    """Per-step shape (step fields) or the shape (episode fields)."""

    @property
    def size(self) -> int:
        return math.prod(self.shape)


def _values(feature: Any, f: Field) -> Any:
    """The feature's values as ``f.dtype`` (1-D), or None when it holds another list kind."""
    if feature.WhichOneof("kind") != f.kind:
        return None
    lst = getattr(feature, f.kind)
    if f.kind == "bytes_list":
        return np.array(list(lst.value), dtype=object)
    if f.kind == "float_list":
        # The packed bytes, not ``np.array(lst.value)``: that goes through Python floats (double)
        # and would quieten a signalling NaN that TensorFlow's parse (a memcpy) keeps bit for bit.
        n = len(lst.value)
        buf = lst.SerializeToString()  # canonical: tag, length varint, then 4n bytes
        arr = np.frombuffer(buf, dtype=_F32, count=n, offset=len(buf) - 4 * n)
        return arr.astype(f.dtype)  # a writable copy, as TFDS's arrays are; float64: cast up
    return np.array(lst.value, dtype=np.int64).astype(f.dtype, copy=False)


class FastParser:
    """Parses records of one reader (its step and episode fields) without TensorFlow."""

    def __init__(self, steps: list[Field], episode: list[Field]) -> None:
        from google.protobuf.message import DecodeError
        from tensorflow.core.example import example_pb2

        self.steps = steps
        self.episode = episode
        self._example = example_pb2.Example
        self._decode_error = DecodeError

    def parse(self, raw: bytes) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]] | None:
        """(step arrays ``[T, *shape]``, episode arrays) as TFDS returns them, or None to let TFDS
        parse this record (see the module docstring)."""
        try:
            ex = self._example.FromString(raw)
        except self._decode_error:
            return None
        # Canonical encoding only: re-encoded without unknown fields, the message must be exactly
        # as long as the record. A duplicate map key or a Feature holding two lists (TensorFlow
        # reads the first, protobuf merges or keeps the last) shrinks it; so do unknown fields.
        ex.DiscardUnknownFields()
        if ex.ByteSize() != len(raw):
            return None
        features = ex.features.feature
        steps: dict[str, np.ndarray] = {}
        length = None
        for f in self.steps:
            if f.name not in features:
                return None  # TFDS: zero-length, then missing_key (or empty_episode)
            values = _values(features[f.name], f)
            if values is None or len(values) == 0 or len(values) % f.size:
                return None
            t = len(values) // f.size
            if length is None:
                length = t
            elif t != length:
                return None  # check_episode's inconsistent_length, via TFDS
            steps[f.key] = values.reshape((t, *f.shape))
        episode: dict[str, np.ndarray] = {}
        for f in self.episode:
            if f.name not in features:
                return None
            values = _values(features[f.name], f)
            if values is None or len(values) != f.size:
                return None
            episode[f.key] = values.reshape(f.shape)
        return steps, episode


def _leaf(feature: Any, key: str, name: str, in_steps: bool, spec: Any) -> Field:
    import tensorflow as tf
    import tensorflow_datasets as tfds

    f = tfds.features
    if type(feature) not in (f.Tensor, f.Scalar, f.Text):
        raise Unsupported(f"{name}: feature {type(feature).__name__}")
    encoding = getattr(feature, "_encoding", None)
    if encoding is None or encoding != f.Encoding.NONE:
        raise Unsupported(f"{name}: encoding {encoding}")
    info = feature.get_serialized_info()
    if not isinstance(info, f.TensorInfo):
        raise Unsupported(f"{name}: serialized as several tensors (dynamic shape)")
    shape = tuple(info.shape)
    if any(not isinstance(d, int) or d <= 0 for d in shape) or shape != tuple(feature.shape):
        raise Unsupported(f"{name}: shape {shape}")
    dtype = np.dtype(info.np_dtype)
    if dtype != np.dtype(feature.np_dtype) or dtype not in _LIST_OF:
        raise Unsupported(f"{name}: dtype {dtype}")
    if info.sequence_rank or info.optional or info.default_value is not None:
        raise Unsupported(f"{name}: sequence rank, optional or default value")
    kind = _LIST_OF[dtype]
    # TFDS's own tf.io parse spec for the key must be the one the fast parse mirrors.
    want = tf.io.FixedLenSequenceFeature if in_steps else tf.io.FixedLenFeature
    if (
        type(spec) is not want
        or tuple(spec.shape) != shape
        or spec.dtype.name != _TF_DTYPE[kind]
        or spec.default_value is not None
        or (in_steps and not spec.allow_missing)
    ):
        raise Unsupported(f"{name}: TFDS parses it as {spec}")
    return Field(key=key, name=name, kind=kind, dtype=dtype, shape=shape)


def fast_parser(reading: Any) -> tuple[FastParser | None, str]:
    """A ``FastParser`` for the reader ``reading`` (a ``FeaturesDict`` of ``steps`` as a ``Sequence``
    plus the episode features, see ``RldsSource._reader``), or None and the reason the fast parse
    does not mirror it. Fields come in the order ``deserialize_example`` returns them: keys sorted
    at each level (TFDS rebuilds its nested dicts through ``tree``, which sorts)."""
    import tensorflow_datasets as tfds

    f = tfds.features
    tf_spec = reading.tf_example_spec
    steps: list[Field] = []
    episode: list[Field] = []

    def walk(feature: Any, key: str, name: str, in_steps: bool) -> None:
        if type(feature) is f.FeaturesDict:
            for k, sub in sorted(feature.items()):
                walk(sub, f"{key}{k}/", f"{name}{k}/", in_steps)
            return
        key, name = key.rstrip("/"), name.rstrip("/")
        if name not in tf_spec:
            raise Unsupported(f"{name}: not in TFDS's parse spec")
        (steps if in_steps else episode).append(_leaf(feature, key, name, in_steps, tf_spec[name]))

    try:
        for k, feature in sorted(reading.items()):
            if k == "steps":
                if type(feature) is not f.Sequence or feature._length is not None:
                    raise Unsupported("steps: not a Sequence of unknown length")
                walk(feature.feature, "", "steps/", True)
            else:
                walk(feature, f"{k}/", f"{k}/", False)
        if not steps:
            raise Unsupported("no step fields to parse")
        if len(tf_spec) != len(steps) + len(episode):
            raise Unsupported(f"TFDS parses keys the fast parse would not: {sorted(tf_spec)}")
    except Unsupported as e:
        return None, str(e)
    except (AttributeError, TypeError) as e:  # a TFDS whose feature classes look otherwise: not mirrored
        return None, f"TFDS features not as expected ({type(e).__name__}: {e})"
    return FastParser(steps, episode), ""


# -- TFRecord files through the filesystem layer ------------------------------------------------------

#: First and largest request of ``records_through_layer`` (bytes); skipping records reads 64 KiB at a time.
_FIRST_READ, _MAX_READ, _SKIP_READ = 1 << 20, 16 << 20, 64 << 10


class TFRecordError(ValueError):
    """A TFRecord file read through the layer is damaged, cut or absent (TensorFlow: DataLossError)."""


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's checksum: CRC-32C, rotated right by 15 bits, plus 0xa282ead8 (mod 2**32)."""
    import google_crc32c  # zarr's own dependency (numcodecs' CRC32C codec)

    crc = int(google_crc32c.value(bytes(data)))
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


class _Ranges:
    """Byte ranges of one open file, each request reading ahead (a growing window while sequential)."""

    def __init__(self, f: IO[bytes], size: int) -> None:
        self.f, self.size = f, size
        self.buf, self.start, self.ahead = b"", 0, _FIRST_READ

    def read(self, offset: int, n: int, *, ahead: int | None = None) -> bytes:
        """Up to ``n`` bytes at ``offset`` (fewer at the end of the file)."""
        end = offset + n
        if not (self.start <= offset and end <= self.start + len(self.buf)):
            want = max(n, self.ahead if ahead is None else ahead)
            if ahead is None:
                self.ahead = min(self.ahead * 2, _MAX_READ)
            self.f.seek(offset)
            self.buf, self.start = self.f.read(max(0, min(want, self.size - offset))), offset
        return self.buf[offset - self.start : end - self.start]


def records_through_layer(location: str, start: int) -> Iterator[bytes]:
    """The serialized records of the TFRecord file at ``location`` (any location of
    ``flower_data.fs``) from record ``start`` on. Records before ``start`` are skipped by reading
    their lengths only; fewer records than ``start`` end the iteration (the caller reports the
    truncation). A damaged or cut record raises ``TFRecordError`` at the ``next`` that meets it;
    so does an absent file; other storage failures (credentials, network) raise ``fs.StorageError``."""
    where = fs.display(location)
    try:
        f = fs.open_input(location)
    except fs.StorageError as e:
        if isinstance(e.__cause__, FileNotFoundError):
            raise TFRecordError(f"{where} does not exist") from None
        raise
    with f:
        size = f.seek(0, 2)
        ranges = _Ranges(f, size)
        offset = 0
        for _ in range(start):
            head = ranges.read(offset, 8, ahead=_SKIP_READ)
            if len(head) < 8:
                return
            offset += 8 + 4 + int.from_bytes(head, "little") + 4
        while offset < size:
            head = ranges.read(offset, 12)
            if len(head) < 12:
                raise TFRecordError(f"truncated record at byte {offset} of {where} (a cut in its length)")
            if masked_crc32c(head[:8]) != int.from_bytes(head[8:], "little"):
                raise TFRecordError(f"corrupted record at byte {offset} of {where} (length CRC mismatch)")
            length = int.from_bytes(head[:8], "little")
            body = ranges.read(offset + 12, length + 4 + 12)  # with the next record's head, if any
            if len(body) < length + 4:
                raise TFRecordError(f"truncated record at byte {offset} of {where} (the file ends inside it)")
            data = body[:length]
            if masked_crc32c(data) != int.from_bytes(body[length : length + 4], "little"):
                raise TFRecordError(f"corrupted record at byte {offset} of {where} (data CRC mismatch)")
            yield data
            offset += 12 + length + 4

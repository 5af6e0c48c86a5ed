"""Reading shards: the one tar reader (:func:`iter_tar`), :func:`read_shard` and :func:`verify_shard`.

:func:`iter_tar` yields a shard's raw samples (``{"__key__": key, "<member>": bytes}``) from any
byte stream: the streaming loader runs it over local files, cached copies and curl pipes, and
:func:`read_shard` runs it (``strict=True``) and decodes every sample with
:func:`~flower_data.shards.format.decode_sample`. Tar damage raises :class:`ShardTarError`, a
:class:`~flower_data.shards.format.ShardFormatError`; :func:`read_shard` names the shard in it, the
loader counts it as ``truncated_tar``.
"""

from __future__ import annotations

import hashlib
import os
import tarfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from flower_data.shards.format import ShardFormatError, ShardInfo, ShardSample, decode_sample

RawSample = dict[str, Any]
"""Tar members of one sample without the key prefix (``"primary.jpg"`` -> bytes), plus ``__key__``
(the key's bytes)."""


class ShardTarError(ShardFormatError, tarfile.ReadError):
    """Tar data that ends early or is damaged (a header checksum, a member cut short, no end-of-archive
    blocks); ``key`` is the sample in hand at the damage, when there is one."""


_ZERO_BLOCK = b"\0" * 512


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    data = stream.read(n)
    if len(data) == n or not data:
        return data
    parts = [data]
    got = len(data)
    while got < n:  # pipes return short reads
        more = stream.read(n - got)
        if not more:
            break
        parts.append(more)
        got += len(more)
    return b"".join(parts)


def _read_member(stream: IO[bytes], size: int, key: bytes | None) -> bytes:
    pad = -size % 512
    data = _read_exact(stream, size + pad)  # one read with the padding (a cut padding is found at the next header)
    if len(data) < size:
        raise _damage(f"tar member ends after {len(data)} of {size} bytes", key)
    return data[:size] if pad else data


def _damage(message: str, key: bytes | None) -> ShardTarError:
    return ShardTarError(message, key=key.decode("utf-8", "replace") if key else None)


def _header_field(block: bytes, a: int, b: int) -> bytes:
    return block[a:b].split(b"\0", 1)[0]


def _header_sum(block: bytes) -> int:
    """The tar checksum of a header: the unsigned sum of its bytes, the checksum field counted as spaces.

    zlib's Adler-32 starts with ``A = 1 + sum(bytes) mod 65521``, which is the exact sum for runs
    of at most 256 bytes (256 * 255 < 65521): three C calls instead of a Python ``sum()`` over the
    block, once per member."""
    return (
        (zlib.adler32(block[:148]) & 0xFFFF)
        + (zlib.adler32(block[156:356]) & 0xFFFF)
        + (zlib.adler32(block[356:512]) & 0xFFFF)
        - 3
        + 8 * 32
    )


def iter_tar(stream: IO[bytes], *, strict: bool = False) -> Iterator[RawSample]:
    """Samples of a WebDataset tar in file order (members grouped by the key before the first dot).

    A small USTAR reader (regular files, GNU long names and pax ``path`` records), written by hand
    because the field's readers all go through ``tarfile`` (webdataset's ``tar_file_iterator`` +
    ``group_by_keys`` too), several times slower per sample (benchmarks/RESULTS.md, Loader). It
    also knows, at damage, whether the sample in hand is complete (``group_by_keys`` cannot).

    A damaged header (checksum), a member that ends early or a cut archive raise
    :class:`ShardTarError`. The sample in hand at the damage is yielded first only when it is
    known complete: the next sample's header was read, or it has every member the shard's previous
    sample had.

    ``strict`` (:func:`read_shard`) also refuses what the format forbids but a reader can step
    over, with a :class:`~flower_data.shards.format.ShardFormatError`: a member name without a
    ``.<member>`` part, a member twice in one sample, a sample whose members are not contiguous.
    Without it (the loader) such a member is kept as it comes (a name without a dot is member
    ``""``; a repeated member's last copy wins; a key seen before starts another sample), and the
    sample decoder refuses what it cannot use.
    """
    state: dict[str, Any] = {"current": None, "members": None}
    try:
        yield from _iter_tar(stream, state, strict)
    except ShardTarError:
        cur, members = state["current"], state["members"]
        if cur is not None and members is not None and set(cur) >= members:
            yield cur
        raise


def _iter_tar(stream: IO[bytes], state: dict[str, Any], strict: bool) -> Iterator[RawSample]:
    current: RawSample | None = None
    current_key = b""  # the key of ``current`` (b"": none)
    long_name: bytes | None = None
    done: set[bytes] = set()  # keys of finished samples (strict only)
    while True:
        block = _read_exact(stream, 512)
        if not block:
            # A tar ends with zero blocks; plain EOF means it was cut, and the group in hand may be partial.
            raise _damage("tar ends without its end-of-archive blocks", current_key)
        if block == _ZERO_BLOCK:
            break
        if len(block) < 512:
            # When the cut header still names a new sample, the one in hand is complete.
            cut_key = _header_field(block, 0, 100).rsplit(b"/", 1)[-1].partition(b".")[0] if len(block) >= 100 else b""
            if current is not None and cut_key and cut_key != current_key:
                state["current"] = None
                yield current
                raise _damage(f"tar header cut after {len(block)} bytes", cut_key)
            raise _damage(f"tar header cut after {len(block)} bytes", current_key)
        try:
            stored = int(_header_field(block, 148, 156).strip(), 8)  # b"" (no checksum) raises too
        except ValueError:
            stored = -1
        if stored != _header_sum(block):
            raise _damage("tar header checksum mismatch", current_key)
        try:
            size = int(_header_field(block, 124, 136).strip() or b"0", 8)
        except ValueError:
            raise _damage("tar header size is not an octal number", current_key) from None
        kind = block[156:157]
        if kind in (b"L", b"x"):  # GNU long name / pax header of the next member
            meta = _read_member(stream, size, current_key)
            if kind == b"L":
                long_name = meta.rstrip(b"\0")
            for rec in meta.split(b"\n") if kind == b"x" else ():
                if b" path=" in rec:
                    long_name = rec.split(b" path=", 1)[1]
            continue
        if kind not in (b"0", b"\0"):  # directories, links, global headers: not sample members
            _read_member(stream, size, current_key)
            long_name = None
            continue
        if long_name is not None:
            name, long_name = long_name, None
        else:
            name = _header_field(block, 0, 100)
            prefix = _header_field(block, 345, 500) if block[257:262] == b"ustar" else b""
            if prefix:
                name = prefix + b"/" + name
        key, dot, member = name.rsplit(b"/", 1)[-1].partition(b".")
        if strict and not dot:
            raise ShardFormatError("member name has no '.<member>' part", member=name.decode("utf-8", "replace"))
        if current is not None and key != current_key:
            state["current"], state["members"] = None, set(current)
            if strict:
                done.add(current_key)
            yield current  # complete: the next sample's header is here
            current, current_key = None, b""
        data = _read_member(stream, size, key)
        if current is None:
            if strict and key in done:
                raise ShardFormatError("members of this sample are not contiguous", key=key.decode("utf-8", "replace"))
            current, current_key = {"__key__": key}, key
            state["current"] = current
        name_s = member.decode()
        if strict and name_s in current:
            raise ShardFormatError("member appears twice", key=key.decode("utf-8", "replace"), member=name_s)
        current[name_s] = data
    if current is not None:
        yield current


def read_shard(path: str | os.PathLike[str]) -> Iterator[ShardSample]:
    """The samples of one shard, in stored order; :class:`~flower_data.shards.format.ShardFormatError`
    (:class:`ShardTarError` for tar damage) names the shard on bad data."""
    shard = str(path)
    try:
        f = open(shard, "rb")  # noqa: SIM115 (closed by the with below; open errors need their own message)
    except OSError as e:
        raise ShardFormatError(f"not a readable tar ({e})", shard=shard) from e
    with f:
        try:
            for raw in iter_tar(f, strict=True):
                yield decode_sample(raw)
        except ShardFormatError as e:
            raise e.in_shard(shard) from e


def sha256_stream(f: IO[bytes]) -> str:
    """Hex SHA-256 of what is left in the open binary file ``f``."""
    h = hashlib.sha256()
    buf = bytearray(1 << 20)
    view = memoryview(buf)
    while n := f.readinto(buf):  # type: ignore[attr-defined]
        h.update(view[:n])
    return h.hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    with open(path, "rb") as f:
        return sha256_stream(f)


def verify_shard(path: str | os.PathLike[str], expected: ShardInfo) -> bool:
    """True when ``path`` exists with the expected size and SHA-256 (used to keep finished shards on resume)."""
    p = Path(path)
    try:
        if not p.is_file() or p.stat().st_size != expected.bytes:
            return False
        return sha256_file(p) == expected.sha256
    except OSError:
        return False

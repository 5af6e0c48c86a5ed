"""Writing a shard: samples in the order given, members of a sample in sorted order, fixed tar metadata.

Every tar header field is fixed (mtime 0, uid/gid 0, fixed user/group names, mode 0444), so the
same samples always give the same bytes. A shard is written under a temporary name in its own
folder and renamed into place: it is either complete or absent. On object storage (a remote
location, ``flower_data.fs``) the same bytes are staged and sent as one upload, with the same
guarantee.
"""

from __future__ import annotations

import hashlib
import os
import tarfile
import tempfile
from collections.abc import Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from typing import IO

from flower_data import fs
from flower_data.shards.format import ShardInfo, ShardSample, encode_sample

# Fixed tar header metadata: with these, a shard's bytes depend on its samples alone.
_TAR_USER = "flower"
_TAR_MODE = 0o444
_TAR_MTIME = 0  # an int: a float mtime makes tarfile add a PAX header to every member


class _HashingWriter:
    """A write-only file that hashes and counts what goes through it, so the shard's SHA-256 and
    size are known when the last byte is written (no second read of the file)."""

    def __init__(self, f: IO[bytes]) -> None:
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
    :func:`~flower_data.shards.format.shard_name`); it defaults to the file's base name. The same
    samples give the same bytes.

    The bytes are those of ``webdataset.TarWriter`` with the fixed metadata above (members of a
    sample in sorted name order; tests/test_shards.py compares the two), written through
    ``tarfile`` directly (its archive framing, its end-of-archive padding): no ``BytesIO`` per
    member, and the SHA-256 taken while writing instead of re-reading the file. Member headers come
    from :class:`_Headers`, which splices name and size into a header ``tarfile`` built.
    """
    where = os.fspath(path)
    with fs.atomic_writer(where) as f:  # rename (locally) or upload (remote) when the block ends; nothing on an error
        out, count = _write_tar(f, samples, where)
    return ShardInfo(
        name=name if name is not None else fs.basename(where),
        samples=count,
        bytes=out.size,
        sha256=out.sha256.hexdigest(),
    )


def write_shards(jobs: Iterable[tuple[str, str, Iterable[ShardSample]]], *, uploads: int = 2) -> list[ShardInfo]:
    """``write_shard(location, samples, name=name)`` for each job in turn, the same bytes. To object
    storage, a shard's upload runs on a background thread while the next shard is assembled (at most
    ``uploads`` in flight, each staged like ``write_shard``'s); it returns once every upload ended,
    and raises the first failure, after the uploads already started have ended."""
    infos: list[ShardInfo] = []
    pending: list[Future[None]] = []
    with ThreadPoolExecutor(max_workers=max(1, uploads), thread_name_prefix="shard-upload") as pool:
        for where, name, samples in jobs:
            if not fs.is_remote(where):
                infos.append(write_shard(where, samples, name=name))
                continue
            _raise_failed(pending)
            while sum(not p.done() for p in pending) >= max(1, uploads):
                wait(pending, return_when=FIRST_COMPLETED)
            buf = tempfile.SpooledTemporaryFile(max_size=fs.SPOOL_BYTES)  # noqa: SIM115 (closed by _send)
            try:
                out, count = _write_tar(buf, samples, where)  # type: ignore[arg-type,unused-ignore]
            except BaseException:
                buf.close()
                raise
            infos.append(ShardInfo(name=name, samples=count, bytes=out.size, sha256=out.sha256.hexdigest()))
            pending.append(pool.submit(_send, where, buf))  # type: ignore[arg-type,unused-ignore]
    _raise_failed(pending)
    return infos


def _send(where: str, buf: IO[bytes]) -> None:
    try:
        buf.seek(0)
        fs.write_stream(where, buf)
    finally:
        buf.close()


def _raise_failed(futures: Sequence[Future[None]]) -> None:
    for f in futures:
        if f.done() and f.exception() is not None:
            f.result()


def _write_tar(f: IO[bytes], samples: Iterable[ShardSample], where: str) -> tuple[_HashingWriter, int]:
    """The tar of ``samples`` written into ``f``: its hashing writer (size, SHA-256) and sample count.
    Raises ``ValueError`` on a repeated key or no sample at all (the caller then writes nothing)."""
    count = 0
    seen: set[str] = set()
    out = _HashingWriter(f)
    # Plain "w" on a file object writes straight to it, the same bytes as TarWriter's "w|" stream.
    tar = tarfile.open(fileobj=out, mode="w")  # type: ignore[call-overload]  # noqa: SIM115
    try:
        headers = _Headers(tar)
        for s in samples:
            if s.key in seen:
                raise ValueError(f"write_shard {where}: sample key {s.key!r} appears twice")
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
    if count == 0:
        raise ValueError(f"write_shard {where}: no samples given; an empty shard is a planning error")
    return out, count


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
    """Member headers of one tar: ``tarfile``'s bytes for our fixed metadata, without ``tarfile``'s cost.

    Written by hand because neither ``tarfile`` nor ``webdataset`` (whose ``TarWriter`` wraps it)
    builds a header cheaply: both run ``TarInfo.tobuf`` in Python per member, which was the largest
    cost of ``write_shard`` (benchmarks/RESULTS.md, Build). A header differs between members only in
    the name, the size and the checksum; so ``tarfile`` builds one header with the fixed fields, and
    each member's is that header with the name (USTAR field 0-99, NUL-padded) and the size (124-135,
    11 octal digits and NUL) spliced in and the checksum (148-155: the byte sum with the checksum
    field as spaces, 6 octal digits, NUL, space) recomputed, as ``tarfile`` formats them. Names that
    are not short ASCII, and sizes of 8 GiB and more, take ``tarfile``'s own path (they need PAX or
    base-256 fields); the constructor checks the spliced bytes against ``tarfile``'s once, and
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

"""Reading raw samples (member name -> bytes) out of shards, local or remote, with fault handling.

Nothing here decodes a sample: a reader hands back the tar members of consecutive samples of one
shard. Faults become :class:`Missing` markers with a reason instead of exceptions, so a stream can
count them and go on:

* ``missing_shard``: a local shard file that does not exist or cannot be opened;
* ``http_error``: a remote shard that failed to download after ``retries`` attempts;
* ``truncated_tar``: a shard whose tar data ends early or is damaged (every sample from the
  damage to the shard's end, as the index counts them, is missing).

Remote shards (http/https) are read with ``curl`` through ``webdataset.gopen.Pipe`` (webdataset's
own opener, with our retry policy instead of its 30 fixed retries). With a ``cache_dir`` a remote
shard is downloaded whole, checked against the index's size and SHA-256, renamed into the cache
and read from there; the cache is kept under ``cache_limit_bytes`` by evicting the least recently
used shards.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tarfile
import time
import uuid
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from webdataset.gopen import Pipe

log = logging.getLogger("flower_data.streaming")

RawSample = dict[str, bytes]
"""Tar members of one sample without the key prefix (``"primary.jpg"`` -> bytes), plus ``__key__``."""


@dataclass(frozen=True, kw_only=True)
class Missing:
    """A sample slot that could not be read."""

    reason: str
    """``missing_shard``, ``http_error`` or ``truncated_tar``."""


@dataclass(frozen=True, kw_only=True)
class ShardRef:
    """Where a shard is and what the index says about it."""

    url: str
    """Local path or http(s) URL."""
    samples: int
    """Sample count from the index."""
    bytes: int
    """File size from the index."""
    sha256: str
    """SHA-256 from the index."""
    cache_name: str
    """Relative path inside a cache folder (the shard's name in the index)."""


def is_remote(url: str) -> bool:
    return url.startswith(("http://", "https://"))


def _curl(url: str) -> IO[bytes]:
    # -f turns HTTP errors into a failing exit status, which Pipe raises as an IOError on read.
    return Pipe(["curl", "--connect-timeout", "10", "-f", "-s", "-L", url], mode="rb", ignore_status=[141, 23])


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


def _read_member(stream: IO[bytes], size: int) -> bytes:
    pad = -size % 512
    data = _read_exact(stream, size + pad)  # one read with the padding (a cut padding is found at the next header)
    if len(data) < size:
        raise tarfile.ReadError(f"tar member ends after {len(data)} of {size} bytes")
    return data[:size] if pad else data


def _header_field(block: bytes, a: int, b: int) -> bytes:
    return block[a:b].split(b"\0", 1)[0]


def _header_sum(block: bytes) -> int:
    """The tar checksum of a header: the unsigned sum of its bytes, the checksum field counted as spaces.

    zlib's Adler-32 starts with ``A = 1 + sum(bytes) mod 65521``, which is the exact sum for runs
    of at most 256 bytes (256 * 255 < 65521); three C calls cost a fifth of ``sum()`` over the
    block, which was a third of the reader's time (a header per member)."""
    return (
        (zlib.adler32(block[:148]) & 0xFFFF)
        + (zlib.adler32(block[156:356]) & 0xFFFF)
        + (zlib.adler32(block[356:512]) & 0xFFFF)
        - 3
        + 8 * 32
    )


def iter_tar(stream: IO[bytes]) -> Iterator[RawSample]:
    """Samples of a WebDataset tar in file order (members grouped by the key before the first dot).

    A small USTAR reader (regular files, GNU long names and pax ``path`` records), written by hand
    because the field's readers all go through ``tarfile``: webdataset's ``tar_file_iterator`` +
    ``group_by_keys`` take 140 us of CPU per sample on the build job's shards (five members), this
    reader 16 us; swapped into the loader, webdataset's iteration raised the whole per-sample cost
    from 358 to 534 us (1.5x; with the earlier shards' per-member pax headers 421 to 673 us;
    benchmarks/RESULTS.md, Loader).
    It also knows, at damage, whether the sample in hand is complete (``group_by_keys`` cannot).

    A damaged header (checksum), a member that ends early or a cut archive raise
    :class:`tarfile.ReadError`. The sample in hand at the damage is yielded first only when it is
    known complete: the next sample's header was read, or it has every member the shard's previous
    sample had.
    """
    state: dict[str, Any] = {"current": None, "members": None}
    try:
        yield from _iter_tar(stream, state)
    except tarfile.ReadError:
        cur, members = state["current"], state["members"]
        if cur is not None and members is not None and set(cur) >= members:
            yield cur
        raise


def _iter_tar(stream: IO[bytes], state: dict[str, Any]) -> Iterator[RawSample]:
    current: RawSample | None = None
    current_key = b""
    long_name: bytes | None = None
    while True:
        block = _read_exact(stream, 512)
        if not block:
            # A tar ends with zero blocks; plain EOF means it was cut, and the group in hand may be partial.
            raise tarfile.ReadError("tar ends without its end-of-archive blocks")
        if block == _ZERO_BLOCK:
            break
        if len(block) < 512:
            # When the cut header still names a new sample, the one in hand is complete.
            cut_key = _header_field(block, 0, 100).rsplit(b"/", 1)[-1].partition(b".")[0] if len(block) >= 100 else b""
            if current is not None and cut_key and cut_key != current_key:
                state["current"] = None
                yield current
            raise tarfile.ReadError(f"tar header cut after {len(block)} bytes")
        stored = _header_field(block, 148, 156).strip()
        if not stored or int(stored, 8) != _header_sum(block):
            raise tarfile.ReadError("tar header checksum mismatch")
        size = int(_header_field(block, 124, 136).strip() or b"0", 8)
        kind = block[156:157]
        if kind in (b"L", b"x"):  # GNU long name / pax header of the next member
            meta = _read_member(stream, size)
            if kind == b"L":
                long_name = meta.rstrip(b"\0")
            for rec in meta.split(b"\n") if kind == b"x" else ():
                if b" path=" in rec:
                    long_name = rec.split(b" path=", 1)[1]
            continue
        if kind not in (b"0", b"\0"):  # directories, links, global headers: not sample members
            _read_member(stream, size)
            long_name = None
            continue
        if long_name is not None:
            name, long_name = long_name, None
        else:
            name = _header_field(block, 0, 100)
            prefix = _header_field(block, 345, 500) if block[257:262] == b"ustar" else b""
            if prefix:
                name = prefix + b"/" + name
        key, _, member = name.rsplit(b"/", 1)[-1].partition(b".")
        if current is not None and key != current_key:
            state["current"], state["members"] = None, set(current)
            yield current  # complete: the next sample's header is here
            current = None
        data = _read_member(stream, size)
        if current is None:
            current, current_key = {"__key__": key}, key
            state["current"] = current
        current[member.decode()] = data
    if current is not None:
        yield current


class ShardCache:
    """A folder of whole downloaded shards, kept under a size limit (least recently used out)."""

    def __init__(self, root: str, limit_bytes: int | None):
        self.root = Path(root)
        self.limit_bytes = limit_bytes
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, ref: ShardRef) -> Path:
        return self.root.joinpath(*ref.cache_name.split("/"))

    def fetch(self, ref: ShardRef, opener: Callable[[str], IO[bytes]]) -> Path:
        """The cached copy of ``ref``, downloading and verifying it first if needed."""
        target = self.path(ref)
        if target.is_file() and target.stat().st_size == ref.bytes:
            os.utime(target)  # mark as recently used
            return target
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.part"
        h = hashlib.sha256()
        try:
            with opener(ref.url) as src, open(tmp, "wb") as dst:
                while block := src.read(1 << 20):
                    h.update(block)
                    dst.write(block)
            size = tmp.stat().st_size
            if size != ref.bytes or (ref.sha256 and h.hexdigest() != ref.sha256):
                raise OSError(
                    f"{ref.url}: downloaded {size} bytes with sha256 {h.hexdigest()[:12]}..., index says "
                    f"{ref.bytes} bytes, {ref.sha256[:12]}..."
                )
            os.replace(tmp, target)
        finally:
            if tmp.exists():
                tmp.unlink()
        self.evict(keep=target)
        return target

    def evict(self, keep: Path) -> None:
        if self.limit_bytes is None:
            return
        files = [p for p in self.root.rglob("*.tar") if p.is_file()]
        total = sum(p.stat().st_size for p in files)
        for p in sorted(files, key=lambda p: p.stat().st_mtime):
            if total <= self.limit_bytes:
                break
            if p == keep:
                continue
            try:
                size = p.stat().st_size
                p.unlink()  # a reader that has it open keeps reading (POSIX)
                total -= size
            except FileNotFoundError:
                pass  # another worker evicted it first


class ShardReader:
    """Reads runs of consecutive samples of shards, reusing the open stream when runs follow on."""

    def __init__(
        self,
        *,
        cache: ShardCache | None = None,
        retries: int = 3,
        retry_delay: float = 0.5,
        opener: Callable[[str], IO[bytes]] | None = None,
    ):
        self.cache = cache
        self.retries = retries
        self.retry_delay = retry_delay
        self._remote_opener = opener or _curl
        self._open: tuple[str, int, Iterator[RawSample], IO[bytes]] | None = None  # url, next index, samples, file
        self.opened = 0  # number of times a shard stream was opened (tests check the reuse)

    def close(self) -> None:
        if self._open is not None:
            with contextlib.suppress(OSError):
                self._open[3].close()
            self._open = None

    def _start(self, ref: ShardRef, index: int) -> tuple[Iterator[RawSample], IO[bytes]]:
        if is_remote(ref.url) and self.cache is None:
            f: IO[bytes] = self._remote_opener(ref.url)
        else:
            path = self.cache.fetch(ref, self._remote_opener) if is_remote(ref.url) and self.cache else Path(ref.url)
            f = open(path, "rb")  # noqa: SIM115 (held open across calls; closed in close())
        self.opened += 1
        it = iter_tar(f)
        for _ in range(index):  # skip without decoding
            next(it)
        return it, f

    def read(self, ref: ShardRef, start: int, stop: int) -> tuple[list[RawSample | Missing], str | None]:
        """Samples ``start .. stop-1`` of one shard and the fault message, if any (for a warning)."""
        out: list[RawSample | Missing] = []
        attempts = self.retries if is_remote(ref.url) else 1
        error: str | None = None
        reason = "truncated_tar"
        for attempt in range(attempts):
            index = start + len(out)
            try:
                if self._open is not None and self._open[0] == ref.url and self._open[1] == index:
                    it, f = self._open[2], self._open[3]
                else:
                    self.close()
                    it, f = self._start(ref, index)
                self._open = (ref.url, index, it, f)
                while len(out) < stop - start:
                    out.append(next(it))
                    self._open = (ref.url, start + len(out), it, f)
                if error is not None:
                    log.info("%s; succeeded on attempt %d", error, attempt + 1)
                return out, None
            except FileNotFoundError as e:
                self.close()
                reason, error = "missing_shard", f"{ref.url}: shard file missing ({e.strerror})"
                break
            except StopIteration:
                self.close()
                reason, error = "truncated_tar", f"{ref.url}: ends after {start + len(out)} of {ref.samples} samples"
                if not is_remote(ref.url):
                    break
            except (tarfile.TarError, EOFError) as e:
                self.close()
                reason, error = "truncated_tar", f"{ref.url}: damaged tar after sample {start + len(out)} ({e})"
                if not is_remote(ref.url):
                    break
            except OSError as e:
                self.close()
                remote = is_remote(ref.url)
                reason = "http_error" if remote else "missing_shard"
                error = f"{ref.url}: {'download' if remote else 'open'} failed ({e})"
                if not remote:
                    break
            if attempt + 1 < attempts:
                time.sleep(self.retry_delay * 2**attempt)
        out.extend(Missing(reason=reason) for _ in range(stop - start - len(out)))
        return out, error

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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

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


def iter_tar(stream: IO[bytes]) -> Iterator[RawSample]:
    """Samples of a WebDataset tar in file order; a partial sample at a damaged end is dropped."""
    with tarfile.open(fileobj=stream, mode="r|") as tf:
        current: RawSample | None = None
        for info in tf:
            if not info.isfile():
                continue
            base = info.name.rsplit("/", 1)[-1]
            key, _, member = base.partition(".")
            f = tf.extractfile(info)
            assert f is not None
            data = f.read()
            if len(data) != info.size:
                raise tarfile.ReadError(f"member {info.name} ends after {len(data)} of {info.size} bytes")
            if current is not None and current["__key__"] != key.encode():
                yield current
                current = None
            if current is None:
                current = {"__key__": key.encode()}
            current[member] = data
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

    def size(self) -> int:
        return sum(p.stat().st_size for p in self.root.rglob("*.tar") if p.is_file())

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

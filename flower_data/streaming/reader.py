"""The shard source: raw samples of shard runs, local, cached or remote (curl), with fault handling.

Nothing here decodes a sample: a reader hands back the tar members of consecutive samples of one
shard, as :func:`flower_data.shards.iter_tar` (the format's one tar reader) parses them. Faults
become :class:`Missing` markers with a reason instead of exceptions, so a stream can count them and
go on:

* ``missing_shard``: a local shard file that does not exist or cannot be opened;
* ``connection_error``: a remote shard whose server could not be reached (refused, name not
  resolved), timed out or stalled (below ``STALL_BYTES_PER_S`` for ``stall_timeout_s``), after
  ``retries`` attempts;
* ``http_error``: a remote shard that failed otherwise (an HTTP error status) after ``retries``
  attempts;
* ``checksum_mismatch``: a shard whose bytes are not the ones the index's size and SHA-256 name;
* ``truncated_tar``: a shard whose tar data ends early or is damaged (every sample from the
  damage to the shard's end, as the index counts them, is missing).

Verification (``verify=True``, the default; an index entry without a SHA-256 is not checked):

* a local shard is hashed whole when a process first opens it, before any of its samples is
  read; the verdict is remembered per (file, size, mtime), so later epochs pay nothing;
* a cached remote shard is hashed as it downloads (always) and a cache hit once per process; a
  bad cached copy is deleted and downloaded again. Cache entries are named by the SHA-256
  (``<cache>/<sha[:2]>/<sha>.tar``), so two soups never share a copy unless their bytes agree;
* an uncached remote shard is hashed while it streams. Its samples are handed on as they arrive,
  so a mismatch is known only at the shard's end: the samples of that last read (one window's
  piece) become ``checksum_mismatch``, and so does every later read of the shard in this process
  (it is not downloaded again); samples of earlier windows were already used. A stream that stops
  before a shard's end (its slice ends inside the shard) cannot check it. Use a cache for
  verification before use.

Remote shards (http/https) are read with ``curl`` (:class:`CurlStream`). With a ``cache_dir`` a
remote shard is downloaded whole, checked, renamed into the cache and read from there; the cache
is kept under ``cache_limit_bytes`` by evicting the least recently used shards.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import select
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from flower_data.shards import RawSample, ShardTarError, iter_tar, sha256_stream
from flower_data.skip_reasons import SkipReason

log = logging.getLogger("flower_data.streaming")

STALL_BYTES_PER_S = 1024
"""A remote read slower than this for ``stall_timeout_s`` seconds is aborted (curl ``--speed-limit``)."""
CONNECT_TIMEOUT_S = 10
"""curl ``--connect-timeout``."""
# curl exit codes of a server that could not be reached or stopped answering: proxy or host not
# resolved (5, 6), connection refused (7), partial transfer (18), timeout or stall (28), TLS
# handshake (35), empty reply (52), send or receive failure (55, 56). The rest (22: HTTP >= 400) is http_error.
_CONNECTION_EXITS = frozenset({5, 6, 7, 18, 28, 35, 52, 55, 56})


@dataclass(frozen=True, kw_only=True)
class Missing:
    """A sample slot that could not be read."""

    reason: SkipReason
    """``missing_shard``, ``connection_error``, ``http_error``, ``checksum_mismatch`` or ``truncated_tar``."""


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
    """SHA-256 from the index ("" = unknown: not verified, not cacheable)."""
    cache_name: str
    """The shard's name in the index."""


class ReadFault(OSError):
    """A shard read that failed for a known reason (``reason`` is the stats counter)."""

    def __init__(self, message: str, reason: SkipReason):
        super().__init__(message)
        self.reason = reason


def is_remote(url: str) -> bool:
    return url.startswith(("http://", "https://"))


class CurlStream:
    """curl's output as a byte stream; a failed transfer raises :class:`ReadFault`
    (``connection_error`` or ``http_error``, from curl's exit status) on the read that reaches its end.

    Every transfer is bounded: curl's ``--connect-timeout``, ``--speed-limit``/``--speed-time``
    (a trickle below ``STALL_BYTES_PER_S``; curl averages over its last ~5 s, so after a burst it
    notices late), and here a read that waits ``stall_timeout_s`` for a single byte kills curl (a
    server that sent part of a shard and went silent). Not webdataset's ``gopen.Pipe``: it decides
    failure by polling curl after each read, and when the output ends before curl has exited (a
    refused connection: no bytes, exit 7 a moment later) the read looks like an empty tar.
    """

    def __init__(self, url: str, *, stall_timeout_s: int = 30, connect_timeout_s: int = CONNECT_TIMEOUT_S):
        self.url = url
        self.stall_timeout_s = stall_timeout_s
        cmd = ["curl", "-f", "-sS", "-L", "-N", "--connect-timeout", str(connect_timeout_s)]
        cmd += ["--speed-limit", str(STALL_BYTES_PER_S), "--speed-time", str(stall_timeout_s), url]
        # stderr: curl's one-line reason (-S), read only after it exited, so the pipe cannot fill.
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
        self._fd = self._proc.stdout.fileno()  # type: ignore[union-attr]
        self._buf = bytearray()  # deleting from its front is cheap (CPython moves a start offset)
        self._eof = False

    def read(self, n: int = -1) -> bytes:
        while not self._eof and (n < 0 or len(self._buf) < n):
            self._fill()
        k = len(self._buf) if n < 0 else min(n, len(self._buf))
        data = bytes(self._buf[:k])
        del self._buf[:k]
        return data

    def _fill(self) -> None:
        ready, _, _ = select.select([self._fd], [], [], self.stall_timeout_s)
        if not ready:
            self._proc.kill()
            raise ReadFault(
                f"{self.url}: no data for {self.stall_timeout_s} s, gave up (stalled)", SkipReason.CONNECTION_ERROR
            )
        chunk = os.read(self._fd, 1 << 16)
        if chunk:
            self._buf += chunk
            return
        self._eof = True
        status = self._proc.wait()  # the output ended: curl's exit status says how the transfer went
        if status != 0:
            err = self._proc.stderr.read() if self._proc.stderr else b""
            msg = err.decode("utf-8", "replace").strip() or "curl failed"
            reason = SkipReason.CONNECTION_ERROR if status in _CONNECTION_EXITS else SkipReason.HTTP_ERROR
            raise ReadFault(f"{self.url}: {msg} (curl exit {status})", reason)

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()  # closed before the end: the rest is not wanted
        self._proc.wait()
        for pipe in (self._proc.stdout, self._proc.stderr):
            if pipe is not None:
                pipe.close()

    def __enter__(self) -> CurlStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_curl(url: str, *, stall_timeout_s: int = 30) -> IO[bytes]:
    """The default opener of remote shards."""
    return CurlStream(url, stall_timeout_s=stall_timeout_s)  # type: ignore[return-value]


class _HashingStream:
    """A stream that hashes what is read through it (an uncached remote shard)."""

    def __init__(self, f: IO[bytes]):
        self.f = f
        self.sha256 = hashlib.sha256()
        self.size = 0

    def read(self, n: int = -1) -> bytes:
        data = self.f.read(n)
        self.sha256.update(data)
        self.size += len(data)
        return data

    def finish(self) -> tuple[int, str]:
        """Read what is left (the tar's end-of-archive padding) and return (size, SHA-256)."""
        while self.read(1 << 16):
            pass
        return self.size, self.sha256.hexdigest()

    def close(self) -> None:
        self.f.close()


def _mismatch(ref: ShardRef, size: int, digest: str | None) -> ReadFault:
    got = f"{size} bytes" + (f", sha256 {digest[:12]}..." if digest else "")
    return ReadFault(
        f"{ref.url}: not the shard the soup index names (got {got}; index: {ref.bytes} bytes, "
        f"sha256 {ref.sha256[:12]}...)",
        SkipReason.CHECKSUM_MISMATCH,
    )


# SHA-256 of the files this process hashed, by (path, device, inode, size[, mtime_ns]): a file is
# hashed again only when it was replaced or rewritten. Cache entries leave the mtime out (it marks
# their last use; they change only by an atomic rename, which gives a new inode).
_file_digests: dict[tuple[Any, ...], str] = {}
# Uncached remote shards found not to match in this process: (url, sha256); not read again.
_bad_streams: set[tuple[str, str]] = set()


def _file_key(path: str, st: os.stat_result, *, mtime: bool) -> tuple[Any, ...]:
    return (path, st.st_dev, st.st_ino, st.st_size) + ((st.st_mtime_ns,) if mtime else ())


def verify_file(f: IO[bytes], path: str, ref: ShardRef, *, mtime: bool = True) -> None:
    """Raise a ``checksum_mismatch`` :class:`ReadFault` unless the open file ``f`` (at ``path``) has
    the index's size and SHA-256; hashed once per process per file version. Leaves ``f`` at its start."""
    if not ref.sha256:
        return
    st = os.fstat(f.fileno())
    if st.st_size != ref.bytes:
        raise _mismatch(ref, st.st_size, None)
    key = _file_key(path, st, mtime=mtime)
    digest = _file_digests.get(key)
    if digest is None:
        digest = _file_digests[key] = sha256_stream(f)
        f.seek(0)
    if digest != ref.sha256:
        raise _mismatch(ref, st.st_size, digest)


class ShardCache:
    """A folder of whole downloaded shards named by their SHA-256, kept under a size limit (least
    recently used out)."""

    def __init__(self, root: str, limit_bytes: int | None):
        self.root = Path(root)
        self.limit_bytes = limit_bytes
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, ref: ShardRef) -> Path:
        """``<root>/<sha256[:2]>/<sha256>.tar``: content-addressed, so builds that reuse shard names
        (another seed, new statistics: same names, often the same sizes) never share an entry."""
        if not ref.sha256:
            raise ValueError(f"{ref.url}: the index gives no sha256; a shard cache needs it to name the copy")
        return self.root / ref.sha256[:2] / f"{ref.sha256}.tar"

    def fetch(self, ref: ShardRef, opener: Callable[[str], IO[bytes]], *, verify: bool = True) -> Path:
        """The cached copy of ``ref``, downloading it first if needed. A download is always checked
        against the index's size and SHA-256; with ``verify`` a copy already there is hashed once per
        process, and a bad one is replaced."""
        target = self.path(ref)
        if target.is_file():
            try:
                if verify:
                    with open(target, "rb") as f:
                        verify_file(f, str(target), ref, mtime=False)
                os.utime(target)  # mark as recently used
                return target
            except ReadFault as e:
                log.warning(
                    "%s: cached copy %s does not match the index (%s); downloading it again", ref.url, target, e
                )
                with contextlib.suppress(FileNotFoundError):
                    target.unlink()
            except FileNotFoundError:
                pass  # evicted by another worker just now
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.parent / f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.part"
        h = hashlib.sha256()
        try:
            with opener(ref.url) as src, open(tmp, "wb") as dst:
                while block := src.read(1 << 20):
                    h.update(block)
                    dst.write(block)
            size = tmp.stat().st_size
            if size != ref.bytes or h.hexdigest() != ref.sha256:
                raise _mismatch(ref, size, h.hexdigest())
            os.replace(tmp, target)
        finally:
            if tmp.exists():
                tmp.unlink()
        with contextlib.suppress(FileNotFoundError):
            _file_digests[_file_key(str(target), target.stat(), mtime=False)] = ref.sha256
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
        verify: bool = True,
        stall_timeout_s: int = 30,
    ):
        self.cache = cache
        self.retries = retries
        self.retry_delay = retry_delay
        self.verify = verify
        self._remote_opener = opener or (lambda url: open_curl(url, stall_timeout_s=stall_timeout_s))
        self._open: tuple[str, int, Iterator[RawSample], IO[bytes]] | None = None  # url, next index, samples, file
        self.opened = 0  # number of times a shard stream was opened (tests check the reuse)

    def close(self) -> None:
        if self._open is not None:
            with contextlib.suppress(OSError):
                self._open[3].close()
            self._open = None

    def _start(self, ref: ShardRef, index: int) -> tuple[Iterator[RawSample], IO[bytes]]:
        f: IO[bytes]
        if not is_remote(ref.url):
            f = open(ref.url, "rb")  # noqa: SIM115 (held open across calls; closed in close())
            if self.verify:
                try:
                    verify_file(f, ref.url, ref)  # before any sample of it is handed on
                except BaseException:
                    f.close()
                    raise
        elif self.cache is not None:
            f = open(self.cache.fetch(ref, self._remote_opener, verify=self.verify), "rb")  # noqa: SIM115
        else:
            f = self._remote_opener(ref.url)
            if self.verify and ref.sha256:
                f = _HashingStream(f)  # type: ignore[assignment]  # checked at the shard's end
        self.opened += 1
        it = iter_tar(f)
        for _ in range(index):  # skip without decoding
            next(it)
        return it, f

    def _check_end(self, ref: ShardRef, f: IO[bytes]) -> None:
        """At a streamed shard's last sample: the rest of its bytes against the index."""
        if isinstance(f, _HashingStream):
            size, digest = f.finish()
            if size != ref.bytes or digest != ref.sha256:
                _bad_streams.add((ref.url, ref.sha256))
                raise _mismatch(ref, size, digest)

    def read(self, ref: ShardRef, start: int, stop: int) -> tuple[list[RawSample | Missing], str | None]:
        """Samples ``start .. stop-1`` of one shard and the fault message, if any (for a warning)."""
        out: list[RawSample | Missing] = []
        if self.verify and (ref.url, ref.sha256) in _bad_streams:
            msg = f"{ref.url}: did not match the index's sha256 when streamed earlier; skipped"
            return [Missing(reason=SkipReason.CHECKSUM_MISMATCH) for _ in range(stop - start)], msg
        attempts = self.retries if is_remote(ref.url) else 1
        error: str | None = None
        reason = SkipReason.TRUNCATED_TAR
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
                if stop == ref.samples:
                    self._check_end(ref, f)
                if error is not None:
                    log.info("%s; succeeded on attempt %d", error, attempt + 1)
                return out, None
            except FileNotFoundError as e:
                self.close()
                reason, error = SkipReason.MISSING_SHARD, f"{ref.url}: shard file missing ({e.strerror})"
                break
            except StopIteration:
                self.close()
                reason = SkipReason.TRUNCATED_TAR
                error = f"{ref.url}: ends after {start + len(out)} of {ref.samples} samples"
                if not is_remote(ref.url):
                    break
            except (ShardTarError, EOFError) as e:
                self.close()
                reason = SkipReason.TRUNCATED_TAR
                error = f"{ref.url}: damaged tar after sample {start + len(out)} ({e})"
                if not is_remote(ref.url):
                    break
            except ReadFault as e:
                self.close()
                reason, error = e.reason, str(e)
                if e.reason == SkipReason.CHECKSUM_MISMATCH:
                    out.clear()  # none of this read is handed on
                    if (ref.url, ref.sha256) in _bad_streams:  # streamed: known at its end, not read again
                        error += f"; its samples before {start} were handed on unverified" if start else ""
                        break
                if not is_remote(ref.url):
                    break
            except OSError as e:
                self.close()
                remote = is_remote(ref.url)
                reason = SkipReason.HTTP_ERROR if remote else SkipReason.MISSING_SHARD
                error = f"{ref.url}: {'download' if remote else 'open'} failed ({e})"
                if not remote:
                    break
            if attempt + 1 < attempts:
                time.sleep(self.retry_delay * 2**attempt)
        out.extend(Missing(reason=reason) for _ in range(stop - start - len(out)))
        return out, error

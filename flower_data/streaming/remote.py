"""Remote shard streams: http(s) through ``curl`` (:class:`CurlStream`), object stores (``s3://``,
``gs://``, ``hf://``) through :mod:`flower_data.fs` (:class:`ObjectStream`). Every read is bounded
in time, and a failed one raises :class:`ReadFault` with the loader's skip reason:

* ``connection_error``: the server could not be reached (refused, name not resolved), timed out,
  dropped the connection or stalled;
* ``missing_shard``: the store answered that the object (or its bucket) does not exist;
* ``http_error``: any other answer of the server (an HTTP error status; on an object store access
  denied, bad credentials, a 5xx).

An object is read in ranged requests of ``OBJECT_CHUNK_BYTES``, up to ``OBJECT_READ_AHEAD`` of them
in flight (each in its own daemon thread: pyarrow releases the GIL while it waits, so the network
overlaps decoding). A read that waits ``stall_timeout_s`` for the next piece (or for the object to
open) gives the stream up; the thread it leaves behind ends with pyarrow's own request timeout
(``flower_data.fs.S3_REQUEST_TIMEOUT_S``). pyarrow's S3 client retries each request itself
(``flower_data.fs.S3_RETRY_ATTEMPTS``); the loader's ``retries`` come on top.
"""

from __future__ import annotations

import contextlib
import os
import select
import subprocess
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import IO, Any

from flower_data import fs
from flower_data.skip_reasons import SkipReason

STALL_BYTES_PER_S = 1024
"""A remote read slower than this for ``stall_timeout_s`` seconds is aborted (curl ``--speed-limit``)."""
CONNECT_TIMEOUT_S = 10
"""curl ``--connect-timeout``."""
OBJECT_CHUNK_BYTES = 1 << 20
"""Bytes per ranged request of an object-store shard."""
OBJECT_READ_AHEAD = 4
"""Ranged requests of one object-store shard in flight at a time."""
# curl exit codes of a server that could not be reached or stopped answering: proxy or host not
# resolved (5, 6), connection refused (7), partial transfer (18), timeout or stall (28), TLS
# handshake (35), empty reply (52), send or receive failure (55, 56). The rest (22: HTTP >= 400) is http_error.
_CONNECTION_EXITS = frozenset({5, 6, 7, 18, 28, 35, 52, 55, 56})
# What pyarrow's S3 and GCS clients say when the server could not be reached or timed out (the AWS
# SDK's NETWORK_CONNECTION with a curl code, REQUEST_TIMEOUT; gRPC/REST UNAVAILABLE, DEADLINE_EXCEEDED).
_CONNECTION_MARKERS = (
    "network_connection",
    "curlcode",
    "could not connect",
    "couldn't connect",
    "connection refused",
    "connection reset",
    "connection aborted",
    "request_timeout",
    "timed out",
    "status(unavailable",
    "deadline_exceeded",
)


class ReadFault(OSError):
    """A shard read that failed for a known reason (``reason`` is the stats counter)."""

    def __init__(self, message: str, reason: SkipReason):
        super().__init__(message)
        self.reason = reason


def is_remote(url: str) -> bool:
    """Any location with a scheme but ``file://`` (http(s), s3, gs, hf): read with retries."""
    return fs.is_remote(url)


def storage_fault(url: str, e: BaseException) -> ReadFault:
    """The :class:`ReadFault` for an error of the filesystem layer while reading ``url``."""
    if isinstance(e, ReadFault):
        return e
    chain: list[BaseException] = [e]
    while chain[-1].__cause__ is not None and len(chain) < 5:
        chain.append(chain[-1].__cause__)  # StorageError wraps pyarrow's error
    text = " ".join(str(x) for x in chain).lower()
    if any(isinstance(x, FileNotFoundError) for x in chain) or "nosuchkey" in text or "nosuchbucket" in text:
        reason = SkipReason.MISSING_SHARD
    elif any(isinstance(x, (ConnectionError, TimeoutError)) for x in chain) or any(
        m in text for m in _CONNECTION_MARKERS
    ):
        reason = SkipReason.CONNECTION_ERROR
    else:
        reason = SkipReason.HTTP_ERROR
    msg = str(e) if isinstance(e, fs.StorageError) else f"cannot read {fs.display(url)}: {e}"
    return ReadFault(msg, reason)


class _PulledStream:
    """A read-only byte stream that a subclass's ``_fill`` feeds, a piece at a time, into ``_buf``
    (setting ``_eof`` at the end); ``read(n)`` pulls until it has ``n`` bytes or the end."""

    _buf: bytearray  # deleting from its front is cheap (CPython moves a start offset)
    _eof: bool

    def read(self, n: int = -1) -> bytes:
        while not self._eof and (n < 0 or len(self._buf) < n):
            self._fill()
        k = len(self._buf) if n < 0 else min(n, len(self._buf))
        data = bytes(self._buf[:k])
        del self._buf[:k]
        return data

    def _fill(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class CurlStream(_PulledStream):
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
        self._buf = bytearray()
        self._eof = False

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


def open_curl(url: str, *, stall_timeout_s: int = 30) -> IO[bytes]:
    """The opener of http(s) shards."""
    return CurlStream(url, stall_timeout_s=stall_timeout_s)  # type: ignore[return-value]


def _spawn(fn: Callable[..., Any], *args: Any) -> Future[Any]:
    """``fn(*args)`` in a new daemon thread (one a stalled request may hold; it never blocks exit)."""
    fut: Future[Any] = Future()

    def run() -> None:
        if not fut.set_running_or_notify_cancel():
            return
        try:
            fut.set_result(fn(*args))
        except BaseException as e:  # handed to the reader, which classifies it
            fut.set_exception(e)

    threading.Thread(target=run, name="flower-object-read", daemon=True).start()
    return fut


def _close_quietly(f: Any) -> None:
    with contextlib.suppress(Exception):
        f.close()


class ObjectStream(_PulledStream):
    """An object-store shard as a byte stream, read through :func:`flower_data.fs.open_input` in
    ranged requests (see the module doc); faults raise :class:`ReadFault`."""

    def __init__(
        self,
        url: str,
        *,
        stall_timeout_s: int = 30,
        chunk_bytes: int | None = None,
        read_ahead: int | None = None,
    ):
        self.url = url
        self.stall_timeout_s = stall_timeout_s
        self.chunk_bytes = chunk_bytes or OBJECT_CHUNK_BYTES
        self.read_ahead = read_ahead or OBJECT_READ_AHEAD
        self._opening = _spawn(fs.open_input, url)
        self._file: Any = None
        self._size = 0
        self._next = 0  # offset of the next range to request
        self._pending: deque[tuple[int, int, Future[Any]]] = deque()  # (offset, size, bytes)
        self._buf = bytearray()
        self._eof = False
        self._closed = False

    def _wait(self, fut: Future[Any], what: str) -> Any:
        try:
            return fut.result(timeout=self.stall_timeout_s)
        except FutureTimeout:
            self.close()
            raise ReadFault(
                f"{fs.display(self.url)}: no data for {self.stall_timeout_s} s ({what}), gave up (stalled)",
                SkipReason.CONNECTION_ERROR,
            ) from None
        except Exception as e:
            self.close()
            raise storage_fault(self.url, e) from e

    def _fill(self) -> None:
        if self._closed:
            raise ValueError(f"{fs.display(self.url)}: read of a closed stream")
        if self._file is None:
            self._file = self._wait(self._opening, "opening it")
            self._size = int(self._file.size())  # from the open's metadata request
        while len(self._pending) < self.read_ahead and self._next < self._size:
            n = min(self.chunk_bytes, self._size - self._next)
            self._pending.append((self._next, n, _spawn(self._file.read_at, n, self._next)))
            self._next += n
        if not self._pending:
            self._eof = True
            return
        offset, n, fut = self._pending.popleft()
        data = self._wait(fut, f"bytes {offset}-{offset + n - 1}")
        self._buf += data
        if len(data) < n:  # the object is shorter than it was when opened: what is there is all
            self._eof = True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        pending = [f for _, _, f in self._pending]
        self._pending.clear()
        if self._file is None:  # still opening (or never read): close the file once it is there
            self._opening.add_done_callback(lambda f: None if f.exception() else _close_quietly(f.result()))
            return
        left = [f for f in pending if not f.done()]
        if not left:
            _close_quietly(self._file)
            return
        # Ranged reads still running in their threads: close the file after the last one returns.
        count, lock, file = [len(left)], threading.Lock(), self._file

        def done(_: Future[Any]) -> None:
            with lock:
                count[0] -= 1
                last = count[0] == 0
            if last:
                _close_quietly(file)

        for f in left:
            f.add_done_callback(done)


def open_remote(url: str, *, stall_timeout_s: int = 30) -> IO[bytes]:
    """The default opener of remote shards: http(s) with curl, object stores through the filesystem layer."""
    if fs.scheme_of(url) in ("http", "https"):
        return open_curl(url, stall_timeout_s=stall_timeout_s)
    return ObjectStream(url, stall_timeout_s=stall_timeout_s)  # type: ignore[return-value]

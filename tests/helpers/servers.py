"""A static HTTP server on loopback for loader tests, optionally stalling mid-body on chosen paths."""

from __future__ import annotations

import contextlib
import functools
import http.server
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path


@contextlib.contextmanager
def serve(root: Path, stall: Mapping[str, int] | None = None) -> Iterator[str]:
    """Serves ``root`` on 127.0.0.1 (a free port) until the block ends; yields its base URL. For a
    path in ``stall`` it sends the headers (the whole Content-Length) and that many bytes of the
    body, then goes silent until the server stops: the client has to give up by itself."""
    stop = threading.Event()
    stalls = dict(stall or {})

    class Handler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:
            cut = stalls.get(self.path.lstrip("/"))
            if cut is None:
                super().do_GET()
                return
            data = (root / self.path.lstrip("/")).read_bytes()
            self.send_response(200)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data[:cut])
            self.wfile.flush()
            stop.wait(120)

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(root)))
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}"
    finally:
        stop.set()
        srv.shutdown()
        srv.server_close()
        thread.join(10)

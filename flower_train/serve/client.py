"""A client of the policy server: the standard library's HTTP client, msgpack and numpy, no torch.

    from flower_train.serve.client import PolicyClient

    with PolicyClient("http://127.0.0.1:8000") as client:
        info = client.info()                                   # datasets, views, image size, chunk length
        chunk = client.predict_action({"primary": frame}, "put the spoon in the pot", dataset="bridge")
        # chunk: float32 numpy [H, D] in the dataset's raw units

Frames are uint8 [H, W, 3] arrays (sent raw), PIL images, or the bytes of a JPEG/PNG file (sent as
they are: smaller on a slow link). A refused request raises `ServerError` with the server's status
and message; the connection is kept open between requests and reopened once when the server
closed it.
"""

from __future__ import annotations

import http.client
import json
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from flower_train.serve.protocol import (
    ACT_PATH,
    CONTENT_TYPE,
    HEALTH_PATH,
    INFO_PATH,
    decode_actions,
    encode_request,
    unpack,
)


class ServerError(RuntimeError):
    """The server refused or failed a request: HTTP ``status``, its ``message`` and ``field``."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(f"HTTP {status}: {message}")
        self.status, self.message, self.field = status, message, field


class PolicyClient:
    """One keep-alive connection to a `python -m flower_train.serve` server."""

    def __init__(self, url: str = "http://127.0.0.1:8000", *, timeout: float = 60.0) -> None:
        parts = urlsplit(url if "://" in url else f"http://{url}")
        if parts.scheme != "http" or not parts.hostname:
            raise ValueError(f"expected an http://host:port URL, got {url!r}")
        self.host, self.port = parts.hostname, parts.port or 80
        self.timeout = timeout
        self._conn: http.client.HTTPConnection | None = None
        self.last_response: dict[str, Any] = {}
        """The last /v1/act response without its actions (dataset, action_space, num_steps, server_ms)."""

    # --- transport -------------------------------------------------------------------------------
    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
        return self._conn

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, str, bytes]:
        headers = {"Content-Type": CONTENT_TYPE} if body is not None else {}
        for attempt in (0, 1):
            reused = self._conn is not None
            conn = self._connection()
            try:
                conn.request(method, path, body=body, headers=headers)
                resp = conn.getresponse()
                data = resp.read()
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
                self.close()
                if attempt == 0 and reused:  # the server closed an idle keep-alive connection: once more
                    continue
                raise
            except Exception:
                self.close()
                raise
            if resp.getheader("Connection", "").lower() == "close":
                self.close()
            return resp.status, resp.getheader("Content-Type", ""), data
        raise AssertionError("unreachable")

    @staticmethod
    def _decode(status: int, ctype: str, data: bytes) -> Any:
        try:
            obj = json.loads(data) if ctype.startswith("application/json") else unpack(data) if data else {}
        except Exception as e:
            raise ServerError(status, f"unreadable response body ({type(e).__name__}: {e})") from None
        if status != 200:
            if isinstance(obj, dict):
                raise ServerError(status, str(obj.get("error", obj)), obj.get("field"))
            raise ServerError(status, str(obj))
        return obj

    # --- API -------------------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        """The model's datasets, views, image size, chunk length, steps, proprio width and the limits."""
        return self._decode(*self._request("GET", INFO_PATH))

    def health(self) -> bool:
        return bool(self._decode(*self._request("GET", HEALTH_PATH)).get("ok"))

    def predict_action(
        self,
        images: Any,
        instruction: str,
        *,
        dataset: str,
        proprio: Any = None,
        seed: int | None = None,
        num_steps: int | None = None,
    ) -> np.ndarray:
        """One chunk, float32 [H, D] in the dataset's raw units (`FlowerPolicy.predict_action` on the server)."""
        body = encode_request(images, instruction, dataset=dataset, proprio=proprio, seed=seed, num_steps=num_steps)
        return self.act_raw(body)

    def act_raw(self, body: bytes) -> np.ndarray:
        """POST an already encoded request body (protocol.encode_request); the chunk back."""
        response = self._decode(*self._request("POST", ACT_PATH, body))
        self.last_response = {k: v for k, v in response.items() if k != "actions"}
        return decode_actions(response)

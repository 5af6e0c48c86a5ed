"""Latency of the policy server per request against `predict_action` called in-process.

    .venv/bin/python benchmarks/serve_latency.py                    # CPU, debug preset, 224x224 frames
    .venv/bin/python benchmarks/serve_latency.py --requests 500 --json benchmarks/out/serve_latency.json

A debug-preset checkpoint (random weights: latency does not depend on them) with one dataset
record is written to a temporary folder and served by `python -m flower_train.serve` in a
subprocess on loopback (the real command line). The client sends one frame per request, raw
uint8 and, separately, as JPEG bytes; `predict_action` on the same checkpoint in this process is
the baseline, so the difference is the protocol's cost (encode, HTTP, checks, decode). Reports
p50/p95/mean in ms. gpu_predict.py reuses these helpers for the full preset on a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the repo root: tests.helpers is not installed

DATASET = "bench"


def build_policy(
    preset: str, *, image_size: int, chunk_length: int | None = None, proprio_dim: int = 0, jpeg_quality: int = 95
) -> Any:
    """A random-weight policy of the preset (no download: random VLM, the built-in tokenizer) that knows
    one dataset on the first built-in action space and, like a model pretrained on a soup, the soup's
    JPEG quality (so a raw frame makes the build's JPEG round trip)."""
    import torch

    from flower_train.model import FlowerPolicy, build_tiny_tokenizer
    from flower_train.model.config import model_preset
    from tests.helpers.model_factories import SPACES, make_statistics

    cfg = dataclasses.replace(model_preset(preset), vlm_weights=None, tokenizer=None, proprio_dim=proprio_dim)
    if chunk_length is not None:
        cfg = dataclasses.replace(cfg, chunk_length=chunk_length)
    torch.manual_seed(0)
    record = {DATASET: {"robot_type": "WidowX", "action_space": SPACES[0]["name"], "control_hz": 5.0}}
    return FlowerPolicy(
        cfg,
        SPACES[:1],
        make_statistics(SPACES[:1], names=(DATASET,)),
        tokenizer=build_tiny_tokenizer(),
        datasets=record,
        image_size=(image_size, image_size),
        jpeg_quality=jpeg_quality,
    ).eval()


def frame(size: int, seed: int = 0) -> np.ndarray:
    """A smooth frame (JPEG sizes like a camera's) of size x size."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    base = np.stack([np.sin(6 * xx + rng.uniform(0, 6)), np.cos(5 * yy), np.sin(4 * (xx + yy))], axis=-1)
    return ((base + 1) * 127.5).clip(0, 255).astype(np.uint8)


def jpeg(img: np.ndarray, quality: int = 95) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def timed(fns: dict[str, Callable[[], Any]], warmup: int, iters: int) -> dict[str, list[float]]:
    """Seconds per call of each function, after `warmup` untimed rounds; the functions take turns
    (one call of each per round), so a load that comes and goes on a shared machine hits all alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(iters):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
    return out


def summary(times: list[float]) -> dict[str, float]:
    ms = np.asarray(times) * 1e3
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "mean_ms": float(ms.mean()),
        "n": len(times),
    }


def start_server(
    checkpoint: Path, extra: list[str] | None = None, timeout: float = 300
) -> tuple[subprocess.Popen, int]:
    """`python -m flower_train.serve` on a free loopback port; (process, port) once it listens."""
    cmd = [sys.executable, "-m", "flower_train.serve", "--checkpoint", str(checkpoint), "--port", "0", *(extra or [])]
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    deadline = time.monotonic() + timeout
    lines: list[str] = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            raise RuntimeError(f"the server exited ({proc.wait()}):\n{''.join(lines)}")
        lines.append(line)
        if "listening on http://127.0.0.1:" in line:
            port = int(line.split("listening on http://127.0.0.1:", 1)[1].split()[0])
            drain = threading.Thread(target=lambda: [sys.stderr.write(x) for x in proc.stderr or ()], daemon=True)
            drain.start()  # the server's later stderr (errors) passes through, never filling the pipe
            return proc, port
    proc.kill()
    raise RuntimeError("the server did not start in time:\n" + "".join(lines))


def stop_server(proc: subprocess.Popen) -> int:
    proc.terminate()  # SIGTERM: the server closes its socket and exits 0
    try:
        return proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()


class ServerCall:
    """One request through the client per call, remembering the server's own time (`server_ms`: the
    model call inside the server) so the protocol's cost is each round trip minus it."""

    def __init__(self, client: Any, body: bytes) -> None:
        self.client, self.body = client, body
        self.server_ms: list[float] = []

    def __call__(self) -> None:
        self.client.act_raw(self.body)
        self.server_ms.append(self.client.last_response["server_ms"])


def server_calls(client: Any, img: np.ndarray, *, num_steps: int | None) -> dict[str, ServerCall]:
    """The frame as raw uint8, and as JPEG bytes."""
    from flower_train.serve.protocol import encode_request

    calls = {}
    for name, image in (("server_raw", img), ("server_jpeg", jpeg(img))):
        body = encode_request(image, "put the spoon in the pot", dataset=DATASET, seed=0, num_steps=num_steps)
        calls[name] = ServerCall(client, body)
    return calls


def report(times: dict[str, list[float]], calls: dict[str, Any]) -> dict[str, Any]:
    """Latency summaries; for server calls also the request size, the server-side model time and the
    protocol overhead (round trip minus server-side time, per request)."""
    out: dict[str, Any] = {}
    for name, ts in times.items():
        out[name] = summary(ts)
        call = calls[name]
        if isinstance(call, ServerCall):
            inner = np.asarray(call.server_ms[-len(ts) :]) / 1e3
            out[name]["request_bytes"] = len(call.body)
            out[name]["server_side_p50_ms"] = float(np.percentile(inner * 1e3, 50))
            out[name]["overhead_p50_ms"] = float(np.percentile((np.asarray(ts) - inner) * 1e3, 50))
            out[name]["overhead_p95_ms"] = float(np.percentile((np.asarray(ts) - inner) * 1e3, 95))
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="debug")
    ap.add_argument("--image-size", type=int, default=224, help="the soup's image size (demo: 224)")
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads here and in the server (1: fair on a busy CPU)"
    )
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "out" / "serve_latency.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    policy = build_policy(args.preset, image_size=args.image_size)
    img = frame(args.image_size)
    result: dict[str, Any] = {
        "preset": args.preset,
        "device": f"cpu ({platform.processor() or platform.machine()})",
        "threads": torch.get_num_threads(),
        "image_size": args.image_size,
        "chunk_length": policy.config.chunk_length,
        "sampling_steps": policy.config.sampling_steps,
        "torch": torch.__version__,
    }
    direct = {"predict_action": lambda: policy.predict_action(img, "put the spoon in the pot", dataset=DATASET, seed=0)}
    result |= report(timed(direct, args.warmup, args.requests), direct)  # before the server runs beside it
    with tempfile.TemporaryDirectory(prefix="serve-bench-") as tmp:
        ckpt = policy.save_pretrained(Path(tmp) / "ckpt")
        proc, port = start_server(ckpt, ["--threads", str(args.threads)])
        try:
            from flower_train.serve.client import PolicyClient

            with PolicyClient(f"http://127.0.0.1:{port}", timeout=300) as client:
                calls = server_calls(client, img, num_steps=None)
                result |= report(timed(dict(calls), args.warmup, args.requests), calls)
        finally:
            result["server_exit_code"] = stop_server(proc)
    result["load_average_1m"] = os.getloadavg()[0]
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

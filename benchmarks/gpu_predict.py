"""predict_action and the policy server on the full `flower` preset in bf16 on a GPU: latency,
throughput, peak memory. One command, JSON out; random weights (no download; speed does not
depend on them).

    python benchmarks/gpu_predict.py                 # cuda, flower preset, bf16, chunk 50, 4 steps
    python benchmarks/gpu_predict.py --cli           # also through `python -m flower_train.serve` (saves a checkpoint)
    python benchmarks/gpu_predict.py --smoke         # CPU, debug preset, bf16, a few iterations (tests run this)

Measured, each after warm-up:
- `predict_action` at batch 1 (a 224x224 uint8 frame in, a raw-unit chunk out): p50/p95 latency;
- `predict_actions` at --batch requests: chunks/s and actions/s;
- the server (`PolicyServer` on loopback in this process, `PolicyClient` requests with the frame raw
  and as JPEG): round-trip p50/p95 and the protocol's overhead over the server-side model time;
- with --cli, the same through the command-line server in its own process;
- peak GPU memory (torch.cuda.max_memory_allocated) of each phase, or peak RSS on CPU.
Paper reference (RTX 4090, bf16, batch 1, chunk 50, 4 steps): 52 ms latency, 311 Hz, 1.85 GB.
JSON: --json, else $OUT/gpu_predict.json when $OUT is set, else benchmarks/out/gpu_predict_<preset>_<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_latency import (
    DATASET,
    REPO,
    build_policy,
    frame,
    report,
    server_calls,
    start_server,
    stop_server,
    summary,
    timed,
)

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
INSTRUCTION = "put the spoon in the pot"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_gb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 1e9
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9  # Linux: KiB; the process's peak RSS


def bench_direct(policy: Any, img: np.ndarray, args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    out: dict[str, Any] = {}
    _reset_peak(device)
    one = {"predict_action": lambda: policy.predict_action(img, INSTRUCTION, dataset=DATASET, num_steps=args.steps)}
    out |= report(timed(one, args.warmup, args.iters), one)
    chunk = policy.predict_action(img, INSTRUCTION, dataset=DATASET, num_steps=args.steps, seed=0)
    out["chunk_shape"] = list(chunk.shape)
    out["chunk_finite"] = bool(np.isfinite(chunk).all())
    out["predict_action"]["peak_mem_gb"] = _peak_gb(device)
    _reset_peak(device)
    requests = [{"images": img, "instruction": INSTRUCTION, "dataset": DATASET}] * args.batch
    many = {"predict_actions": lambda: policy.predict_actions(requests, num_steps=args.steps)}
    times = timed(many, max(1, args.warmup // 2), max(2, args.iters // 4))["predict_actions"]
    out["predict_actions"] = summary(times) | {
        "batch": args.batch,
        "chunks_per_s": args.batch / float(np.median(times)),
        "actions_per_s": args.batch * chunk.shape[0] / float(np.median(times)),
        "peak_mem_gb": _peak_gb(device),
    }
    return out


def bench_server(policy: Any, img: np.ndarray, args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    from flower_train.serve.client import PolicyClient
    from flower_train.serve.server import PolicyServer

    _reset_peak(device)
    server = PolicyServer(policy, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        with PolicyClient(f"http://127.0.0.1:{server.port}", timeout=600) as client:
            direct = policy.predict_action(img, INSTRUCTION, dataset=DATASET, num_steps=args.steps, seed=0)
            same = client.predict_action(img, INSTRUCTION, dataset=DATASET, num_steps=args.steps, seed=0)
            calls = server_calls(client, img, num_steps=args.steps)
            out = report(timed(dict(calls), args.warmup, args.iters), calls)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=30)
    out["server_equals_predict_action"] = bool(np.array_equal(direct, same))
    out["server_peak_mem_gb"] = _peak_gb(device)
    return {
        f"inproc_{k}" if k.startswith("server_raw") or k.startswith("server_jpeg") else k: v for k, v in out.items()
    }


def bench_cli(policy: Any, img: np.ndarray, args: argparse.Namespace) -> dict[str, Any]:
    from flower_train.serve.client import PolicyClient

    with tempfile.TemporaryDirectory(prefix="gpu-predict-") as tmp:
        t0 = time.perf_counter()
        ckpt = policy.save_pretrained(Path(tmp) / "ckpt")
        saved = time.perf_counter() - t0
        t0 = time.perf_counter()
        extra = ["--device", args.device, "--dtype", args.dtype]
        extra += ["--threads", str(torch.get_num_threads())] if args.device == "cpu" else []
        proc, port = start_server(ckpt, extra)
        started = time.perf_counter() - t0
        try:
            with PolicyClient(f"http://127.0.0.1:{port}", timeout=600) as client:
                calls = server_calls(client, img, num_steps=args.steps)
                out = report(timed(dict(calls), args.warmup, args.iters), calls)
        finally:
            code = stop_server(proc)
    return {f"cli_{k}": v for k, v in out.items()} | {
        "cli_checkpoint_save_s": saved,
        "cli_server_start_s": started,
        "cli_server_exit_code": code,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="CPU, debug preset, few iterations (a test runs it)")
    ap.add_argument("--preset", default=None, help="default flower (debug with --smoke)")
    ap.add_argument("--device", default=None, help="default cuda (cpu with --smoke)")
    ap.add_argument("--dtype", default="bf16", choices=sorted(DTYPES))
    ap.add_argument("--chunk", type=int, default=None, help="chunk length (default 50; the preset's with --smoke)")
    ap.add_argument("--steps", type=int, default=4, help="Euler steps")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--batch", type=int, default=None, help="throughput batch (default 32; 2 with --smoke)")
    ap.add_argument("--iters", type=int, default=None, help="timed requests (default 50; 3 with --smoke)")
    ap.add_argument("--warmup", type=int, default=None, help="default 5 (1 with --smoke)")
    ap.add_argument("--cli", action="store_true", help="also through `python -m flower_train.serve` (on with --smoke)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    smoke = args.smoke
    args.preset = args.preset or ("debug" if smoke else "flower")
    args.device = args.device or ("cpu" if smoke else "cuda")
    args.batch = args.batch or (2 if smoke else 32)
    args.iters = args.iters or (3 if smoke else 50)
    args.warmup = args.warmup if args.warmup is not None else (1 if smoke else 5)
    args.cli = args.cli or smoke
    device = torch.device(args.device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("gpu_predict: no CUDA device here; --smoke runs the same code on CPU")
        torch.set_float32_matmul_precision("high")
    elif smoke:
        torch.set_num_threads(1)  # a shared CPU: one thread is the stable setting

    policy = build_policy(
        args.preset,
        image_size=args.image_size,
        chunk_length=None if smoke and args.chunk is None else (args.chunk or 50),
    )
    policy = policy.to(device=device, dtype=DTYPES[args.dtype]).eval()
    img = frame(args.image_size)
    result: dict[str, Any] = {
        "preset": args.preset,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({platform.machine()})",
        "dtype": args.dtype,
        "params": sum(p.numel() for p in policy.parameters()),
        "chunk_length": policy.config.chunk_length,
        "steps": args.steps,
        "image_size": args.image_size,
        "torch": torch.__version__,
        "smoke": smoke,
    }
    result |= bench_direct(policy, img, args, device)
    result |= bench_server(policy, img, args, device)
    if args.cli:
        result |= bench_cli(policy, img, args)

    path = args.json
    if path is None:
        out_dir = Path(os.environ["OUT"]) if os.environ.get("OUT") else REPO / "benchmarks" / "out"
        path = out_dir / (
            "gpu_predict.json" if os.environ.get("OUT") else f"gpu_predict_{args.preset}_{device.type}.json"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {path}")
    ok = (
        result["chunk_finite"] and result["server_equals_predict_action"] and result.get("cli_server_exit_code", 0) == 0
    )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed of the FLOWER policy: training samples/s, sampling latency and throughput, peak memory.

    # CPU, debug preset (seconds):
    .venv/bin/python benchmarks/model_speed.py --preset debug
    # GPU, full preset in bf16 (see benchmarks/model_speed_gpu.sh):
    python benchmarks/model_speed.py --preset flower --device cuda --dtype bf16 --chunk 50 --train-batch 64

Weights are random (speed does not depend on them), so no download is needed. Training runs the
model in fp32 master weights under bf16 autocast (as accelerate's mixed precision does) when
--dtype bf16; inference casts the weights to --dtype. Results: a table on stdout and JSON at
--json (default benchmarks/out/model_speed_<preset>_<device>.json).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root: tests.helpers is not installed

from flower_train.model import FlowerPolicy, build_tiny_tokenizer
from flower_train.model.config import MODEL_PRESETS, model_preset
from tests.helpers.model_factories import SPACES, make_batch

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = {n: t.to(device) for n, t in v.items()}
        else:
            out[k] = v.to(device) if isinstance(v, torch.Tensor) else v
    return out


def _timed(fn, device: torch.device, warmup: int, iters: int) -> list[float]:
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times


def build_policy(preset: str, device: torch.device, compile_flow: bool) -> FlowerPolicy:
    config = dataclasses.replace(model_preset(preset), vlm_weights=None)
    torch.manual_seed(0)
    with torch.device(device):
        policy = FlowerPolicy(config, SPACES, tokenizer=build_tiny_tokenizer())
    if compile_flow:
        policy.flow = torch.compile(policy.flow)  # routing has data-dependent shapes; compile the blocks
    return policy


def bench_train(policy, args, device, dtype) -> dict[str, float]:
    batch = _to(make_batch([i % len(SPACES) for i in range(args.train_batch)], horizon=args.train_chunk), device)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-5, fused=device.type == "cuda")
    autocast = torch.autocast(device.type, dtype=dtype) if dtype != torch.float32 else contextlib.nullcontext()
    g = torch.Generator(device=device).manual_seed(0)

    def fwd_bwd() -> None:
        with autocast:
            loss = policy(batch, generator=g)["loss"]
        loss.backward()
        policy.zero_grad(set_to_none=True)

    def step() -> None:
        with autocast:
            loss = policy(batch, generator=g)["loss"]
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t_fb = _timed(fwd_bwd, device, args.warmup, args.iters)
    t_step = _timed(step, device, args.warmup, args.iters)
    out = {
        "train_batch": args.train_batch,
        "train_chunk": args.train_chunk,
        "fwd_bwd_samples_per_s": args.train_batch / statistics.median(t_fb),
        "train_step_samples_per_s": args.train_batch / statistics.median(t_step),
        "train_step_ms": 1e3 * statistics.median(t_step),
    }
    if device.type == "cuda":
        out["train_peak_mem_gb"] = torch.cuda.max_memory_allocated(device) / 1e9
    opt.state.clear()  # free the moments before the inference measurements
    policy.zero_grad(set_to_none=True)
    return out


def bench_sample(policy, args, device, dtype) -> dict[str, float]:
    policy.eval().to(dtype)
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    one = _to(make_batch([0], horizon=args.chunk), device)
    many = _to(make_batch([i % len(SPACES) for i in range(args.infer_batch)], horizon=args.chunk), device)
    lat = _timed(lambda: policy.sample(one, steps=args.steps), device, args.warmup, args.iters)
    out = {
        "chunk": args.chunk,
        "steps": args.steps,
        "latency_ms_median": 1e3 * statistics.median(lat),
        "latency_ms_min": 1e3 * min(lat),
    }
    if device.type == "cuda":
        out["infer_peak_mem_gb_batch1"] = torch.cuda.max_memory_allocated(device) / 1e9
    thr = _timed(lambda: policy.sample(many, steps=args.steps), device, max(1, args.warmup // 2), args.iters)
    out["infer_batch"] = args.infer_batch
    out["throughput_chunks_per_s"] = args.infer_batch / statistics.median(thr)
    out["throughput_actions_per_s"] = out["throughput_chunks_per_s"] * args.chunk
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="debug", choices=sorted(MODEL_PRESETS))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default=None, choices=sorted(DTYPES), help="default: bf16 on cuda, fp32 on cpu")
    ap.add_argument("--train-batch", type=int, default=None, help="default: 64 on cuda, 8 on cpu")
    ap.add_argument("--train-chunk", type=int, default=None, help="default: the preset's chunk_length")
    ap.add_argument("--chunk", type=int, default=None, help="sampling chunk length (default 50 on cuda)")
    ap.add_argument("--infer-batch", type=int, default=None, help="throughput batch (default 32 cuda, 8 cpu)")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--compile", action="store_true", help="torch.compile the Flow Transformer blocks")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    dtype = DTYPES[args.dtype or ("bf16" if cuda else "fp32")]
    args.train_batch = args.train_batch or (64 if cuda else 8)
    args.train_chunk = args.train_chunk or MODEL_PRESETS[args.preset].chunk_length
    args.chunk = args.chunk or (50 if cuda else MODEL_PRESETS[args.preset].chunk_length)
    args.infer_batch = args.infer_batch or (32 if cuda else 8)
    if cuda:
        torch.set_float32_matmul_precision("high")  # TF32 for the fp32 parts; bf16 runs are unaffected

    policy = build_policy(args.preset, device, args.compile)
    n_params = sum(p.numel() for p in policy.parameters())
    result: dict[str, Any] = {
        "preset": args.preset,
        "device": torch.cuda.get_device_name(device) if cuda else f"cpu ({platform.processor() or platform.machine()})",
        "threads": torch.get_num_threads(),
        "dtype": str(dtype).removeprefix("torch."),
        "compile": args.compile,
        "params": n_params,
        "torch": torch.__version__,
    }
    if not args.skip_train:
        result.update(bench_train(policy, args, device, dtype))
    result.update(bench_sample(policy, args, device, dtype))

    path = args.json or Path(__file__).parent / "out" / f"model_speed_{args.preset}_{device.type}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    width = max(len(k) for k in result)
    for k, v in result.items():
        print(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

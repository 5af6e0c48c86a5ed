"""The speed benchmark's code path runs (tiny sizes), including the bf16 weights used on GPU."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch
from model_factories import SPACES, make_batch

from flower_train.model import FlowerPolicy
from flower_train.model.config import model_preset

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_writes_json(tmp_path):
    spec = importlib.util.spec_from_file_location("model_speed", ROOT / "benchmarks" / "model_speed.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "speed.json"
    args = ["--preset", "debug", "--iters", "1", "--warmup", "0", "--train-batch", "2", "--infer-batch", "2"]
    assert mod.main([*args, "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    for key in ("fwd_bwd_samples_per_s", "train_step_samples_per_s", "latency_ms_median", "throughput_chunks_per_s"):
        assert result[key] > 0


def test_bf16_weights_sample():
    torch.manual_seed(0)
    policy = FlowerPolicy(model_preset("debug"), SPACES).eval().to(torch.bfloat16)
    actions = policy.sample(make_batch([0, 2]), steps=2)
    assert actions.dtype == torch.float32 and torch.isfinite(actions).all() and actions.abs().max() <= 1

"""The speed benchmark's code path runs (tiny sizes), including the bf16 weights used on GPU."""

from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path

import torch

from tests.helpers.model_factories import make_batch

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


def test_bf16_weights_sample(tiny_policy):
    policy = copy.deepcopy(tiny_policy).to(torch.bfloat16)
    torch.manual_seed(0)
    actions = policy.sample(make_batch([0, 2]), steps=2)
    assert actions.dtype == torch.float32 and torch.isfinite(actions).all() and actions.abs().max() <= 1

"""The FLOWER policy model.

    config.py            ModelConfig and the model presets ('flower', 'debug')
    vlm.py               Florence-2 encoder side (DaViT + projector + BART encoder), tokenizer, <Flow> token
    flow_transformer.py  Flow Transformer blocks, condition embedders, RoPE
    action_heads.py      per-action-space encoders, decoders, global AdaLN controllers, proprio encoders
    rectified_flow.py    time sampling, interpolation, loss and Euler sampler (pure functions)
    flower.py            FlowerPolicy: the batch contract in, loss / actions out; checkpoints

See docs/model.md for shapes at every stage. The names below are imported on first use, so that
`flower_train.model.config` (read by the training config) does not pull in torch and transformers.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from flower_train.model.action_heads import ActionSpaceSpec
    from flower_train.model.flower import FlowerPolicy, build_vlm
    from flower_train.model.rectified_flow import euler_sample, flow_loss, interpolate, sample_time
    from flower_train.model.vlm import FlorenceVLM, build_tiny_tokenizer, florence2_config, load_tokenizer

_HOME = {
    "ActionSpaceSpec": "action_heads",
    "FlorenceVLM": "vlm",
    "FlowerPolicy": "flower",
    "build_tiny_tokenizer": "vlm",
    "build_vlm": "flower",
    "euler_sample": "rectified_flow",
    "florence2_config": "vlm",
    "flow_loss": "rectified_flow",
    "interpolate": "rectified_flow",
    "load_tokenizer": "vlm",
    "sample_time": "rectified_flow",
}

__all__ = [
    "ActionSpaceSpec",
    "FlorenceVLM",
    "FlowerPolicy",
    "build_tiny_tokenizer",
    "build_vlm",
    "euler_sample",
    "florence2_config",
    "flow_loss",
    "interpolate",
    "load_tokenizer",
    "sample_time",
]


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)

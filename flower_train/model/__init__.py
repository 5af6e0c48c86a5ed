"""The FLOWER policy model.

    vlm.py               Florence-2 encoder side (DaViT + projector + BART encoder), tokenizer, <Flow> token
    flow_transformer.py  Flow Transformer blocks, condition embedders, RoPE
    action_heads.py      per-action-space encoders, decoders, global AdaLN controllers, proprio encoders
    rectified_flow.py    time sampling, interpolation, loss and Euler sampler (pure functions)
    flower.py            FlowerPolicy: the batch contract in, loss / actions out; checkpoints

See docs/model.md for shapes at every stage.
"""

from __future__ import annotations

from flower_train.model.action_heads import ActionSpaceSpec
from flower_train.model.flower import FlowerPolicy, build_vlm
from flower_train.model.rectified_flow import euler_sample, flow_loss, interpolate, sample_time
from flower_train.model.vlm import FlorenceVLM, build_tiny_tokenizer, florence2_config, load_tokenizer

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

"""Parameter counts of the FLOWER policy by component, built on the meta device (nothing allocated).

    python -m flower_train.params --preset flower          # table, with the paper's numbers
    python -m flower_train.params --preset debug --json    # JSON
    python -m flower_train.params --action-spaces eef_delta:7,joint_pos:8,joint_pos_bimanual:14

Where the paper's table counts what is written in docs/model.md ("Parameter accounting").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch

from flower_data.action_spaces import BUILTIN_SPACES, ActionSpace
from flower_train.model.config import MODEL_PRESETS, ModelConfig, model_preset

if TYPE_CHECKING:
    from flower_train.model.action_heads import SpaceLike
    from flower_train.model.flower import FlowerPolicy

# The paper's table (FLOWER, CoRL 2025), in parameters.
PAPER = {
    "vit": 360e6,
    "vlm_encoder": 205e6,
    "action_encoders": 3.2e6,
    "action_decoders": 31.8e3,
    "global_adaln": 28.3e6,
    "cond_proj": 1.0e6,
    "cond_norm": 1e3,
    "timestep_embedder": 1.3e6,
    "frequency_embedder": 1.3e6,
    "flow_transformer": 339e6,
    "total": 947e6,
}

# The registry's built-in action spaces, used when --action-spaces is not given.
DEFAULT_ACTION_SPACES: tuple[ActionSpace, ...] = tuple(BUILTIN_SPACES.values())

COMPONENTS = (
    ("vit", "ViT (DaViT tower)", ("vlm.vision_tower.",)),
    ("image_projection", "image projection", ("vlm.projector.",)),
    ("vlm_encoder", "VLM text encoder (+<Flow>)", ("vlm.text_encoder.", "vlm.flow_token")),
    ("action_encoders", "action encoders", ("heads.encoders.",)),
    ("action_decoders", "action decoders", ("heads.decoders.",)),
    ("global_adaln", "Global-AdaLN", ("heads.global_adaln.",)),
    ("proprio_encoders", "proprio encoders", ("heads.proprio.",)),
    ("cond_proj", "condition projection", ("cond_proj.linear.",)),
    ("cond_norm", "condition norm", ("cond_proj.norm.",)),
    ("timestep_embedder", "timestep embedder", ("time_embedder.",)),
    ("frequency_embedder", "frequency embedder", ("freq_embedder.",)),
    ("flow_transformer", "Flow Transformer", ("flow.",)),
)


def parse_action_spaces(text: str) -> list[dict[str, Any]]:
    """'name:dim,name:dim' -> [{'name', 'dim'}]."""
    spaces = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, _, dim = item.partition(":")
        if not dim.isdigit():
            raise ValueError(f"--action-spaces entry {item!r} must look like name:dim")
        spaces.append({"name": name, "dim": int(dim)})
    return spaces


# The defaults in --action-spaces syntax, for the help text and the table's title.
DEFAULT_LABEL = ",".join(f"{s.name}:{s.dim}" for s in DEFAULT_ACTION_SPACES)


def build_meta_policy(config: ModelConfig, action_spaces: Sequence[SpaceLike]) -> FlowerPolicy:
    """The policy on the meta device, Florence-2 built from config (no weights, no download)."""
    from flower_train.model import FlowerPolicy, build_tiny_tokenizer

    config = dataclasses.replace(config, vlm_weights=None)
    with torch.device("meta"):
        return FlowerPolicy(config, action_spaces, tokenizer=build_tiny_tokenizer())


def count_parameters(policy: FlowerPolicy) -> dict[str, int]:
    """Parameters per component (keys of COMPONENTS) plus 'total'; every parameter lands in one."""
    counts = {key: 0 for key, _, _ in COMPONENTS}
    for name, p in policy.named_parameters():
        for key, _, prefixes in COMPONENTS:
            if name.startswith(prefixes):
                counts[key] += p.numel()
                break
        else:
            raise AssertionError(f"parameter {name} belongs to no component")
    counts["total"] = sum(p.numel() for p in policy.parameters())
    counts["flow_block"] = counts["flow_transformer"] // max(1, len(policy.flow.blocks))
    return counts


def _fmt(n: float) -> str:
    if n >= 1e6:
        return f"{n / 1e6:.2f}M"
    if n >= 1e3:
        return f"{n / 1e3:.1f}K"
    return str(int(n))


def format_table(counts: dict[str, int], *, with_paper: bool) -> str:
    rows = [(label, counts[key], PAPER.get(key)) for key, label, _ in COMPONENTS]
    rows.append(("  per Flow block", counts["flow_block"], 18.88e6 if with_paper else None))
    rows.append(("total", counts["total"], PAPER["total"]))
    lines = [f"{'component':<30} {'params':>10}" + (f" {'paper':>10} {'diff':>8}" if with_paper else "")]
    lines.append("-" * len(lines[0]))
    for label, n, paper in rows:
        line = f"{label:<30} {_fmt(n):>10}"
        if with_paper:
            line += f" {_fmt(paper):>10} {100 * (n - paper) / paper:>+7.2f}%" if paper else f" {'-':>10} {'':>8}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="flower", choices=sorted(MODEL_PRESETS))
    ap.add_argument("--action-spaces", help=f"comma list of name:dim (default: the built-ins, {DEFAULT_LABEL})")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    spaces: Sequence[SpaceLike] = DEFAULT_ACTION_SPACES
    try:
        if args.action_spaces is not None:
            spaces = parse_action_spaces(args.action_spaces)
        policy = build_meta_policy(model_preset(args.preset), spaces)
    except ValueError as e:  # a malformed --action-spaces: the user's to fix
        ap.error(str(e))
    counts = count_parameters(policy)
    if args.json:
        json.dump({"preset": args.preset, "counts": counts, "paper": PAPER}, sys.stdout, indent=2)
        print()
    else:
        print(f"FLOWER parameters, preset {args.preset!r}, action spaces {args.action_spaces or DEFAULT_LABEL}")
        print(format_table(counts, with_paper=args.preset == "flower"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

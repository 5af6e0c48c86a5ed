"""Parameter counts of the FLOWER policy by component, built on the meta device (nothing allocated).

    python -m flower_train.params --preset flower                        # both tables (below)
    python -m flower_train.params --preset flower --soup SOUP.json       # 2nd table: that soup's spaces
    python -m flower_train.params --preset flower --action-spaces eef_delta:7,joint_pos:8
    python -m flower_train.params --preset debug --json                  # JSON

Two tables, because the per-action-space parts (encoders, decoders, Global-AdaLN controllers,
per-space block norms) scale with the number of spaces:

1. the paper's table: the three built-in spaces (eef_delta, joint_pos, joint_pos_bimanual), which
   the paper's 947M total and 28.3M Global-AdaLN assume, compared row by row with the paper;
2. a run's model: the spaces of `--soup` or `--action-spaces`, by default those of the paper's
   pretraining soup (eef_delta and joint_pos; it has no bimanual data), which is what a run builds.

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

# The registry's built-in action spaces: the three spaces the paper's table counts.
DEFAULT_ACTION_SPACES: tuple[ActionSpace, ...] = tuple(BUILTIN_SPACES.values())
# The spaces of the paper's pretraining soup (74% delta-EEF, 26% single-arm joint; no bimanual data):
# the second table's default, what a run on that soup builds.
SOUP_ACTION_SPACES: tuple[ActionSpace, ...] = (BUILTIN_SPACES["eef_delta"], BUILTIN_SPACES["joint_pos"])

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


def space_label(spaces: Sequence[SpaceLike]) -> str:
    """Action spaces in --action-spaces syntax (name:dim,...)."""
    from flower_train.model.action_heads import coerce_action_spaces

    return ",".join(f"{s.name}:{s.dim}" for s in coerce_action_spaces(spaces))


# The defaults in --action-spaces syntax, for the help text and the tables' titles.
DEFAULT_LABEL = ",".join(f"{s.name}:{s.dim}" for s in DEFAULT_ACTION_SPACES)
SOUP_LABEL = ",".join(f"{s.name}:{s.dim}" for s in SOUP_ACTION_SPACES)


def build_meta_policy(config: ModelConfig, action_spaces: Sequence[SpaceLike]) -> FlowerPolicy:
    """The policy on the meta device, Florence-2 built from config (no weights, no download)."""
    from flower_train.model import FlowerPolicy, build_tiny_tokenizer

    config = dataclasses.replace(config, vlm_weights=None)
    with torch.device("meta"):
        return FlowerPolicy(config, action_spaces, tokenizer=build_tiny_tokenizer())


def count_parameters(policy: FlowerPolicy) -> dict[str, int]:
    """Parameters per component (keys of COMPONENTS) plus 'total'; every parameter lands in one.

    Also 'flow_block' (one block), and, inside the Flow Transformer's count, 'per_space_norms' (the
    blocks' per-action-space RMSNorm weights) and 'swiglu_inner_norms'."""
    from flower_train.model.flow_transformer import SpaceRMSNorm, SwiGLU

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
    counts["per_space_norms"] = sum(
        p.numel() for m in policy.flow.modules() if isinstance(m, SpaceRMSNorm) for p in m.parameters()
    )
    counts["swiglu_inner_norms"] = sum(
        p.numel()
        for m in policy.flow.modules()
        if isinstance(m, SwiGLU)
        for n, p in m.named_parameters()
        if n.startswith("norm_")
    )
    return counts


def _fmt(n: float) -> str:
    if n >= 1e6:
        return f"{n / 1e6:.2f}M"
    if n >= 1e3:
        return f"{n / 1e3:.1f}K"
    return str(int(n))


def format_table(counts: dict[str, int], *, with_paper: bool, spaces: int | None = None) -> str:
    rows = [(label, counts[key], PAPER.get(key)) for key, label, _ in COMPONENTS]
    rows.append(("  per Flow block", counts["flow_block"], 18.88e6 if with_paper else None))
    norms = f"  per-space norms ({spaces} spaces)" if spaces else "  per-space norms"
    rows.append((norms, counts["per_space_norms"], None))
    rows.append(("  SwiGLU inner norms", counts["swiglu_inner_norms"], None))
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
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--soup", help="soup.json (path or URL) whose action spaces the second table counts")
    src.add_argument("--action-spaces", help=f"comma list of name:dim for the second table (default: {SOUP_LABEL})")
    ap.add_argument("--json", action="store_true", help="print JSON instead of tables")
    args = ap.parse_args(argv)
    config = model_preset(args.preset)
    run_spaces: Sequence[SpaceLike] = SOUP_ACTION_SPACES
    source = "the paper's pretraining soup (delta-EEF and single-arm joint data, no bimanual)"
    try:
        if args.action_spaces is not None:
            run_spaces, source = parse_action_spaces(args.action_spaces), "--action-spaces"
        elif args.soup is not None:
            from flower_data.soup import SoupFormatError, load_soup

            try:
                run_spaces, source = load_soup(args.soup).action_spaces, args.soup
            except SoupFormatError as e:
                raise ValueError(str(e)) from None
        run_label = space_label(run_spaces)
        run_counts = count_parameters(build_meta_policy(config, run_spaces))
    except ValueError as e:  # a malformed --action-spaces or an unreadable soup: the user's to fix
        ap.error(str(e))
    paper_counts = count_parameters(build_meta_policy(config, DEFAULT_ACTION_SPACES))
    if args.json:
        out = {
            "preset": args.preset,
            "action_spaces": DEFAULT_LABEL,
            "counts": paper_counts,
            "paper": PAPER,
            "run": {"source": source, "action_spaces": run_label, "counts": run_counts},
        }
        json.dump(out, sys.stdout, indent=2)
        print()
        return 0
    with_paper = args.preset == "flower"
    n_paper, n_run = len(DEFAULT_ACTION_SPACES), len(run_label.split(","))
    print(f"FLOWER parameters, preset {args.preset!r}")
    print()
    print(f"[1] the paper's table: {n_paper} action spaces {DEFAULT_LABEL}")
    print("    (the spaces the paper's 947M total and 28.3M Global-AdaLN assume)")
    print(format_table(paper_counts, with_paper=with_paper, spaces=n_paper))
    print()
    print(f"[2] a run's model: {n_run} action spaces {run_label}, from {source}")
    print(
        "    (what pretraining on it builds; encoders, decoders, Global-AdaLN and per-space norms scale with the spaces)"
    )
    print(format_table(run_counts, with_paper=False, spaces=n_run))
    diff = run_counts["total"] - paper_counts["total"]
    print(f"[2] - [1]: {_fmt(abs(diff)) if diff >= 0 else '-' + _fmt(-diff)} parameters")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

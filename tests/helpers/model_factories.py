"""Factories for the model's tests and benchmarks: action spaces, statistics and batches (docs/streaming.md).

Nothing here names a dataset. SPACES are the action-space registry's built-ins, as the dicts a
soup.json carries. Kept out of the installed package; benchmarks put the repo root on sys.path to import it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from flower_data.action_spaces import BUILTIN_SPACES

SPACES: tuple[dict[str, Any], ...] = tuple(space.to_dict() for space in BUILTIN_SPACES.values())

PROMPTS = (
    "Agent Type: WidowX, Action Space: eef_delta, Task: put the spoon in the pot",
    "Agent Type: Franka, Action Space: joint_pos, Task: open the top drawer",
    "Agent Type: Bimanual ALOHA, Action Space: joint_pos_bimanual, Task: fold the towel and stack cups on the plate",
    "Agent Type: Google Robot, Action Space: eef_delta, Task: pick the coke can",
)


def make_statistics(spaces: Sequence[dict[str, Any]] = SPACES, names: Sequence[str] = ("ds_a", "ds_b", "ds_c")):
    """Per-dataset action statistics {name: {'action': {q01, q99, mask}}}, dataset i uses space i."""
    stats = {}
    for i, (name, space) in enumerate(zip(names, spaces, strict=False)):
        d = space["dim"]
        q01 = [-1.0 - 0.1 * j - i for j in range(d)]
        q99 = [1.0 + 0.2 * j + i for j in range(d)]
        mask = [j not in space["gripper"] for j in range(d)]
        stats[name] = {"action": {"q01": q01, "q99": q99, "mask": mask}}
    return stats


def make_batch(
    space_ids: Sequence[int],
    *,
    spaces: Sequence[dict[str, Any]] = SPACES,
    horizon: int = 8,
    image_size: int = 64,
    views: Sequence[str] = ("primary",),
    prompts: Sequence[str] | None = None,
    control_hz: Sequence[float] | None = None,
    proprio_dim: int = 0,
    seed: int = 0,
) -> dict[str, Any]:
    """A batch with one sample per entry of space_ids (indices into `spaces`)."""
    g = torch.Generator().manual_seed(seed)
    B = len(space_ids)
    A = max(s["dim"] for s in spaces)
    space_B = torch.tensor(list(space_ids), dtype=torch.int64)
    dims_B = torch.tensor([spaces[i]["dim"] for i in space_ids])
    dim_mask_BA = torch.arange(A)[None, :] < dims_B[:, None]
    actions = (torch.rand(B, horizon, A, generator=g) * 2 - 1) * dim_mask_BA[:, None, :]
    batch: dict[str, Any] = {
        "images": {
            v: torch.randint(0, 256, (B, 3, image_size, image_size), generator=g, dtype=torch.uint8) for v in views
        },
        "prompt": list(prompts) if prompts is not None else [PROMPTS[i % len(PROMPTS)] for i in range(B)],
        "actions": actions.float(),
        "action_dim_mask": dim_mask_BA,
        "actions_valid": torch.ones(B, horizon, dtype=torch.bool),
        "action_space": space_B,
        "dataset": space_B.clone(),
        "control_hz": torch.tensor(list(control_hz) if control_hz else [5.0 + 5 * i for i in range(B)]),
    }
    batch["language"] = [p.rsplit("Task: ", 1)[-1] for p in batch["prompt"]]
    if proprio_dim:
        batch["proprio"] = torch.randn(B, proprio_dim, generator=g)
        batch["proprio_mask"] = torch.ones(B, proprio_dim, dtype=torch.bool)
    return batch


def select(batch: dict[str, Any], idx: Sequence[int]) -> dict[str, Any]:
    """The sub-batch of samples idx (tensors, lists and image dicts sliced alike)."""
    ix = torch.tensor(list(idx))
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = {n: t[ix] for n, t in v.items()}
        elif isinstance(v, torch.Tensor):
            out[k] = v[ix]
        else:
            out[k] = [v[i] for i in idx]
    return out

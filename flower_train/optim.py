"""The two AdamW optimisers and their learning-rate schedules (pure functions of the optimiser step).

`lr_at(k, side, max_steps)` is the learning rate used for optimiser update number k+1, i.e. after k
updates have been applied. It depends on nothing else: not on the process count, not on gradient
accumulation, not on a scheduler object's internal counter. The trainer writes it into every
param_group before each update (no LambdaLR: accelerate's prepared scheduler would step
num_processes times per update unless told otherwise).

Tri-stage over T steps with phases (r0, r1, r2) -> W = r0*T, Hd = r1*T, D = r2*T (docs/pretrain.md):

    k <  W             lr = init + (peak - init) * k / W            (linear warm-up)
    k <  W + Hd        lr = peak                                    (hold)
    k <  W + Hd + D    lr = final + (peak - final) * (1 + cos(pi * (k - W - Hd) / D)) / 2
    else               lr = final

with init = init_scale * peak and final = final_scale * peak. The inverse-square-root variant (the
released code's FlowT schedule): linear warm-up from init over `warmup_steps`, then
peak / sqrt(1 + (k - warmup_steps) / timescale).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import torch

from flower_train.train_config import OptimConfig, OptimizerConfig, ScheduleConfig


def multiplier(k: int, sched: ScheduleConfig, max_steps: int) -> float:
    """Factor of the peak learning rate at optimiser step k (k updates done so far)."""
    if k < 0:
        raise ValueError(f"optimiser step must be >= 0, got {k}")
    if sched.kind == "constant":
        return 1.0
    if sched.kind == "inverse_sqrt":
        w = sched.warmup_steps
        if k < w:
            return sched.init_scale + (1.0 - sched.init_scale) * k / w
        return 1.0 / math.sqrt(1.0 + (k - w) / sched.timescale)
    assert sched.kind == "tri_stage", sched.kind
    total = sched.total_steps if sched.total_steps is not None else max_steps
    r0, r1, r2 = sched.phases
    warm, hold, decay = r0 * total, r1 * total, r2 * total
    if k < warm:
        return sched.init_scale + (1.0 - sched.init_scale) * k / warm
    if k < warm + hold:
        return 1.0
    if k < warm + hold + decay:
        progress = (k - warm - hold) / decay
        return sched.final_scale + (1.0 - sched.final_scale) * 0.5 * (1.0 + math.cos(math.pi * progress))
    return sched.final_scale


def lr_at(k: int, side: OptimizerConfig, max_steps: int) -> float:
    """Learning rate of one optimiser side at optimiser step k."""
    return side.lr * multiplier(k, side.schedule, max_steps)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Write `lr` into every param_group (groups differ only in weight decay)."""
    for group in optimizer.param_groups:
        group["lr"] = lr


NoDecay = Callable[[str, torch.nn.Parameter], bool]


def _groups(
    named: Iterable[tuple[str, torch.nn.Parameter]], weight_decay: float, no_decay: NoDecay | None
) -> list[dict]:
    decay: list[torch.nn.Parameter] = []
    plain: list[torch.nn.Parameter] = []
    for name, p in named:
        if not p.requires_grad:
            continue
        (plain if no_decay is not None and no_decay(name, p) else decay).append(p)
    groups = []
    if decay:
        groups.append({"params": decay, "weight_decay": weight_decay, "name": "decay"})
    if plain:
        groups.append({"params": plain, "weight_decay": 0.0, "name": "no_decay"})
    return groups


def build_optimizers(
    flow_named: Iterable[tuple[str, torch.nn.Parameter]],
    vlm_named: Iterable[tuple[str, torch.nn.Parameter]],
    no_decay: NoDecay,
    optim: OptimConfig,
    max_steps: int,
    *,
    fused: bool = False,
) -> tuple[torch.optim.AdamW, torch.optim.AdamW]:
    """The Flow Transformer side's and the VLM side's AdamW, at their step-0 learning rates.

    `flow_named`/`vlm_named` are (qualified name, parameter) pairs of the two disjoint sides; frozen
    parameters are left out. The flow side exempts what `no_decay(name, param)` says (biases, norms,
    AdaLN, embeddings); the VLM side decays everything with its own weight decay, passed explicitly,
    unless `optim.no_decay_on_vlm`. `fused` selects AdamW's fused kernel (for CUDA parameters).
    """
    flow_named, vlm_named = list(flow_named), list(vlm_named)
    flow_ids = {id(p) for _, p in flow_named}
    shared = [n for n, p in vlm_named if id(p) in flow_ids]
    if shared:
        raise ValueError(f"parameters on both optimiser sides: {shared[:5]}")

    def make(named: list, side: OptimizerConfig, exempt: NoDecay | None, which: str) -> torch.optim.AdamW:
        groups = _groups(named, side.weight_decay, exempt)
        if not groups:
            raise ValueError(f"the {which} side has no trainable parameters; nothing for its optimiser to update")
        return torch.optim.AdamW(
            groups,
            lr=lr_at(0, side, max_steps),
            betas=side.betas,
            eps=side.eps,
            weight_decay=side.weight_decay,
            fused=fused or None,
        )

    return (
        make(flow_named, optim.flow, no_decay, "flow"),
        make(vlm_named, optim.vlm, no_decay if optim.no_decay_on_vlm else None, "vlm"),
    )

"""The learning-rate schedules (hand-computed points and a numpy reference) and the two-optimiser builder."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from flower_train.optim import build_optimizers, lr_at, multiplier, set_lr
from flower_train.train_config import OptimConfig, OptimizerConfig, ScheduleConfig, train_preset
from tests.helpers.model_factories import SPACES

PAPER = train_preset("flower").optim


def test_paper_flow_schedule_hand_computed() -> None:
    # T = 600k, phases [0.01, 0.39, 0.6] -> warm-up 6k, hold 234k, cosine decay 360k; 1e-5 -> 1e-4 -> 1e-5.
    f = PAPER.flow
    assert lr_at(0, f, 1) == pytest.approx(1e-5, rel=1e-12)
    assert lr_at(3_000, f, 1) == pytest.approx(5.5e-5, rel=1e-12)
    assert lr_at(6_000, f, 1) == pytest.approx(1e-4, rel=1e-12)
    assert lr_at(239_999, f, 1) == pytest.approx(1e-4, rel=1e-12)
    assert lr_at(240_000 + 180_000, f, 1) == pytest.approx(5.5e-5, rel=1e-12)  # half-way down the cosine
    assert lr_at(240_000 + 90_000, f, 1) == pytest.approx(1e-5 + 9e-5 * (1 + math.cos(math.pi / 4)) / 2, rel=1e-12)
    assert lr_at(600_000, f, 1) == pytest.approx(1e-5, rel=1e-12)
    assert lr_at(900_000, f, 1) == pytest.approx(1e-5, rel=1e-12)


def test_paper_vlm_schedule_hand_computed() -> None:
    # phases [0.1, 0.3, 0.6] -> warm-up 60k, hold 180k, decay 360k; 1e-7 -> 1e-5 -> 1e-6.
    v = PAPER.vlm
    assert lr_at(0, v, 1) == pytest.approx(1e-7, rel=1e-12)
    assert lr_at(30_000, v, 1) == pytest.approx(5.05e-6, rel=1e-12)
    assert lr_at(60_000, v, 1) == pytest.approx(1e-5, rel=1e-12)
    assert lr_at(420_000, v, 1) == pytest.approx(5.5e-6, rel=1e-12)
    assert lr_at(600_000, v, 1) == pytest.approx(1e-6, rel=1e-12)


def _numpy_tri_stage(k: np.ndarray, peak: float, init: float, final: float, phases, total: int) -> np.ndarray:
    w, h, d = (p * total for p in phases)
    warm = init + (peak - init) * k / w
    decay = final + (peak - final) * 0.5 * (1 + np.cos(np.pi * np.clip(k - w - h, 0, d) / d))
    return np.where(k < w, warm, np.where(k < w + h, peak, np.where(k < w + h + d, decay, final)))


@pytest.mark.parametrize("side", ["flow", "vlm"])
def test_tri_stage_matches_numpy_reference(side: str) -> None:
    cfg = getattr(PAPER, side)
    s = cfg.schedule
    ks = np.unique(np.concatenate([np.linspace(0, 700_000, 5001).astype(np.int64), [5_999, 6_000, 59_999, 60_000]]))
    ref = _numpy_tri_stage(
        ks.astype(np.float64), cfg.lr, s.init_scale * cfg.lr, s.final_scale * cfg.lr, s.phases, s.total_steps
    )
    got = np.array([lr_at(int(k), cfg, 1) for k in ks])
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0)


def test_inverse_sqrt_and_constant() -> None:
    side = OptimizerConfig(lr=1e-4, weight_decay=0.1, schedule=ScheduleConfig(kind="inverse_sqrt", init_scale=0.1))
    assert lr_at(0, side, 1) == pytest.approx(1e-5)
    assert lr_at(500, side, 1) == pytest.approx(1e-4 * (0.1 + 0.9 * 0.5))
    assert lr_at(1000, side, 1) == pytest.approx(1e-4)
    assert lr_at(401_000, side, 1) == pytest.approx(1e-4 / math.sqrt(2))
    assert lr_at(1_601_000, side, 1) == pytest.approx(1e-4 / math.sqrt(5))
    const = dataclasses.replace(side, schedule=ScheduleConfig(kind="constant"))
    assert {lr_at(k, const, 1) for k in (0, 10, 10**6)} == {1e-4}


def test_total_steps_none_follows_max_steps() -> None:
    s = ScheduleConfig(total_steps=None, phases=(0.1, 0.4, 0.5), init_scale=0.0, final_scale=0.0)
    assert multiplier(5, s, max_steps=100) == pytest.approx(0.5)
    assert multiplier(50, s, max_steps=100) == pytest.approx(1.0)
    assert multiplier(75, s, max_steps=100) == pytest.approx(0.5)
    assert multiplier(100, s, max_steps=100) == 0.0
    assert multiplier(5, s, max_steps=1000) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="optimiser step"):
        multiplier(-1, s, 100)


def _debug_policy():
    from flower_train.model.config import model_preset
    from flower_train.model.flower import FlowerPolicy

    torch.manual_seed(0)
    return FlowerPolicy(model_preset("debug"), SPACES[:2])


def test_build_optimizers_groups_and_step0_lrs() -> None:
    model = _debug_policy()
    optim = PAPER
    skip = model.no_weight_decay_names()
    opt_flow, opt_vlm = build_optimizers(
        model.named_flow_parameters(), model.named_vlm_parameters(), lambda n, p: n in skip, optim, 600_000
    )
    names = {id(p): n for n, p in model.named_parameters()}
    flow_groups = {g["name"]: g for g in opt_flow.param_groups}
    decay = {names[id(p)] for p in flow_groups["decay"]["params"]}
    plain = {names[id(p)] for p in flow_groups["no_decay"]["params"]}
    flow_names = {n for n, _ in model.named_flow_parameters()}
    assert decay | plain == flow_names and not decay & plain
    assert plain == flow_names & skip
    # Biases, norms and AdaLN are exempt; the big matrices are decayed.
    assert all(model.get_parameter(n).ndim >= 2 for n in decay)
    assert any("adaln" in n.lower() for n in plain)
    assert flow_groups["decay"]["weight_decay"] == 0.1 and flow_groups["no_decay"]["weight_decay"] == 0.0
    (vlm_group,) = opt_vlm.param_groups
    assert vlm_group["weight_decay"] == 0.001
    assert {names[id(p)] for p in vlm_group["params"]} == {n for n, _ in model.named_vlm_parameters()}
    assert all(g["lr"] == pytest.approx(1e-5) for g in opt_flow.param_groups)
    assert vlm_group["lr"] == pytest.approx(1e-7)
    assert opt_flow.defaults["betas"] == (0.9, 0.95) and opt_vlm.defaults["betas"] == (0.9, 0.99)


def test_vlm_weight_decay_is_actually_applied() -> None:
    # With zero gradients AdamW's update is the decoupled decay alone: p <- p * (1 - lr * wd).
    model = _debug_policy()
    optim = OptimConfig(
        flow=OptimizerConfig(lr=1e-2, weight_decay=0.1, schedule=ScheduleConfig(kind="constant")),
        vlm=OptimizerConfig(lr=1e-2, weight_decay=0.5, schedule=ScheduleConfig(kind="constant")),
    )
    _, opt_vlm = build_optimizers(
        model.named_flow_parameters(), model.named_vlm_parameters(), lambda n, p: False, optim, 1
    )
    name, p = next((n, p) for n, p in model.named_vlm_parameters() if p.ndim >= 2)
    before = p.detach().clone().numpy()
    for q in model.vlm_parameters():
        q.grad = torch.zeros_like(q)
    set_lr(opt_vlm, 1e-2)
    opt_vlm.step()
    np.testing.assert_allclose(p.detach().numpy(), before * (1 - 1e-2 * 0.5), rtol=1e-6, err_msg=name)


def test_build_optimizers_rejects_overlap_and_empty_side() -> None:
    lin = torch.nn.Linear(2, 2)
    named = list(lin.named_parameters())
    with pytest.raises(ValueError, match="both optimiser sides"):
        build_optimizers(named, named[:1], lambda n, p: False, PAPER, 10)
    with pytest.raises(ValueError, match="vlm side has no trainable"):
        build_optimizers(named, [], lambda n, p: False, PAPER, 10)

"""Rectified flow: time sampling, interpolation, loss and the Euler sampler, as pure functions.

Legend: B batch, H chunk length, A padded action width.

    z_t = (1 − t)·a + t·ε,  ε ~ N(0, I) on valid dims (0 elsewhere), t = 0 is data
    target velocity  u = ε − a
    loss_b = Σ m·(u − v)² / Σ m   over sample b's valid action dims (× valid steps, optional)
    sampling: z_1 = ε, z_{t−1/N} = z_t − (1/N)·v(z_t, t) for t = 1, (N−1)/N, ..., 1/N; clamp [−1, 1]

Randomness comes only from the `generator` argument (on the tensors' device), so a call is a pure
function of its inputs and the generator state.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

TIME_EPS = 1e-5


def sample_time(
    kind: str, batch: int, *, generator: torch.Generator | None = None, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Flow times t [B] in (0, 1).

    'uniform': t ~ U(0, 1) i.i.d. (the paper's hyperparameter table). 'logit_normal': t = sigmoid(N(0, 1))
    (the paper's text). 'stratified': one uniform offset u, t_i = (u + i/B) mod 1, so each batch covers
    [0, 1) evenly (the released code's 'uniform'; same marginal as 'uniform').
    """
    if kind == "uniform":
        t_B = torch.rand(batch, generator=generator, device=device)
    elif kind == "logit_normal":
        t_B = torch.sigmoid(torch.randn(batch, generator=generator, device=device))
    elif kind == "stratified":
        u = torch.rand(1, generator=generator, device=device)
        t_B = torch.remainder(u + torch.arange(batch, device=device) / batch, 1.0)
    else:
        raise ValueError(f"time sampling must be 'uniform', 'logit_normal' or 'stratified', got {kind!r}")
    return t_B.clamp(TIME_EPS, 1.0 - TIME_EPS)


def interpolate(a_BHA: torch.Tensor, eps_BHA: torch.Tensor, t_B: torch.Tensor) -> torch.Tensor:
    """z_t = (1 − t)·a + t·ε."""
    t = t_B.view(-1, *([1] * (a_BHA.dim() - 1))).to(a_BHA.dtype)
    return (1 - t) * a_BHA + t * eps_BHA


def loss_mask(dim_mask_BA: torch.Tensor, steps_valid_BH: torch.Tensor | None, horizon: int) -> torch.Tensor:
    """float [B, H, A]: 1 on valid dims (and valid steps when given)."""
    m = dim_mask_BA[:, None, :].expand(-1, horizon, -1)
    if steps_valid_BH is not None:
        m = m & steps_valid_BH[:, :, None]
    return m.float()


def flow_loss(
    v_BHA: torch.Tensor, a_BHA: torch.Tensor, eps_BHA: torch.Tensor, mask_BHA: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(batch mean, per-sample [B]) of the masked mean of (ε − a − v)²."""
    err = (eps_BHA.float() - a_BHA.float() - v_BHA.float()) ** 2 * mask_BHA
    per_sample_B = err.flatten(1).sum(1) / mask_BHA.flatten(1).sum(1).clamp_min(1.0)
    return per_sample_B.mean(), per_sample_B


def euler_sample(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    noise_BHA: torch.Tensor,
    steps: int,
    dim_mask_BA: torch.Tensor | None = None,
) -> torch.Tensor:
    """Integrate dz/dt = v from t = 1 (noise) to 0 with `steps` Euler steps; clamp to [−1, 1].

    `velocity(z_BHA, t_B)` returns v_BHA. Dims outside `dim_mask_BA` are held at zero.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    keep = None if dim_mask_BA is None else dim_mask_BA[:, None, :].to(noise_BHA.dtype)
    z = noise_BHA if keep is None else noise_BHA * keep
    dt = 1.0 / steps
    for i in range(steps, 0, -1):
        t_B = torch.full((z.shape[0],), i / steps, device=z.device, dtype=torch.float32)
        z = z - dt * velocity(z, t_B).to(z.dtype)
        if keep is not None:
            z = z * keep
    return z.clamp(-1.0, 1.0)

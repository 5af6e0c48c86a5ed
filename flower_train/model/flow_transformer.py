"""The Flow Transformer: AdaLN-modulated blocks over action tokens with cross-attention to the VLM.

Legend: B batch, H chunk length (action tokens), S context tokens, D flow_dim, K heads,
Hd head dim (D / K), F sinusoid features, M SwiGLU hidden width.

One block (pre-norm RMSNorm everywhere, no biases in attention or MLP):

    mod_B6D = adapter(c_BD) + global_B6D               six signals: shift/scale/gate ×(self-attn, MLP)
    x += gate_sa · SelfAttn(modulate(norm1_s(x)))      causal, QK-RMSNorm, 1D RoPE (split-half)
    x += CrossAttn(norm2(x), ctx, ctx_mask)            QK-RMSNorm, no RoPE, boolean key-padding mask
    x += gate_mlp · SwiGLU(modulate(norm3_s(x)))
    SwiGLU(h) = W2 · (RMSNorm(W1 h) ⊙ SiLU(RMSNorm(V1 h)))

modulate(x) = x·(1 + scale) + shift. norm1_s and norm3_s (the "dual" RMSNorm of the two modulated
branches) carry one weight per action space s, gathered per sample, so a sample's output never
depends on the other samples' spaces (`block_norms="shared"`: one weight, the released code).
`swiglu_inner_norm=False` drops the SwiGLU's two inner RMSNorms (the released code). All attention goes through
`torch.nn.functional.scaled_dot_product_attention` with boolean masks (True = attend): the
released code passed the cross-attention padding mask as a float, which adds 1/0 to the logits
instead of masking.
"""

from __future__ import annotations

import math
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn


def sinusoid(x_B: torch.Tensor, features: int, *, scale: float, max_period: float) -> torch.Tensor:
    """[cos | sin] features of scale·x with geometric frequencies 1 .. 1/max_period: [B, F]."""
    half = features // 2
    freqs_H = torch.exp(-math.log(max_period) * torch.arange(half, device=x_B.device, dtype=torch.float32) / half)
    args_BH = (scale * x_B.float())[:, None] * freqs_H[None, :]
    emb = torch.cat([torch.cos(args_BH), torch.sin(args_BH)], dim=-1)
    if features % 2:
        emb = F.pad(emb, (0, 1))
    return emb


class SinusoidEmbedder(nn.Module):
    """Scalar per sample -> sinusoid features -> MLP features→D (SiLU) D→D."""

    def __init__(self, dim: int, features: int, *, scale: float, max_period: float) -> None:
        super().__init__()
        self.features, self.scale, self.max_period = features, scale, max_period
        self.mlp = nn.Sequential(nn.Linear(features, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, x_B: torch.Tensor) -> torch.Tensor:
        emb_BF = sinusoid(x_B, self.features, scale=self.scale, max_period=self.max_period)
        return self.mlp(emb_BF.to(cast(nn.Linear, self.mlp[0]).weight.dtype))


def stateless_layer_norm(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Parameter-free LayerNorm over the last dim, so each condition term enters at unit scale."""
    return F.layer_norm(x, x.shape[-1:], eps=eps)


def modulate(x_BHD: torch.Tensor, shift_BD: torch.Tensor, scale_BD: torch.Tensor) -> torch.Tensor:
    return x_BHD * (1 + scale_BD[:, None, :]) + shift_BD[:, None, :]


def rope_tables(length: int, head_dim: int, theta: float, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin [H, Hd/2] for 1D RoPE at positions 0..H-1."""
    inv_freq = theta ** (-torch.arange(0, head_dim, 2, device=device, dtype=torch.float32) / head_dim)
    angles = torch.arange(length, device=device, dtype=torch.float32)[:, None] * inv_freq[None, :]
    return angles.cos(), angles.sin()


def apply_rope(x_BKHd: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Split-half rotation: pairs feature i with i + Hd/2."""
    x1, x2 = x_BKHd.float().chunk(2, dim=-1)
    out = torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)
    return out.to(x_BKHd.dtype)


class SelfAttention(nn.Module):
    """Causal multi-head self-attention over action tokens with QK-RMSNorm and RoPE."""

    def __init__(self, dim: int, heads: int, attn_dropout: float, resid_dropout: float) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.q_norm = nn.RMSNorm(self.head_dim, eps=1e-6)
        self.k_norm = nn.RMSNorm(self.head_dim, eps=1e-6)
        self.attn_dropout = attn_dropout
        self.resid_dropout = nn.Dropout(resid_dropout)

    def forward(self, x_BHD: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        B, H, D = x_BHD.shape
        q, k, v = self.qkv(x_BHD).view(B, H, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(self.q_norm(q), *rope), apply_rope(self.k_norm(k), *rope)
        p = self.attn_dropout if self.training else 0.0
        out_BKHd = F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=True)
        return self.resid_dropout(self.proj(out_BKHd.transpose(1, 2).reshape(B, H, D)))


class CrossAttention(nn.Module):
    """Multi-head cross-attention from action tokens to the VLM context, QK-RMSNorm, no RoPE."""

    def __init__(self, dim: int, heads: int, attn_dropout: float, resid_dropout: float) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.q_norm = nn.RMSNorm(self.head_dim, eps=1e-6)
        self.k_norm = nn.RMSNorm(self.head_dim, eps=1e-6)
        self.attn_dropout = attn_dropout
        self.resid_dropout = nn.Dropout(resid_dropout)

    def forward(self, x_BHD: torch.Tensor, ctx_BSD: torch.Tensor, ctx_mask_BS: torch.Tensor) -> torch.Tensor:
        B, H, D = x_BHD.shape
        S = ctx_BSD.shape[1]
        q = self.q_norm(self.q(x_BHD).view(B, H, self.heads, self.head_dim).transpose(1, 2))
        k, v = self.kv(ctx_BSD).view(B, S, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        k = self.k_norm(k)
        mask_B11S = ctx_mask_BS[:, None, None, :].to(torch.bool)
        p = self.attn_dropout if self.training else 0.0
        out_BKHd = F.scaled_dot_product_attention(q, k, v, attn_mask=mask_B11S, dropout_p=p)
        return self.resid_dropout(self.proj(out_BKHd.transpose(1, 2).reshape(B, H, D)))


class SwiGLU(nn.Module):
    """W2 · dropout(RMSNorm(W1 x) ⊙ SiLU(RMSNorm(V1 x))), no biases (the paper's equation).

    `inner_norm=False` gives the released code's W2 · dropout(W1 x ⊙ SiLU(V1 x)). W1 is `w_up`,
    V1 (the SiLU branch) `w_gate`, W2 `w_down`.
    """

    def __init__(self, dim: int, hidden: int, dropout: float, *, inner_norm: bool = True) -> None:
        super().__init__()
        self.w_gate = nn.Linear(dim, hidden, bias=False)
        self.w_up = nn.Linear(dim, hidden, bias=False)
        self.w_down = nn.Linear(hidden, dim, bias=False)
        self.dropout = nn.Dropout(dropout)
        self.norm_up: nn.Module = nn.RMSNorm(hidden, eps=1e-6) if inner_norm else nn.Identity()
        self.norm_gate: nn.Module = nn.RMSNorm(hidden, eps=1e-6) if inner_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        hidden = self.norm_up(self.w_up(x)) * F.silu(self.norm_gate(self.w_gate(x)))
        return self.w_down(self.dropout(hidden))


class SpaceRMSNorm(nn.Module):
    """RMSNorm whose weight is picked per sample by its action space: weight [n_spaces, D].

    y[b] = x[b] / sqrt(mean(x[b]²) + eps) · weight[space[b]]. Each sample reads only its own row, so
    the output is independent of the batch's other samples; rows of absent spaces get zero gradient.
    """

    def __init__(self, dim: int, n_spaces: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(n_spaces, dim))

    def forward(self, x_BHD: torch.Tensor, space_B: torch.Tensor) -> torch.Tensor:
        normed = F.rms_norm(x_BHD, x_BHD.shape[-1:], eps=self.eps)
        return normed * self.weight[space_B][:, None, :].to(normed.dtype)


class _SharedNorm(nn.RMSNorm):
    """nn.RMSNorm with SpaceRMSNorm's call signature (the space index is ignored)."""

    def forward(self, x: torch.Tensor, space_B: torch.Tensor | None = None) -> torch.Tensor:
        return super().forward(x)


class LowRankAdaLN(nn.Module):
    """A block's own modulation: SiLU -> Linear(D, r) -> Linear(r, 6·D)."""

    def __init__(self, dim: int, rank: int) -> None:
        super().__init__()
        self.down = nn.Linear(dim, rank)
        self.up = nn.Linear(rank, 6 * dim)

    def forward(self, c_BD: torch.Tensor) -> torch.Tensor:
        return self.up(self.down(F.silu(c_BD)))


class FlowBlock(nn.Module):
    """One Flow Transformer block (see module docstring)."""

    def __init__(
        self,
        dim: int,
        heads: int,
        mlp_hidden: int,
        adaln_rank: int,
        *,
        attn_dropout: float,
        resid_dropout: float,
        mlp_dropout: float,
        n_spaces: int = 1,
        per_space_norms: bool = True,
        swiglu_inner_norm: bool = True,
    ) -> None:
        super().__init__()
        self.norm1: nn.Module = SpaceRMSNorm(dim, n_spaces) if per_space_norms else _SharedNorm(dim, eps=1e-6)
        self.norm2 = nn.RMSNorm(dim, eps=1e-6)
        self.norm3: nn.Module = SpaceRMSNorm(dim, n_spaces) if per_space_norms else _SharedNorm(dim, eps=1e-6)
        self.self_attn = SelfAttention(dim, heads, attn_dropout, resid_dropout)
        self.cross_attn = CrossAttention(dim, heads, attn_dropout, resid_dropout)
        self.mlp = SwiGLU(dim, mlp_hidden, mlp_dropout, inner_norm=swiglu_inner_norm)
        self.adaln = LowRankAdaLN(dim, adaln_rank)

    def forward(
        self,
        x_BHD: torch.Tensor,
        c_BD: torch.Tensor,
        global_B6D: torch.Tensor,
        ctx_BSD: torch.Tensor,
        ctx_mask_BS: torch.Tensor,
        rope: tuple[torch.Tensor, torch.Tensor],
        space_B: torch.Tensor,
    ) -> torch.Tensor:
        mod_B6D = self.adaln(c_BD) + global_B6D
        shift1, scale1, gate1, shift2, scale2, gate2 = mod_B6D.chunk(6, dim=-1)
        x_BHD = x_BHD + gate1[:, None] * self.self_attn(modulate(self.norm1(x_BHD, space_B), shift1, scale1), rope)
        x_BHD = x_BHD + self.cross_attn(self.norm2(x_BHD), ctx_BSD, ctx_mask_BS)
        x_BHD = x_BHD + gate2[:, None] * self.mlp(modulate(self.norm3(x_BHD, space_B), shift2, scale2))
        return x_BHD


class FlowTransformer(nn.Module):
    """A stack of FlowBlocks sharing the condition, global modulation, context and RoPE tables."""

    def __init__(
        self,
        *,
        dim: int,
        layers: int,
        heads: int,
        mlp_hidden: int,
        adaln_rank: int,
        rope_theta: float,
        attn_dropout: float,
        resid_dropout: float,
        mlp_dropout: float,
        n_spaces: int = 1,
        per_space_norms: bool = True,
        swiglu_inner_norm: bool = True,
    ) -> None:
        super().__init__()
        self.dim, self.heads, self.rope_theta = dim, heads, rope_theta
        self.blocks = nn.ModuleList(
            FlowBlock(
                dim,
                heads,
                mlp_hidden,
                adaln_rank,
                attn_dropout=attn_dropout,
                resid_dropout=resid_dropout,
                mlp_dropout=mlp_dropout,
                n_spaces=n_spaces,
                per_space_norms=per_space_norms,
                swiglu_inner_norm=swiglu_inner_norm,
            )
            for _ in range(layers)
        )

    def forward(
        self,
        x_BHD: torch.Tensor,
        c_BD: torch.Tensor,
        global_B6D: torch.Tensor,
        ctx_BSD: torch.Tensor,
        ctx_mask_BS: torch.Tensor,
        space_B: torch.Tensor,
    ) -> torch.Tensor:
        rope = rope_tables(x_BHD.shape[1], self.dim // self.heads, self.rope_theta, x_BHD.device)
        for block in self.blocks:
            x_BHD = block(x_BHD, c_BD, global_B6D, ctx_BSD, ctx_mask_BS, rope, space_B)
        return x_BHD

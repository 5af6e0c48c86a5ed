"""Per-action-space heads: action encoders and decoders, global AdaLN controllers, proprio encoders.

Legend: B batch, H chunk length, A padded action width (Dmax), P padded proprio width, D flow_dim,
n samples of one action space, d that space's own dimension.

Actions arrive padded to A with zeros beyond each sample's own dimension. Every sample is routed
through the heads of its own space (batch['action_space'], an index into the soup's ordered list):

    encode   z_BHA[:, :, :d] -> MLP d→D→D (GELU)            -> x_BHD
    decode   x_BHD -> Linear D→d, zero-padded to A          -> v_BHA
    global   c_BD  -> SiLU → Linear(D, G·D, no bias), zero-init; the first 6·D are used -> [B, 6·D]
    proprio  p_BP (masked) -> MLP P→D→D (GELU), zeros for samples without proprio

Spaces absent from a batch are never touched, so their parameters get no gradient (a DDP trainer
needs `find_unused_parameters=True`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeAlias

import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from flower_data.action_spaces import ActionSpace


@dataclass(frozen=True, kw_only=True)
class ActionSpaceSpec:
    """One action space as the model sees it: the fields of a registry record
    (`flower_data.action_spaces.ActionSpace`) that shape the heads. The model is built from the
    soup's records, or from the dicts they were saved as (soup.json, an exported config.json)."""

    name: str
    """Registry tag, e.g. 'eef_delta'; names the heads in the state dict."""
    dim: int
    """Number of action dimensions."""
    gripper: tuple[int, ...] = ()
    """Indices of gripper dimensions (not normalised)."""

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"ActionSpaceSpec.name must be a non-empty identifier, got {self.name!r}")
        if not isinstance(self.dim, int) or self.dim <= 0:
            raise ValueError(f"ActionSpaceSpec.dim of {self.name!r} must be a positive int, got {self.dim!r}")
        bad = [g for g in self.gripper if not 0 <= g < self.dim]
        if bad:
            raise ValueError(f"ActionSpaceSpec.gripper of {self.name!r} has indices outside [0, {self.dim}): {bad}")

    @classmethod
    def coerce(cls, item: SpaceLike) -> ActionSpaceSpec:
        """From a spec, a dict {name, dim, gripper}, or any object with those attributes (a registry record)."""
        if isinstance(item, cls):
            return item
        get: Callable[..., Any] = (
            item.get if isinstance(item, Mapping) else lambda k, default=None: getattr(item, k, default)
        )
        return cls(name=str(get("name")), dim=int(get("dim")), gripper=tuple(int(g) for g in get("gripper", ()) or ()))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dim": self.dim, "gripper": list(self.gripper)}


SpaceLike: TypeAlias = "ActionSpaceSpec | ActionSpace | Mapping[str, Any]"
"""What the model accepts as an action space."""


def coerce_action_spaces(spaces: Sequence[SpaceLike]) -> tuple[ActionSpaceSpec, ...]:
    """Validate an ordered action-space list: non-empty, unique names."""
    specs = tuple(ActionSpaceSpec.coerce(s) for s in spaces)
    if not specs:
        raise ValueError("action_spaces must list at least one action space")
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"action_spaces has duplicate names {dup}")
    return specs


def route(
    space_B: torch.Tensor, n_spaces: int, fn: Callable[[int, torch.Tensor], torch.Tensor], out: torch.Tensor
) -> torch.Tensor:
    """out[i] = fn(space, idx)[k] for the samples idx of each present space (differentiable)."""
    for s in range(n_spaces):
        idx_n = (space_B == s).nonzero(as_tuple=True)[0]
        if idx_n.numel() == 0:
            continue
        out = out.index_copy(0, idx_n, fn(s, idx_n).to(out.dtype))
    return out


class _MLP(nn.Module):
    """Linear in→D, GELU, Linear D→D."""

    def __init__(self, d_in: int, dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, dim)
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class GlobalAdaLN(nn.Module):
    """One action space's controller shared by all blocks: SiLU -> Linear(D, G·D, no bias), zero-init."""

    def __init__(self, dim: int, signals: int) -> None:
        super().__init__()
        self.dim = dim
        self.linear = nn.Linear(dim, signals * dim, bias=False)
        nn.init.zeros_(self.linear.weight)

    def forward(self, c_nD: torch.Tensor) -> torch.Tensor:
        # Blocks consume six signals; with G = 9 the last three rows (the released code's unused
        # cross-attention signals) are kept for the parameter count and checkpoint shape only.
        return F.linear(F.silu(c_nD), self.linear.weight[: 6 * self.dim])


class ActionHeads(nn.Module):
    """Encoders, decoders, global AdaLN controllers (and proprio encoders) for each action space."""

    space_dims: torch.Tensor

    def __init__(
        self, spaces: Sequence[ActionSpaceSpec], *, dim: int, global_signals: int, proprio_dim: int = 0
    ) -> None:
        super().__init__()
        self.spaces = tuple(spaces)
        self.dim = dim
        self.max_action_dim = max(s.dim for s in self.spaces)
        self.register_buffer("space_dims", torch.tensor([s.dim for s in self.spaces]), persistent=False)
        self.encoders = nn.ModuleDict({s.name: _MLP(s.dim, dim) for s in self.spaces})
        self.decoders = nn.ModuleDict({s.name: nn.Linear(dim, s.dim) for s in self.spaces})
        self.global_adaln = nn.ModuleDict({s.name: GlobalAdaLN(dim, global_signals) for s in self.spaces})
        self.proprio_dim = proprio_dim
        self.proprio = nn.ModuleDict({s.name: _MLP(proprio_dim, dim) for s in self.spaces}) if proprio_dim else None

    def check_spaces(self, space_B: torch.Tensor) -> None:
        if space_B.dtype not in (torch.int64, torch.int32) or space_B.ndim != 1:
            raise ValueError(f"batch['action_space'] must be int64 [B], got {space_B.dtype} {tuple(space_B.shape)}")
        if not space_B.numel():
            return
        lo, hi = torch.stack(torch.aminmax(space_B)).tolist()  # one device->host sync, not two
        if lo < 0 or hi >= len(self.spaces):
            raise ValueError(
                f"batch['action_space'] holds indices outside [0, {len(self.spaces)}): the model knows "
                f"{[s.name for s in self.spaces]}"
            )

    def dim_mask(self, space_B: torch.Tensor, width: int) -> torch.Tensor:
        """bool [B, A]: True on each sample's own action dims."""
        dims_B = self.space_dims.to(space_B.device)[space_B]
        return torch.arange(width, device=space_B.device)[None, :] < dims_B[:, None]

    def encode(self, z_BHA: torch.Tensor, space_B: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        B, H, _ = z_BHA.shape
        out = z_BHA.new_zeros(B, H, self.dim, dtype=dtype)

        def enc(s: int, idx: torch.Tensor) -> torch.Tensor:
            spec = self.spaces[s]
            return self.encoders[spec.name](z_BHA[idx, :, : spec.dim].to(dtype))

        return route(space_B, len(self.spaces), enc, out)

    def decode(self, x_BHD: torch.Tensor, space_B: torch.Tensor, width: int) -> torch.Tensor:
        B, H, _ = x_BHD.shape
        out = x_BHD.new_zeros(B, H, width, dtype=torch.float32)

        def dec(s: int, idx: torch.Tensor) -> torch.Tensor:
            spec = self.spaces[s]
            return F.pad(self.decoders[spec.name](x_BHD[idx]).float(), (0, width - spec.dim))

        return route(space_B, len(self.spaces), dec, out)

    def global_modulation(self, c_BD: torch.Tensor, space_B: torch.Tensor) -> torch.Tensor:
        out = c_BD.new_zeros(c_BD.shape[0], 6 * self.dim)
        return route(space_B, len(self.spaces), lambda s, idx: self.global_adaln[self.spaces[s].name](c_BD[idx]), out)

    def encode_proprio(
        self, proprio_BP: torch.Tensor, mask_BP: torch.Tensor, space_B: torch.Tensor, dtype: torch.dtype
    ) -> torch.Tensor:
        """Proprio embedding [B, D]; zero rows for samples whose proprio mask is all False."""
        proprio = self.proprio
        if proprio is None:
            raise ValueError("this model was built with proprio_dim=0 and takes no proprio")
        if proprio_BP.shape[1] != self.proprio_dim:
            raise ValueError(f"batch['proprio'] has width {proprio_BP.shape[1]}, model expects {self.proprio_dim}")
        p_BP = (proprio_BP * mask_BP).to(dtype)
        has_B = mask_BP.any(dim=1)
        out = p_BP.new_zeros(p_BP.shape[0], self.dim)
        # Samples without proprio get a sentinel index no space matches, so they stay zero.
        space_or_none = torch.where(has_B, space_B, torch.full_like(space_B, -1))
        return route(space_or_none, len(self.spaces), lambda s, idx: proprio[self.spaces[s].name](p_BP[idx]), out)

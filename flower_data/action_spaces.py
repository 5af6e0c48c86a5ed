"""The registry of action spaces: a tag, its dimensions, gripper indices and kind.

The model holds one encoder, one decoder and one Global-AdaLN embedding per tag, so the tags a
soup uses fix the model's action heads. Everything per-dimension that the data path needs
(which dims are normalised, how a chunk is padded past an episode's end) is derived here from
``gripper`` and ``kind``, never written by hand per dataset.

A manifest's ``action_spaces:`` block adds spaces or overrides built-ins::

    action_spaces:
      joint_pos_bimanual: {dim: 14, gripper: [6, 13]}
      my_arm: {dim: 6, gripper: [5], kind: absolute, dim_names: [j0, j1, j2, j3, j4, gripper]}
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

Kind = Literal["relative", "absolute"]
KINDS: tuple[str, ...] = ("relative", "absolute")


@dataclass(frozen=True, kw_only=True)
class ActionSpace:
    """One action space. Gripper dims hold 0 = closed, 1 = open and are never normalised."""

    name: str
    """Tag; goes into the prompt as "Action Space: <name>"."""
    dim: int
    """Number of action dimensions."""
    gripper: tuple[int, ...]
    """Indices of gripper dimensions."""
    kind: Kind
    """``relative`` (deltas: padding past the end is zero motion) or ``absolute`` (targets: repeat)."""
    dim_names: tuple[str, ...]
    """A name per dimension, for reports and plots."""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"action space: name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.dim, int) or isinstance(self.dim, bool) or self.dim < 1:
            raise ValueError(f"action space {self.name!r}: dim must be a positive integer, got {self.dim!r}")
        for g in self.gripper:
            if not isinstance(g, int) or not 0 <= g < self.dim:
                raise ValueError(f"action space {self.name!r}: gripper index {g!r} is not in [0, {self.dim})")
        if len(set(self.gripper)) != len(self.gripper):
            raise ValueError(f"action space {self.name!r}: gripper indices repeat: {list(self.gripper)}")
        if self.kind not in KINDS:
            raise ValueError(f"action space {self.name!r}: kind must be one of {list(KINDS)}, got {self.kind!r}")
        if len(self.dim_names) != self.dim:
            raise ValueError(
                f"action space {self.name!r}: dim_names has {len(self.dim_names)} names for {self.dim} dims"
            )

    def norm_mask(self) -> np.ndarray:
        """bool [dim]: True where the dimension is normalised (every dim but the grippers)."""
        mask = np.ones(self.dim, dtype=bool)
        mask[list(self.gripper)] = False
        return mask

    def pad_repeat_mask(self) -> np.ndarray:
        """bool [dim]: True where a chunk past the episode end repeats the last value.

        Absolute dims and grippers repeat (hold the last target); relative dims of a delta space
        pad with zero motion (False)."""
        if self.kind == "absolute":
            return np.ones(self.dim, dtype=bool)
        return ~self.norm_mask()

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "dim": self.dim,
            "gripper": list(self.gripper),
            "kind": self.kind,
            "dim_names": list(self.dim_names),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActionSpace:
        return cls(
            name=d["name"],
            dim=d["dim"],
            gripper=tuple(d["gripper"]),
            kind=d["kind"],
            dim_names=tuple(d["dim_names"]),
        )


_EEF = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
_JOINTS = tuple(f"joint{i}" for i in range(7))

BUILTIN_SPACES: dict[str, ActionSpace] = {
    "eef_delta": ActionSpace(name="eef_delta", dim=7, gripper=(6,), kind="relative", dim_names=_EEF),
    "joint_pos": ActionSpace(name="joint_pos", dim=8, gripper=(7,), kind="absolute", dim_names=(*_JOINTS, "gripper")),
    "joint_pos_bimanual": ActionSpace(
        name="joint_pos_bimanual",
        dim=14,
        gripper=(6, 13),
        kind="absolute",
        dim_names=(
            *(f"left_joint{i}" for i in range(6)),
            "left_gripper",
            *(f"right_joint{i}" for i in range(6)),
            "right_gripper",
        ),
    ),
}

_SPACE_KEYS = {"dim", "gripper", "kind", "dim_names"}


def space_from_manifest(name: str, spec: Any, where: str) -> ActionSpace:
    """Build a space from a manifest ``action_spaces:`` entry; errors name ``where``."""
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where}: action space {name!r} must be a mapping with keys {sorted(_SPACE_KEYS)}")
    unknown = set(spec) - _SPACE_KEYS
    if unknown:
        raise ValueError(
            f"{where}: action space {name!r}: unknown key(s) {sorted(unknown)}; allowed {sorted(_SPACE_KEYS)}"
        )
    if "dim" not in spec:
        raise ValueError(f"{where}: action space {name!r}: field 'dim' is required")
    dim = spec["dim"]
    gripper = spec.get("gripper", [])
    if not isinstance(gripper, list):
        raise ValueError(f"{where}: action space {name!r}: field 'gripper' must be a list of indices")
    base = BUILTIN_SPACES.get(name)
    kind = spec.get("kind", base.kind if base else "absolute")
    if isinstance(dim, int) and not isinstance(dim, bool) and dim > 0:
        default_names = tuple("gripper" if i in gripper else f"a{i}" for i in range(dim))
    else:
        default_names = ()
    names = spec.get("dim_names", list(default_names))
    if not isinstance(names, list):
        raise ValueError(f"{where}: action space {name!r}: field 'dim_names' must be a list of strings")
    try:
        return ActionSpace(name=name, dim=dim, gripper=tuple(gripper), kind=kind, dim_names=tuple(map(str, names)))
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


class ActionSpaceRegistry(Mapping[str, ActionSpace]):
    """Built-in spaces plus a manifest's additions (which may override a built-in)."""

    def __init__(self, additions: Mapping[str, ActionSpace] | None = None) -> None:
        self._spaces: dict[str, ActionSpace] = {**BUILTIN_SPACES, **(additions or {})}

    def __getitem__(self, name: str) -> ActionSpace:
        try:
            return self._spaces[name]
        except KeyError:
            raise KeyError(f"unknown action space {name!r}; known: {sorted(self._spaces)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._spaces)

    def __len__(self) -> int:
        return len(self._spaces)

    def __repr__(self) -> str:
        return f"ActionSpaceRegistry({sorted(self._spaces)})"

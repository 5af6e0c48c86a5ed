"""The records that flow between readers, transforms and the build job.

read (sources/) ──► RawEpisode ──► standardize ──► Episode ──► normalise, chunk, shard
                         └──────────── Skip (reason) ─────────────┘  counted in the report

* ``ReadSlice``  one unit of work: a contiguous range of episodes of one dataset split.
  JSON-serialisable (``to_dict``/``from_dict``) so it can be shipped to a Ray task.
* ``RawEpisode`` what a reader yields: the source's step fields flattened to ``"a/b/c"`` keys,
  each of length T. Images stay encoded (``list[bytes]``) where the source stores them encoded
  (RLDS), or are ``uint8 [T, H, W, 3]`` arrays where it stores pixels (zarr, HDF5).
* ``Episode``    the standard episode after a named transform: canonical image views, float32
  actions ``[T, D]`` in the action space's layout (grippers absolute, 1 = open, 0 = closed),
  optional float32 proprio ``[T, P]``, one instruction string.
* ``Skip``       an episode that could not be used, with a short machine-readable ``reason``
  (counted per reason in the build report) and a human-readable ``detail``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from flower_data.skip_reasons import SkipReason

#: Images of one view over an episode: encoded frames, or decoded uint8 pixels [T, H, W, 3].
ImageSeq = Sequence[bytes] | np.ndarray


@dataclass(frozen=True, kw_only=True)
class ReadSlice:
    """Episodes ``[start, stop)`` of one split of one dataset source."""

    dataset: str
    """Manifest name of the dataset."""
    format: str
    """Source format tag (``rlds``, ``zarr``, ``libero_hdf5``)."""
    path: str
    """Resolved source path."""
    split: str
    """Split name inside the source (``train``)."""
    start: int
    """First episode index, counted over the whole split in its stored order."""
    stop: int
    """One past the last episode index."""
    file: str = ""
    """The input file this slice lies in, where the format has files (for messages)."""

    def __post_init__(self) -> None:
        if not 0 <= self.start <= self.stop:
            raise ValueError(f"ReadSlice for {self.dataset!r}: need 0 <= start <= stop, got {self.start}..{self.stop}")

    @property
    def num_episodes(self) -> int:
        return self.stop - self.start

    def label(self) -> str:
        where = f" ({self.file})" if self.file else ""
        return f"{self.dataset}[{self.split} {self.start}:{self.stop}]{where}"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ReadSlice:
        return cls(**d)


@dataclass(frozen=True, kw_only=True)
class RawEpisode:
    """One episode as stored in its source, flattened; no dataset-specific meaning applied."""

    dataset: str
    index: int
    """Position within the split (global, deterministic); becomes the shard key's episode number."""
    episode_id: str
    """Where it came from, for people: e.g. ``bridge-train.tfrecord-00003-of-00008 #5``."""
    steps: Mapping[str, np.ndarray | list[bytes]]
    """Flattened step fields, ``"observation/state"`` -> array ``[T, ...]`` (or encoded images)."""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    """Flattened episode metadata; byte strings decoded to ``str``."""

    @property
    def length(self) -> int:
        if not self.steps:
            return 0
        return len(next(iter(self.steps.values())))

    def field(self, key: str) -> np.ndarray | list[bytes]:
        """A step field by key, or ``EpisodeError`` naming dataset, episode and field."""
        try:
            return self.steps[key]
        except KeyError:
            raise EpisodeError(
                self.dataset,
                self.episode_id,
                key,
                SkipReason.MISSING_KEY,
                f"no step field {key!r}; the episode has {sorted(self.steps)}",
            ) from None


@dataclass(frozen=True, kw_only=True)
class Episode:
    """A standardised episode (see module docstring for the layout)."""

    dataset: str
    index: int
    episode_id: str
    images: Mapping[str, ImageSeq]
    """Canonical view (``primary``, ``secondary``, ``wrist``) -> frames, each of length T."""
    actions: np.ndarray
    """float32 [T, D] in the action space's layout."""
    proprio: np.ndarray | None
    """float32 [T, P] or None."""
    language: str
    metadata: Mapping[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass(frozen=True, kw_only=True)
class Skip:
    """An episode left out, with why. ``reason`` is a short category counted in the report."""

    dataset: str
    index: int
    episode_id: str
    reason: SkipReason
    """Category (``flower_data.skip_reasons``); a counter string (a ``Skip`` read back from JSON) is
    turned into its member, an unknown one is a ``ValueError``."""
    field: str | None = None
    """The offending field, where there is one."""
    detail: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "reason", SkipReason(self.reason))

    def message(self) -> str:
        f = f", field {self.field!r}" if self.field else ""
        return f"dataset {self.dataset!r}, episode {self.episode_id}{f}: {self.reason}: {self.detail}"


class EpisodeError(ValueError):
    """Bad data in one episode. Carries what a ``Skip`` needs, so callers can count instead."""

    def __init__(self, dataset: str, episode_id: str, field: str | None, reason: SkipReason, detail: str) -> None:
        self.dataset = dataset
        self.episode_id = episode_id
        self.field = field
        self.reason = reason
        self.detail = detail
        f = f", field {field!r}" if field else ""
        super().__init__(f"dataset {dataset!r}, episode {episode_id}{f}: {reason}: {detail}")

    def to_skip(self, index: int) -> Skip:
        return Skip(
            dataset=self.dataset,
            index=index,
            episode_id=self.episode_id,
            reason=self.reason,
            field=self.field,
            detail=self.detail,
        )

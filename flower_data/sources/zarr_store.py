"""Zarr reader: a replay-buffer style store (the kitchen data), zarr 3.x (reads v2 and v3 stores).

Layout: arrays ``data/<key>`` of shape ``(total_steps, ...)``, ``meta/episode_ends`` (int,
cumulative end index of each episode) and ``meta/language`` (one string per episode).

    ZarrSource(dataset, path, split="train", options)
      .step_keys()   the ``data/`` array names without the prefix, plus ``language_instruction``
      .plan(n)       episode ranges of at most n episodes (the store is one "file")
      .read(slice)   one block read per array for the whole slice, then split into episodes

Step keys (kitchen twin): ``image_top``, ``image_side`` (uint8 pixels ``[T, H, W, 3]``),
``joint_state``, ``gripper``, ``action``, and ``language_instruction`` (the episode's
``meta/language`` entry repeated per step, so a manifest maps it like any RLDS language key).
Metadata: ``language`` (str), ``episode`` (index in the store).

Arrays whose name starts with ``image`` (or that are 4-D) are images: uint8 with 3 channels is
required. Other arrays must be numeric. A zero-length episode, NaN/inf values, an array too short
for an episode's range and an unreadable chunk are per-episode problems (see ``_common``).
"""

from __future__ import annotations

from collections.abc import Collection, Iterator, Mapping
from typing import Any

import numpy as np

from flower_data.episode import EpisodeError, RawEpisode, ReadSlice, Skip
from flower_data.sources._common import (
    StepSpec,
    check_episode,
    check_errors_arg,
    check_keys,
    check_options,
    episode_ranges,
)

LANGUAGE_KEY = "language_instruction"


def _is_image(name: str, arr: Any) -> bool:
    return name.startswith("image") or len(arr.shape) == 4


class ZarrSource:
    """The one episode sequence of a zarr replay-buffer store."""

    format = "zarr"

    def __init__(self, dataset: str, path: str, split: str = "train", options: Mapping[str, Any] | None = None) -> None:
        import zarr

        check_options(dataset, self.format, options or {}, {})
        if split != "train":
            raise ValueError(f"dataset {dataset!r}: a zarr store has one split, 'train'; got split {split!r}")
        self.dataset, self.path, self.split = dataset, str(path), split
        try:
            root = zarr.open_group(str(path), mode="r")
            data: Any = root["data"]
            meta: Any = root["meta"]
            ends_arr = meta["episode_ends"]
        except (FileNotFoundError, KeyError, ValueError, TypeError) as e:
            raise ValueError(
                f"dataset {dataset!r}: {path} is not a replay-buffer zarr store "
                f"(needs groups data/ and meta/ with meta/episode_ends): {type(e).__name__}: {e}"
            ) from None
        self._arrays: dict[str, Any] = dict(data.arrays())
        if not self._arrays:
            raise ValueError(f"dataset {dataset!r}: {path} has no arrays under data/")
        ends = np.asarray(ends_arr[:])
        if ends.ndim != 1 or ends.dtype.kind not in "iu" or (ends < 0).any() or (np.diff(ends) < 0).any():
            raise ValueError(
                f"dataset {dataset!r}: {path} meta/episode_ends must be a 1-D non-decreasing array of "
                f"non-negative integers, got dtype {ends.dtype} shape {ends.shape}"
            )
        self._ends = ends.astype(np.int64)
        try:
            language = [str(s) for s in meta["language"][:]]
        except KeyError:
            language = [""] * len(self._ends)
        if len(language) != len(self._ends):
            raise ValueError(
                f"dataset {dataset!r}: {path} meta/language has {len(language)} entries for {len(self._ends)} episodes"
            )
        self._language = language
        self.step_specs: dict[str, StepSpec] = {}
        for name, arr in self._arrays.items():
            if _is_image(name, arr):
                h, w = (*arr.shape[1:3], 0, 0)[:2]
                self.step_specs[name] = StepSpec(kind="image", shape=(int(h), int(w), 3), dtype="uint8")
            else:
                self.step_specs[name] = StepSpec(kind="tensor", shape=tuple(int(d) for d in arr.shape[1:]))
        self.step_specs[LANGUAGE_KEY] = StepSpec(kind="text", dtype="str")

    def step_keys(self) -> set[str]:
        return set(self.step_specs)

    def num_episodes(self) -> int:
        return len(self._ends)

    def plan(self, max_episodes: int) -> list[ReadSlice]:
        return [
            ReadSlice(dataset=self.dataset, format=self.format, path=self.path, split=self.split, start=a, stop=b)
            for _, a, b in episode_ranges(self.dataset, [("", self.num_episodes())], max_episodes)
        ]

    def _bounds(self, i: int) -> tuple[int, int]:
        return (int(self._ends[i - 1]) if i > 0 else 0), int(self._ends[i])

    def read(
        self, part: ReadSlice, *, images: bool = True, errors: str = "raise", keys: Collection[str] | None = None
    ) -> Iterator[RawEpisode | Skip]:
        check_errors_arg(errors)
        wanted = check_keys(self.dataset, self.path, self.step_specs, keys)
        if part.stop > self.num_episodes():
            raise ValueError(
                f"dataset {self.dataset!r}: slice {part.label()} runs past the {self.num_episodes()} episodes"
            )
        if part.num_episodes == 0:
            return
        language = wanted is None or LANGUAGE_KEY in wanted
        arrays = [
            k
            for k, s in self.step_specs.items()
            if k != LANGUAGE_KEY and (images or s.kind != "image") and (wanted is None or k in wanted)
        ]
        lo, hi = self._bounds(part.start)[0], self._bounds(part.stop - 1)[1]
        blocks: dict[str, np.ndarray | None] = {}
        for key in arrays:
            try:
                blocks[key] = np.asarray(self._arrays[key][lo:hi])
            except Exception:  # an unreadable chunk: find the affected episodes one by one below
                blocks[key] = None
        specs = {k: self.step_specs[k] for k in arrays}
        for i in range(part.start, part.stop):
            episode_id = f"episode {i}"
            try:
                yield self._episode(i, episode_id, lo, arrays, blocks, specs, language)
            except EpisodeError as e:
                if errors == "raise":
                    raise
                yield e.to_skip(i)

    def _episode(
        self,
        i: int,
        episode_id: str,
        lo: int,
        keys: list[str],
        blocks: Mapping[str, np.ndarray | None],
        specs: Mapping[str, StepSpec],
        language: bool = True,
    ) -> RawEpisode:
        s, e = self._bounds(i)
        steps: dict[str, Any] = {}
        for key in keys:
            block = blocks[key]
            if block is not None:
                steps[key] = block[s - lo : e - lo]
                continue
            try:
                steps[key] = np.asarray(self._arrays[key][s:e])
            except Exception as err:
                raise EpisodeError(
                    self.dataset,
                    episode_id,
                    key,
                    "corrupt_record",
                    f"data/{key}[{s}:{e}] unreadable: {type(err).__name__}: {err}",
                ) from None
        if language:
            steps[LANGUAGE_KEY] = np.array([self._language[i]] * (e - s), dtype=str)
        check_episode(self.dataset, episode_id, steps, specs)
        return RawEpisode(
            dataset=self.dataset,
            index=i,
            episode_id=episode_id,
            steps=steps,
            metadata={"language": self._language[i], "episode": i},
        )

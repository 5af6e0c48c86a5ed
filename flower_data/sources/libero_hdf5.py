"""Raw LIBERO HDF5 reader (h5py): one task file, or a folder of ``*.hdf5`` task files.

Layout: ``data/demo_N/{obs/agentview_rgb, obs/eye_in_hand_rgb, obs/ee_states, obs/gripper_states,
obs/joint_states, ..., actions, rewards, dones}``; the instruction is in the ``problem_info``
JSON attribute of ``data``.

    LiberoHdf5Source(dataset, path, split="train", options)
      .step_keys()   the datasets of the first demo of the first file (``obs/agentview_rgb``,
                     ``actions``, ...) plus ``language_instruction`` (from ``problem_info``)
      .plan(n)       per file, ranges of at most n demos; ``ReadSlice.file`` names the file
      .read(slice)   demos in file order (files sorted by name), ``demo_N`` sorted by N

Episodes are numbered over the files in sorted order; ``episode_id`` is ``<file>/data/demo_N``.
Metadata: ``language_instruction``, ``problem_info`` (the parsed JSON), ``file``, ``demo``.
The first demo fixes what every demo must have: same keys, dtypes and per-step shapes; images
(``*_rgb`` or 4-D arrays) are uint8 pixels ``[T, H, W, 3]``, still upside down as LIBERO stores them.
A file that cannot be opened, or lacks ``problem_info``, fails at plan time (ValueError naming it).
"""

from __future__ import annotations

import json
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from flower_data.episode import EpisodeError, RawEpisode, ReadSlice, Skip
from flower_data.skip_reasons import SkipReason
from flower_data.sources.checks import (
    StepSpec,
    check_episode,
    check_errors_arg,
    check_keys,
    check_options,
    episode_ranges,
)

LANGUAGE_KEY = "language_instruction"


def _demo_number(name: str) -> int:
    prefix, _, num = name.partition("_")
    return int(num) if prefix == "demo" and num.isdigit() else -1


class LiberoHdf5Source:
    """Demos of one or more raw LIBERO task files."""

    format = "libero_hdf5"

    def __init__(self, dataset: str, path: str, split: str = "train", options: Mapping[str, Any] | None = None) -> None:
        check_options(dataset, self.format, options or {}, {})
        if split != "train":
            raise ValueError(f"dataset {dataset!r}: raw LIBERO files have one split, 'train'; got split {split!r}")
        self.dataset, self.path, self.split = dataset, str(path), split
        p = Path(path)
        self._paths = sorted(p.glob("*.hdf5")) if p.is_dir() else [p]
        if not self._paths or not all(f.is_file() for f in self._paths):
            raise ValueError(f"dataset {dataset!r}: {path} is not a LIBERO .hdf5 file or a folder of them")
        self._index: list[tuple[Path, list[str], str, dict[str, Any]]] | None = None
        self.step_specs = self._specs_of_first_demo(self._paths[0])

    def _open(self, path: Path) -> Any:
        import h5py

        try:
            return h5py.File(path, "r")
        except OSError as e:
            raise ValueError(f"dataset {self.dataset!r}: cannot open HDF5 file {path}: {e}") from None

    def _demos(self, f: Any, path: Path) -> tuple[list[str], str, dict[str, Any]]:
        if "data" not in f:
            raise ValueError(f"dataset {self.dataset!r}: {path} has no 'data' group")
        try:
            info = json.loads(f["data"].attrs["problem_info"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"dataset {self.dataset!r}: {path} data.attrs['problem_info'] is not JSON: {e}") from None
        demos = sorted((k for k in f["data"] if _demo_number(k) >= 0), key=_demo_number)
        return demos, str(info.get("language_instruction", "")), info

    def _specs_of_first_demo(self, path: Path) -> dict[str, StepSpec]:
        with self._open(path) as f:
            demos, _, _ = self._demos(f, path)
            if not demos:
                raise ValueError(f"dataset {self.dataset!r}: {path} has no data/demo_N groups")
            specs: dict[str, StepSpec] = {}

            def visit(name: str, obj: Any) -> None:
                if not hasattr(obj, "shape"):
                    return
                if name.endswith("_rgb") or len(obj.shape) == 4:
                    specs[name] = StepSpec(kind="image", shape=(*obj.shape[1:3], 3), dtype="uint8")
                else:
                    specs[name] = StepSpec(kind="tensor", shape=tuple(obj.shape[1:]), dtype=str(obj.dtype))

            f["data"][demos[0]].visititems(visit)
        specs[LANGUAGE_KEY] = StepSpec(kind="text", dtype="str")
        return specs

    def step_keys(self) -> set[str]:
        return set(self.step_specs)

    def _files(self) -> list[tuple[Path, list[str], str, dict[str, Any]]]:
        if self._index is None:
            index = []
            for path in self._paths:
                with self._open(path) as f:
                    index.append((path, *self._demos(f, path)))
            self._index = index
        return self._index

    def num_episodes(self) -> int:
        return sum(len(demos) for _, demos, _, _ in self._files())

    def plan(self, max_episodes: int) -> list[ReadSlice]:
        counts = [(p.name, len(demos)) for p, demos, _, _ in self._files()]
        return [
            ReadSlice(
                dataset=self.dataset, format=self.format, path=self.path, split=self.split, start=a, stop=b, file=name
            )
            for name, a, b in episode_ranges(self.dataset, counts, max_episodes)
        ]

    def read(
        self, part: ReadSlice, *, images: bool = True, errors: str = "raise", keys: Collection[str] | None = None
    ) -> Iterator[RawEpisode | Skip]:
        check_errors_arg(errors)
        wanted = check_keys(self.dataset, self.path, self.step_specs, keys)
        if part.stop > self.num_episodes():
            raise ValueError(
                f"dataset {self.dataset!r}: slice {part.label()} runs past the {self.num_episodes()} episodes"
            )
        specs = {
            k: s
            for k, s in self.step_specs.items()
            if (images or s.kind != "image") and (wanted is None or k in wanted)
        }
        offset = 0
        for path, demos, instruction, info in self._files():
            a, b = max(part.start, offset), min(part.stop, offset + len(demos))
            if a < b:
                with self._open(path) as f:
                    for i in range(a, b):
                        demo = demos[i - offset]
                        try:
                            yield self._episode(f["data"][demo], path, demo, i, instruction, info, specs)
                        except EpisodeError as e:
                            if errors == "raise":
                                raise
                            yield e.to_skip(i)
            offset += len(demos)

    def _episode(
        self,
        group: Any,
        path: Path,
        demo: str,
        index: int,
        instruction: str,
        info: dict[str, Any],
        specs: Mapping[str, StepSpec],
    ) -> RawEpisode:
        episode_id = f"{path.name}/data/{demo}"
        steps: dict[str, Any] = {}
        for key in specs:
            if key == LANGUAGE_KEY or key not in group:
                continue  # an absent key is reported by check_episode as missing_key
            try:
                steps[key] = np.asarray(group[key][()])
            except Exception as e:  # h5py raises OSError/KeyError/... for damaged chunks
                raise EpisodeError(
                    self.dataset, episode_id, key, SkipReason.CORRUPT_RECORD, f"unreadable: {type(e).__name__}: {e}"
                ) from None
        if LANGUAGE_KEY in specs:  # one instruction per demo, repeated over its steps
            length = max((len(v) for v in steps.values()), default=None)
            if length is None:  # no other field read: the steps counted from the arrays' shapes
                length = max((group[k].shape[0] for k in self.step_specs if k in group), default=0)
            steps[LANGUAGE_KEY] = np.array([instruction] * length, dtype=str)
        check_episode(self.dataset, episode_id, steps, specs)
        return RawEpisode(
            dataset=self.dataset,
            index=index,
            episode_id=episode_id,
            steps=steps,
            metadata={"language_instruction": instruction, "problem_info": info, "file": path.name, "demo": demo},
        )

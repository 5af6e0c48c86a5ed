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

On object storage (``path`` an ``s3://``, ``gs://``, ``hf://`` or ``http(s)://`` location of
``flower_data.fs``: a file, or a folder listed for its ``*.hdf5``) h5py reads a ``RangeFile``: a
seekable file over ``fs.open_input`` that fetches aligned 64 KiB blocks and keeps the last 64
(HDF5's own metadata reads are small and scattered) and reads larger requests directly, so a read
fetches the file's metadata and the datasets the entry uses, not the file. A storage failure that
is not about the data (credentials, network) is an ``fs.StorageError``, never a Skip.
"""

from __future__ import annotations

import contextlib
import io
import json
from collections import OrderedDict
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from flower_data import fs
from flower_data.episode import EpisodeError, RawEpisode, ReadSlice, Skip
from flower_data.skip_reasons import SkipReason
from flower_data.sources.checks import (
    StepSpec,
    check_episode,
    check_options,
    plan_slices,
    read_specs,
)

LANGUAGE_KEY = "language_instruction"


class RangeFile(io.RawIOBase):
    """A read-only, seekable file over ``fs.open_input(location)`` for h5py: requests under ``block``
    bytes are served from whole aligned blocks (the last ``keep`` are kept), larger ones are read as
    asked. ``fetched`` counts the bytes read from the store."""

    def __init__(self, location: str, *, block: int = 64 << 10, keep: int = 64) -> None:
        super().__init__()
        self.location, self.block, self.keep = location, block, keep
        self._f = fs.open_input(location)
        self.size = int(self._f.seek(0, 2))
        self._pos = 0
        self._blocks: OrderedDict[int, bytes] = OrderedDict()
        self.fetched = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self.size}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def _fetch(self, offset: int, n: int) -> bytes:
        try:
            self._f.seek(offset)
            data = self._f.read(n)
        except OSError as e:
            raise fs.StorageError(f"cannot read {fs.display(self.location)} (bytes {offset}+{n}): {e}") from e
        self.fetched += len(data)
        return bytes(data)

    def _block(self, i: int) -> bytes:
        data = self._blocks.pop(i, None)
        if data is None:
            data = self._fetch(i * self.block, min(self.block, self.size - i * self.block))
            if len(self._blocks) >= self.keep:
                self._blocks.popitem(last=False)
        self._blocks[i] = data
        return data

    def readinto(self, buffer: Any) -> int:
        out = memoryview(buffer).cast("B")
        n = max(0, min(len(out), self.size - self._pos))
        if n >= self.block:
            out[:n] = self._fetch(self._pos, n)
        else:
            done = 0
            while done < n:
                pos = self._pos + done
                data = self._block(pos // self.block)
                a = pos % self.block
                k = min(n - done, len(data) - a)
                out[done : done + k] = data[a : a + k]
                done += k
        self._pos += n
        return n

    def close(self) -> None:
        if not self.closed:
            self._f.close()
            self._blocks.clear()
        super().close()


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
        self._remote = fs.is_remote(self.path)
        if self._remote:
            if fs.is_dir(self.path):
                self._paths = [fs.join(self.path, n) for n in fs.list_files(self.path) if n.endswith(".hdf5")]
            else:
                self._paths = [self.path] if fs.stat(self.path) is not None else []
        else:
            p = Path(path)
            self._paths = [str(f) for f in sorted(p.glob("*.hdf5"))] if p.is_dir() else [str(p)]
            if not all(Path(f).is_file() for f in self._paths):
                self._paths = []
        if not self._paths:
            raise ValueError(
                f"dataset {dataset!r}: {fs.display(self.path)} is not a LIBERO .hdf5 file or a folder of them"
            )
        self._index: list[tuple[str, list[str], str, dict[str, Any]]] | None = None
        self.step_specs = self._specs_of_first_demo(self._paths[0])

    @contextlib.contextmanager
    def _open(self, path: str) -> Iterator[Any]:
        """The HDF5 file at ``path``, open for reading (remote: over a ``RangeFile``)."""
        import h5py

        with contextlib.ExitStack() as stack:
            try:
                raw = stack.enter_context(RangeFile(path)) if self._remote else None
                f = stack.enter_context(h5py.File(raw if raw is not None else path, "r"))
            except fs.StorageError:
                raise
            except OSError as e:
                raise ValueError(f"dataset {self.dataset!r}: cannot open HDF5 file {fs.display(path)}: {e}") from None
            yield f

    def _demos(self, f: Any, path: str) -> tuple[list[str], str, dict[str, Any]]:
        if "data" not in f:
            raise ValueError(f"dataset {self.dataset!r}: {path} has no 'data' group")
        try:
            info = json.loads(f["data"].attrs["problem_info"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"dataset {self.dataset!r}: {path} data.attrs['problem_info'] is not JSON: {e}") from None
        demos = sorted((k for k in f["data"] if _demo_number(k) >= 0), key=_demo_number)
        return demos, str(info.get("language_instruction", "")), info

    def _specs_of_first_demo(self, path: str) -> dict[str, StepSpec]:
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

    def _files(self) -> list[tuple[str, list[str], str, dict[str, Any]]]:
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
        return plan_slices(self, [(fs.basename(p), len(demos)) for p, demos, _, _ in self._files()], max_episodes)

    def read(
        self, part: ReadSlice, *, images: bool = True, errors: str = "raise", keys: Collection[str] | None = None
    ) -> Iterator[RawEpisode | Skip]:
        _, specs = read_specs(self, part, images=images, errors=errors, keys=keys)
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
        path: str,
        demo: str,
        index: int,
        instruction: str,
        info: dict[str, Any],
        specs: Mapping[str, StepSpec],
    ) -> RawEpisode:
        name = fs.basename(path)
        episode_id = f"{name}/data/{demo}"
        steps: dict[str, Any] = {}
        for key in specs:
            if key == LANGUAGE_KEY or key not in group:
                continue  # an absent key is reported by check_episode as missing_key
            try:
                steps[key] = np.asarray(group[key][()])
            except fs.StorageError:
                raise  # credentials, network: not the data's fault, so not a Skip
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
            metadata={"language_instruction": instruction, "problem_info": info, "file": name, "demo": demo},
        )

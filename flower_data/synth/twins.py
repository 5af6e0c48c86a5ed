"""Synthetic twins of the soup's source datasets, in their true on-disk layouts (tests, demo).

    generate(dataset, episodes, seed) ──► list[TwinEpisode]   the exact values, in memory
    write(dataset, out, episodes, seed) ──► Path              one twin on disk
    write_all(out, episodes, seed) ──► {dataset: Path}        all ten (the soup's eight, raw LIBERO, LeRobot)

Layouts (feature keys, dtypes, image sizes and encodings follow the real releases' ``features.json``;
the formats are described in docs/datasets.md):

* RLDS (TFDS TFRecord), ``<out>/<name>/<version>/``: ``bridge_dataset`` 1.0.0,
  ``fractal20220817_data`` 0.1.0, ``cmu_play_fusion`` 0.1.0, ``dobbe`` 0.1.0, ``droid`` 1.0.1,
  ``libero_10_no_noops`` 1.0.0, ``libero_goal_no_noops`` 1.0.0. Written with
  ``store_as_tfds_dataset`` (shuffling off, so stored order == generated order) in several file
  shards, so the build job can split by file.
* ``<out>/real_kitchen_lang.zarr``: ``data/{image_top,image_side,joint_state,gripper,action}``,
  ``meta/episode_ends``, ``meta/language``.
* ``<out>/libero_hdf5/<task>_demo.hdf5``: ``data/demo_N/{obs/..., actions, rewards, dones}`` and
  the ``problem_info`` JSON attribute of ``data``.
* ``<out>/so100_pickplace/``: a LeRobot v3.0 dataset (``meta/``, ``data/`` parquet, ``videos/`` H.264
  mp4), several episodes per file (``flower_data.synth.lerobot``).

Determinism: every dataset draws from ``numpy.random.default_rng([seed, <dataset number>])``, so
a twin depends only on (dataset, episodes, seed); TFRecord, zarr chunk, HDF5, parquet and mp4 bytes repeat.

CPU example::

    python -m flower_data.synth --out data/demo --episodes 6 --seed 0
    python -m flower_data.synth --out data/bench --only bridge_dataset --episodes 80 --images photo
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flower_data.sources.checks import StepSpec
from flower_data.synth.lerobot import LEROBOT, lerobot_episode, write_lerobot
from flower_data.synth.photo import IMAGE_STYLES, photo_images
from flower_data.synth.specs import RLDS_SPECS, RldsSpec
from flower_data.synth.values import kitchen_episode, libero_hdf5_episode, rlds_episode

__all__ = [
    "DATASETS",
    "IMAGE_STYLES",
    "KITCHEN",
    "LEROBOT",
    "LIBERO_HDF5",
    "LIBERO_HDF5_TASK",
    "RLDS_SPECS",
    "RldsSpec",
    "TwinEpisode",
    "episode_lengths",
    "generate",
    "main",
    "tfds_features",
    "write",
    "write_all",
    "write_kitchen",
    "write_lerobot",
    "write_libero_hdf5",
    "write_rlds",
]

KITCHEN = "real_kitchen_lang"
LIBERO_HDF5 = "libero_hdf5"
LIBERO_HDF5_TASK = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"
#: Every twin, in the order ``write_all`` writes them; the number is the dataset's rng stream.
DATASETS: tuple[str, ...] = (*RLDS_SPECS, KITCHEN, LIBERO_HDF5, LEROBOT)


@dataclass(frozen=True, kw_only=True)
class TwinEpisode:
    """One generated episode: exactly what is written (images as uint8 pixels, before encoding)."""

    key: str
    """Unique key within the dataset (the TFDS example key; the HDF5 demo name)."""
    steps: Mapping[str, np.ndarray]
    """Flattened step fields as the project's reader yields them, each of length T; text fields
    are unicode arrays, images uint8 [T, H, W, 3]."""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    """Flattened episode-level fields (RLDS ``episode_metadata/...``; kitchen ``language``)."""

    @property
    def length(self) -> int:
        return len(next(iter(self.steps.values())))


def episode_lengths(rng: np.random.Generator, episodes: int) -> list[int]:
    """Variable lengths: the first episode is shorter than a 20-step chunk, the second longer
    than 40, the rest spread over 8..55 (so padding and multi-chunk paths both get exercised)."""
    lengths = [int(v) for v in rng.integers(8, 56, size=episodes)]
    if episodes >= 1:
        lengths[0] = int(rng.integers(8, 18))
    if episodes >= 2:
        lengths[1] = int(rng.integers(42, 56))
    return lengths


def generate(dataset: str, episodes: int = 6, seed: int = 0, *, images: str = "gradient") -> list[TwinEpisode]:
    """The episodes of ``dataset``'s twin, in stored order, deterministic for ``seed``. ``images``
    is one of ``IMAGE_STYLES``: ``"gradient"`` (the default, the demo's) or ``"photo"``, camera-like
    frames of about 20 KB as JPEG (:mod:`flower_data.synth.photo`) with the same non-image values."""
    if images not in IMAGE_STYLES:
        raise ValueError(f"synth: unknown image style {images!r}; known: {list(IMAGE_STYLES)}")
    if images == "photo" and dataset in DATASETS:
        with photo_images([seed, DATASETS.index(dataset)]):
            return _generate(dataset, episodes, seed)
    return _generate(dataset, episodes, seed)


def _generate(dataset: str, episodes: int, seed: int) -> list[TwinEpisode]:
    if dataset not in DATASETS:
        raise ValueError(f"synth: unknown dataset {dataset!r}; known: {list(DATASETS)}")
    if episodes < 1:
        raise ValueError(f"synth: episodes must be >= 1, got {episodes}")
    rng = np.random.default_rng([seed, DATASETS.index(dataset)])
    lengths = episode_lengths(rng, episodes)
    out = []
    for i, length in enumerate(lengths):
        if dataset == KITCHEN:
            steps, meta = kitchen_episode(rng, i, length)
            key = f"episode_{i:06d}"
        elif dataset == LEROBOT:
            steps, meta = lerobot_episode(rng, i, length, first_index=sum(lengths[:i]))
            key = f"episode_{i:06d}"
        elif dataset == LIBERO_HDF5:
            steps, meta = libero_hdf5_episode(rng, i, length)
            key = f"demo_{i}"
        else:
            steps, meta = rlds_episode(dataset, rng, i, length)
            key = f"{dataset}_{i:06d}"
        out.append(TwinEpisode(key=key, steps=steps, metadata=meta))
    return out


# ---------------------------------------------------------------------------------------------
# writers


def _nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    nested: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, leaf = key.split("/")
        node = nested
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return nested


def _tfds_feature(spec: StepSpec) -> Any:
    import tensorflow_datasets as tfds

    f = tfds.features
    if spec.kind == "image":
        return f.Image(shape=spec.shape, dtype=np.uint8, encoding_format=spec.encoding)
    if spec.kind == "text":
        return f.Text()
    if spec.shape == ():
        return f.Scalar(dtype=np.dtype(spec.dtype))
    return f.Tensor(shape=spec.shape, dtype=np.dtype(spec.dtype))


def tfds_features(spec: RldsSpec) -> Any:
    """The ``tfds.features.FeaturesDict`` of an RLDS spec (``steps`` as a ``Dataset``)."""
    import tensorflow_datasets as tfds

    steps = _nest({k: _tfds_feature(v) for k, v in spec.steps.items()})
    top = _nest({k: _tfds_feature(v) for k, v in spec.episode.items()})
    return tfds.features.FeaturesDict({"steps": tfds.features.Dataset(steps), **top})


def _to_tfds_example(ep: TwinEpisode, spec: RldsSpec) -> dict[str, Any]:
    steps: dict[str, Any] = {}
    for k, v in ep.steps.items():
        # Text goes in as Python str; everything else as the generated array (float64 included:
        # TFDS stores it as float32, which is why the generators round float64 values to float32).
        steps[k] = [str(s) for s in v] if spec.steps[k].kind == "text" else v
    return {"steps": _nest(steps), **_nest(dict(ep.metadata))}


def _quiet_tf() -> None:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow as tf

    with contextlib.suppress(RuntimeError, ValueError):  # devices already initialised by the caller
        tf.config.set_visible_devices([], "GPU")
    import tensorflow_datasets as tfds

    tfds.disable_progress_bar()
    import absl.logging

    absl.logging.set_verbosity(absl.logging.ERROR)


def default_num_shards(episodes: int) -> int:
    """Two episodes per TFRecord file, at most four files: several files at any demo size."""
    return max(1, min(4, (episodes + 1) // 2))


def _canonicalise_tfrecords(folder: Path) -> None:
    """Re-serialise every record deterministically. TFDS writes ``tf.train.Example`` feature maps
    in hash order, which changes between processes; sorted keys make the files byte-identical
    for a seed (same records, same sizes, so ``dataset_info.json`` stays valid)."""
    import tensorflow as tf

    for path in sorted(folder.glob("*.tfrecord-*")):
        records = [r.numpy() for r in tf.data.TFRecordDataset(str(path))]
        tmp = path.with_name(path.name + ".tmp")
        with tf.io.TFRecordWriter(str(tmp)) as w:
            for raw in records:
                w.write(tf.train.Example.FromString(raw).SerializeToString(deterministic=True))
        os.replace(tmp, path)


def write_rlds(
    out: str | Path,
    spec: RldsSpec,
    episodes: list[TwinEpisode],
    *,
    num_shards: int | None = None,
) -> Path:
    """Write ``episodes`` as TFDS dataset ``spec.name``/``spec.version`` under ``out``; returns
    ``<out>/<name>/<version>``. Replaces an existing twin atomically (temp dir, then rename)."""
    _quiet_tf()
    import tensorflow_datasets as tfds

    out = Path(out)
    final = out / spec.name / spec.version
    final.parent.mkdir(parents=True, exist_ok=True)
    shards = num_shards or default_num_shards(len(episodes))
    with (
        tempfile.TemporaryDirectory(dir=out, prefix=f".synth-{spec.name}-") as tmp,
        contextlib.redirect_stdout(io.StringIO()),  # TFDS prints "Downloading and preparing ..."
    ):
        tfds.dataset_builders.store_as_tfds_dataset(
            name=spec.name,
            version=spec.version,
            features=tfds_features(spec),
            split_datasets={"train": [(ep.key, _to_tfds_example(ep, spec)) for ep in episodes]},
            data_dir=tmp,
            description=f"FLOWER synthetic twin of {spec.name} {spec.version} (flower_data.synth)",
            disable_shuffling=True,
            download_config=tfds.download.DownloadConfig(num_shards=shards),
        )
        staged = Path(tmp) / spec.name / spec.version
        _canonicalise_tfrecords(staged)
        if final.exists():
            shutil.rmtree(final)
        os.replace(staged, final)
    return final


def write_kitchen(out: Path, episodes: list[TwinEpisode]) -> Path:
    """Write ``episodes`` as the kitchen zarr store ``<out>/real_kitchen_lang.zarr`` (atomic)."""
    import zarr

    final = out / f"{KITCHEN}.zarr"
    tmp = out / f".{KITCHEN}.zarr.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    group = zarr.open_group(str(tmp), mode="w")
    keys = list(episodes[0].steps)
    for key in keys:
        arr = np.concatenate([ep.steps[key] for ep in episodes])
        rows = 16 if arr.ndim == 4 else 1024
        a = group.create_array(f"data/{key}", shape=arr.shape, dtype=arr.dtype, chunks=(rows, *arr.shape[1:]))
        a[:] = arr
    ends = np.cumsum([ep.length for ep in episodes]).astype(np.int64)
    group.create_array("meta/episode_ends", shape=ends.shape, dtype=np.int64)[:] = ends
    lang = np.array([ep.metadata["language"] for ep in episodes], dtype=str)
    group.create_array("meta/language", shape=lang.shape, dtype=str)[:] = lang
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def write_libero_hdf5(out: Path, episodes: list[TwinEpisode], task: str = LIBERO_HDF5_TASK) -> Path:
    """Write ``episodes`` as raw LIBERO task file ``<out>/libero_hdf5/<task>_demo.hdf5`` (atomic)."""
    import h5py

    folder = out / LIBERO_HDF5
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"{task}_demo.hdf5"
    tmp = folder / f".{task}_demo.hdf5.tmp"
    instruction = episodes[0].metadata["language_instruction"]
    problem_info = {
        "problem_name": "libero_kitchen_tabletop_manipulation",
        "domain_name": "robosuite",
        "language_instruction": instruction,
    }
    # No object timestamps, so the file bytes are a function of the content (deterministic twins).
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)

    def group(parent: Any, name: str) -> Any:
        return h5py.Group(h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl))

    with h5py.File(tmp, "w") as f:
        data = group(f, "data")
        data.attrs["problem_info"] = json.dumps(problem_info)
        data.attrs["env_args"] = json.dumps({"env_name": "Libero_Kitchen_Tabletop_Manipulation", "type": 1})
        data.attrs["total"] = sum(ep.length for ep in episodes)
        for ep in episodes:
            demo = group(data, ep.key)
            obs = group(demo, "obs")
            demo.attrs["num_samples"] = ep.length
            for key, arr in ep.steps.items():
                if key == "language_instruction":  # the reader derives it from problem_info
                    continue
                parent, name = (obs, key.removeprefix("obs/")) if key.startswith("obs/") else (demo, key)
                parent.create_dataset(name, data=arr, track_times=False)
    os.replace(tmp, final)
    return final


def write(dataset: str, out: str | Path, episodes: int = 6, seed: int = 0, *, images: str = "gradient") -> Path:
    """Write one twin under ``out``; returns the path a manifest's ``source.path`` points at."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eps = generate(dataset, episodes, seed, images=images)
    if dataset == KITCHEN:
        return write_kitchen(out, eps)
    if dataset == LIBERO_HDF5:
        return write_libero_hdf5(out, eps)
    if dataset == LEROBOT:
        return write_lerobot(out, [ep.steps for ep in eps])
    return write_rlds(out, RLDS_SPECS[dataset], eps)


def write_all(out: str | Path, episodes: int = 6, seed: int = 0, *, images: str = "gradient") -> dict[str, Path]:
    """Write every twin under ``out``; returns ``{dataset: path}`` in ``DATASETS`` order."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return {name: write(name, out, episodes, seed, images=images) for name in DATASETS}


def main(argv: list[str] | None = None, *, echo: Callable[[str], None] = print) -> int:
    parser = argparse.ArgumentParser(prog="python -m flower_data.synth", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="output folder (e.g. data/demo)")
    parser.add_argument("--episodes", type=int, default=6, help="episodes per dataset (default 6)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--only", nargs="+", choices=DATASETS, help="write only these twins")
    parser.add_argument(
        "--images",
        choices=IMAGE_STYLES,
        default="gradient",
        help="gradient (default, the demo's) or photo: camera-like frames, ~20 KB as 256x256 JPEG (benchmarks)",
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    names = args.only or list(DATASETS)
    for name in names:
        path = write(name, args.out, args.episodes, args.seed, images=args.images)
        echo(f"{name:24s} {path}")
    return 0

"""Test-data factories: tiny synthetic twins and damaged copies of them, written in tmp_path.

    write_twins(tmp_path, episodes=3)                  every twin (``flower_data.synth.write_all``)
    write_demo_twins(root)                             the twins manifests/demo.yaml reads (fixture ``demo_twins``)
    write_rlds(tmp_path, name, episodes=[...])         one RLDS twin from given / generated episodes
    edit_records(tfrecord, fn)                         rewrite a shard's tf.train.Examples in place
    corrupt_tfrecord(tfrecord, record=1, mode=...)     flip a payload byte or truncate mid-record
    bad_jpeg(), jpeg_of_size(h, w)                     image bytes for undecodable / wrong-size frames
    write_kitchen(tmp_path, episodes=[...]),           the zarr and HDF5 twins from given episodes
    write_libero_hdf5(tmp_path, episodes=[...])
    write_cmu_twin(root)                               the RLDS twin the damage tests copy (fixture ``cmu_twin``)

Damage is applied to real files written by the real libraries, so readers see exactly what a
broken download or a buggy converter would leave.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from flower_data import synth
from flower_data.manifest import load_manifest
from flower_data.synth import TwinEpisode
from flower_data.synth.specs import RLDS_SPECS

__all__ = [
    "CMU_EPISODES",
    "CMU_SEED",
    "DEMO_EPISODES",
    "DEMO_MANIFEST",
    "DEMO_SEED",
    "TwinEpisode",
    "bad_jpeg",
    "corrupt_tfrecord",
    "edit_records",
    "jpeg_of_size",
    "replace_step",
    "shard_files",
    "write_cmu_twin",
    "write_demo_twins",
    "write_kitchen",
    "write_libero_hdf5",
    "write_rlds",
    "write_twins",
]


REPO = Path(__file__).resolve().parents[2]
DEMO_MANIFEST = REPO / "manifests" / "demo.yaml"
#: Episodes and seed of the demo twins (``demo_twins``): several build tasks and shards per dataset.
DEMO_EPISODES, DEMO_SEED = 6, 0
#: Episodes and seed of ``cmu_twin`` (cmu_play_fusion in two shards, 3 episodes each).
CMU_EPISODES, CMU_SEED = 6, 2


def write_demo_twins(root: Path, episodes: int = DEMO_EPISODES, seed: int = DEMO_SEED) -> Path:
    """The twin of every dataset of manifests/demo.yaml under ``root`` (its ``--data-root``)."""
    for d in load_manifest(DEMO_MANIFEST, data_root=str(root)).datasets:
        synth.write(d.name, root, episodes, seed)
    return root


def write_cmu_twin(root: Path) -> Path:
    """cmu_play_fusion as RLDS, ``CMU_EPISODES`` episodes in 2 shards: the base the damage tests copy."""
    return write_rlds(root, "cmu_play_fusion", CMU_EPISODES, seed=CMU_SEED, num_shards=2)


def write_twins(tmp_path: Path, episodes: int = 3, seed: int = 0) -> dict[str, Path]:
    """Every twin under ``tmp_path`` (``{dataset: path}``, see ``flower_data.synth.write_all``)."""
    return synth.write_all(tmp_path, episodes=episodes, seed=seed)


def write_rlds(
    tmp_path: Path,
    name: str,
    episodes: Sequence[TwinEpisode] | int = 4,
    *,
    seed: int = 0,
    num_shards: int | None = None,
) -> Path:
    """One RLDS twin (``<tmp_path>/<name>/<version>``) from ``episodes`` (or that many generated)."""
    eps = synth.generate(name, episodes, seed) if isinstance(episodes, int) else list(episodes)
    return synth.write_rlds(tmp_path, RLDS_SPECS[name], eps, num_shards=num_shards)


def replace_step(ep: TwinEpisode, key: str, value: np.ndarray) -> TwinEpisode:
    """A copy of ``ep`` with step field ``key`` replaced (e.g. a NaN planted in the action)."""
    return TwinEpisode(key=ep.key, steps={**ep.steps, key: value}, metadata=ep.metadata)


def shard_files(dataset_dir: Path) -> list[Path]:
    return sorted(Path(dataset_dir).glob("*.tfrecord-*"))


def edit_records(tfrecord: Path, fn: Callable[[Any, int], None]) -> None:
    """Parse each record of ``tfrecord`` as a ``tf.train.Example``, let ``fn(example, i)`` edit
    it in place, and rewrite the file (valid framing and CRCs: only the content is wrong)."""
    import tensorflow as tf

    records = [r.numpy() for r in tf.data.TFRecordDataset(str(tfrecord))]
    with tf.io.TFRecordWriter(str(tfrecord)) as w:
        for i, raw in enumerate(records):
            ex = tf.train.Example.FromString(raw)
            fn(ex, i)
            w.write(ex.SerializeToString(deterministic=True))


def _record_offsets(data: bytes) -> list[tuple[int, int]]:
    """(start of the record's payload, payload length) for each TFRecord frame."""
    out, pos = [], 0
    while pos + 12 <= len(data):
        (length,) = struct.unpack("<Q", data[pos : pos + 8])
        out.append((pos + 12, length))
        pos += 12 + length + 4
    return out


def corrupt_tfrecord(tfrecord: Path, record: int = 1, mode: Literal["flip", "truncate"] = "flip") -> None:
    """Damage record ``record``: ``flip`` one payload byte (CRC mismatch), or ``truncate`` the
    file in the middle of that record's payload."""
    data = bytearray(Path(tfrecord).read_bytes())
    start, length = _record_offsets(bytes(data))[record]
    if mode == "flip":
        data[start + length // 2] ^= 0xFF
        Path(tfrecord).write_bytes(bytes(data))
    else:
        Path(tfrecord).write_bytes(bytes(data[: start + length // 2]))


def jpeg_of_size(h: int, w: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((h, w, 3), 128, np.uint8)).save(buf, format="JPEG")
    return buf.getvalue()


def bad_jpeg(h: int = 64, w: int = 64) -> bytes:
    """A JPEG cut off in its entropy-coded data: the header parses, the pixels do not."""
    from PIL import Image

    rng = np.random.default_rng(0)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(buf, format="JPEG")
    return buf.getvalue()[: len(buf.getvalue()) // 2]


def write_kitchen(tmp_path: Path, episodes: Sequence[TwinEpisode] | int = 3, seed: int = 0) -> Path:
    eps = synth.generate(synth.KITCHEN, episodes, seed) if isinstance(episodes, int) else list(episodes)
    return synth.write_kitchen(Path(tmp_path), eps)


def write_libero_hdf5(
    tmp_path: Path, episodes: Sequence[TwinEpisode] | int = 3, seed: int = 0, task: str = synth.LIBERO_HDF5_TASK
) -> Path:
    eps = synth.generate(synth.LIBERO_HDF5, episodes, seed) if isinstance(episodes, int) else list(episodes)
    return synth.write_libero_hdf5(Path(tmp_path), eps, task=task)

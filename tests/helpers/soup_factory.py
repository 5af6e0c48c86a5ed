"""A factory of small soups for loader tests: real shards (shards.write_shard) and a real index (soup.write_soup).

Every sample's values are known to the test: ``Soup.truth[dataset][key]`` holds the JPEG bytes,
actions, valid mask, proprio and meta that went into the shard, so tests compare batches with
values computed independently of the loader.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image

from flower_data.action_spaces import BUILTIN_SPACES
from flower_data.shards import ShardSample, sample_key, sha256_file, shard_name, write_shard
from flower_data.soup import SoupDataset, SoupIndex, load_soup, write_soup
from flower_data.stats import ArrayStats, DatasetStatistics

if TYPE_CHECKING:
    from flower_data.streaming import DatasetPartition


@dataclass(frozen=True, kw_only=True)
class Spec:
    """One dataset of a test soup."""

    name: str
    """Dataset name."""
    weight: float = 1.0
    """Raw weight (normalised over the soup)."""
    episodes: int = 4
    """Episodes."""
    steps: int = 10
    """Steps per episode."""
    shards: int = 2
    """Number of shards the samples are spread over."""
    action_space: str = "eef_delta"
    """Built-in action space."""
    robot_type: str = "TestBot"
    """Robot type string."""
    control_hz: float = 5.0
    """Control rate."""
    proprio_dim: int = 0
    """0 = no proprio."""
    views: tuple[str, ...] = ("primary",)
    """Image views stored."""
    mixed: bool = False
    """Shuffle samples across episodes before sharding (as the build does); False = episode order."""


@dataclass
class Soup:
    """A written soup and what is in it."""

    path: Path
    index: SoupIndex
    truth: dict[str, dict[str, ShardSample]] = field(default_factory=dict)
    shard_keys: dict[str, list[list[str]]] = field(default_factory=dict)
    """Per dataset, per shard (index order): sample keys in file order."""

    def keys(self, dataset: str) -> set[str]:
        return {f"{dataset}/{k}" for k in self.truth[dataset]}


def _jpeg(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def _stats(dim: int, mask: list[bool]) -> ArrayStats:
    return ArrayStats(
        mean=(0.0,) * dim,
        std=(1.0,) * dim,
        min=(-1.0,) * dim,
        max=(1.0,) * dim,
        q01=(-1.0,) * dim,
        q99=(1.0,) * dim,
        mask=tuple(mask),
    )


def make_soup(
    root: str | Path,
    specs: list[Spec],
    *,
    chunk_length: int = 4,
    image_size: tuple[int, int] = (32, 32),
    seed: int = 0,
    image_fn: Callable[[np.random.Generator, int, int], np.ndarray] | None = None,
) -> Soup:
    """Write shards and soup.json under ``root``; ``image_fn(rng, h, w) -> uint8 [h, w, 3]`` draws images."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    h, w = image_size
    used = sorted({s.action_space for s in specs}, key=list(BUILTIN_SPACES).index)
    spaces = tuple(BUILTIN_SPACES[n] for n in used)
    total_w = sum(s.weight for s in specs)
    datasets = []
    truth: dict[str, dict[str, ShardSample]] = {}
    shard_keys: dict[str, list[list[str]]] = {}
    for spec in specs:
        space = BUILTIN_SPACES[spec.action_space]
        samples = []
        for ep in range(spec.episodes):
            for st in range(spec.steps):
                img = image_fn(rng, h, w) if image_fn else rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
                valid = np.arange(chunk_length) < (spec.steps - st)
                samples.append(
                    ShardSample(
                        key=sample_key(ep, st),
                        images={v: _jpeg(img if v == "primary" else 255 - img) for v in spec.views},
                        actions=rng.uniform(-1, 1, (chunk_length, space.dim)).astype(np.float32),
                        actions_valid=valid,
                        proprio=rng.uniform(-1, 1, spec.proprio_dim).astype(np.float32) if spec.proprio_dim else None,
                        meta={
                            "dataset": spec.name,
                            "robot_type": spec.robot_type,
                            "action_space": spec.action_space,
                            "language": f"task {ep % 3} of {spec.name}",
                            "episode": ep,
                            "step": st,
                            "episode_length": spec.steps,
                            "control_hz": spec.control_hz,
                        },
                    )
                )
        if spec.mixed:
            samples = [samples[i] for i in rng.permutation(len(samples))]
        truth[spec.name] = {s.key: s for s in samples}
        infos = []
        shard_keys[spec.name] = []
        for i, chunk in enumerate(np.array_split(np.arange(len(samples)), spec.shards)):
            shard_keys[spec.name].append([samples[j].key for j in chunk])
            name = shard_name(spec.name, "train", i)
            infos.append(write_shard(root / name, [samples[j] for j in chunk], name=name))
        mask = space.norm_mask().tolist()
        stats = DatasetStatistics(
            action=_stats(space.dim, mask),
            proprio=_stats(spec.proprio_dim, [True] * spec.proprio_dim) if spec.proprio_dim else None,
            num_transitions=len(samples),
            num_trajectories=spec.episodes,
        )
        datasets.append(
            SoupDataset(
                name=spec.name,
                weight=spec.weight / total_w,
                robot_type=spec.robot_type,
                action_space=spec.action_space,
                control_hz=spec.control_hz,
                episodes=spec.episodes,
                samples=len(samples),
                shards=tuple(infos),
                statistics=stats,
                skipped={},
                has_proprio=spec.proprio_dim > 0,
                proprio_dim=spec.proprio_dim,
                action_dim=space.dim,
            )
        )
    # Shares must sum to 1 exactly enough for the index's check.
    datasets[-1] = SoupDataset(**{**datasets[-1].__dict__, "weight": 1.0 - sum(d.weight for d in datasets[:-1])})
    index = SoupIndex(
        name="test_soup",
        manifest_sha256="0" * 64,
        chunk_length=chunk_length,
        image_size=image_size,
        padding_rule="test",
        action_spaces=spaces,
        datasets=tuple(datasets),
    )
    path = write_soup(root, index)
    return Soup(path=path, index=load_soup(path), truth=truth, shard_keys=shard_keys)


def stream_keys(soup: Soup, part: DatasetPartition, positions: Iterable[int]) -> list[str]:
    """Independent of the reader: the ``dataset/key`` at each stream position of a DatasetPartition."""
    name = soup.index.datasets[part.dataset].name
    out = []
    for q in positions:
        w, off = part.window_at(q)
        slot = int(w.order[off])
        for piece in w.pieces:
            n = piece.stop - piece.start
            if slot < n:
                out.append(f"{name}/{soup.shard_keys[name][piece.shard][piece.start + slot]}")
                break
            slot -= n
    return out


def rewrite_member(shard: str | Path, key: str, member: str, data: bytes | None) -> None:
    """Replace (or with None drop) one member of a shard in place, keeping the others (for fault tests)."""
    import tarfile

    shard = Path(shard)
    buf = io.BytesIO()
    with tarfile.open(shard, "r:") as src, tarfile.open(fileobj=buf, mode="w:", format=tarfile.USTAR_FORMAT) as dst:
        for info in src:
            f = src.extractfile(info)
            assert f is not None
            payload = f.read()
            if info.name == f"{key}.{member}":
                if data is None:
                    continue
                payload = data
                info.size = len(data)
            dst.addfile(info, io.BytesIO(payload))
    shard.write_bytes(buf.getvalue())


def sample_offset(shard: str | Path, key: str) -> int:
    """Byte offset of the first tar header of sample ``key`` (to truncate a shard right there)."""
    import tarfile

    with tarfile.open(shard, "r:") as tf:
        for info in tf:
            if info.name.startswith(key + "."):
                return info.offset
    raise KeyError(key)


def reindex(soup: Soup) -> None:
    """Rewrite soup.json's shard sizes and SHA-256 from the files: damage the index agrees with (a
    converter's fault, not a flipped bit), which only the decode-level checks can catch."""
    idx = load_soup(soup.path)
    root = soup.path.parent
    datasets = tuple(
        replace(
            d,
            shards=tuple(
                replace(x, bytes=(root / x.name).stat().st_size, sha256=sha256_file(root / x.name)) for x in d.shards
            ),
        )
        for d in idx.datasets
    )
    write_soup(soup.path, replace(idx, datasets=datasets))

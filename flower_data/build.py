"""The soup build, stage by stage, as plain functions (no Ray here; ``flower_data.ray_build`` runs them).

    plan_tasks      manifest ──► BuildTask per ReadSlice (one source file / episode range each)
    stats_task      BuildTask ──► StatsPart: RunningStats of actions and proprio after
                    standardisation, the episodes kept and every Skip with its reason
    merge_stats     StatsParts of a dataset, in plan order ──► DatasetStats (exact merge)
    assign_shards   DatasetStats ──► WritePlan per task: its fixed range of global shard indices,
                    the skip list, the normalisation bounds and a fingerprint of all of it
    write_task      WritePlan ──► shards + a completion record (TaskRecord), or the record of an
                    earlier run when it and its shards verify (resume)

Skips are decided once, in the statistics pass, and handed to the write pass: an episode is
either in the statistics and the shards, or in neither. Images are checked once, in the statistics
pass, by decoding every frame in JPEG draft mode (1/8 scale: the whole entropy stream is read, so a
truncated or garbled frame fails, at a fraction of a full decode's cost): by the reader where it
verifies frames itself (an RLDS source with ``verify_images`` on, the default, which also checks
each frame's size), else by ``check_frame`` here. The write pass reads with the reader's check
off (``_NO_VERIFY``; its full decode would catch any damage anyway) and treats any new failure as
an error of the build, not a skip.

Sources are opened once per worker process and dataset (``_source``): Ray reuses a worker for many
tasks, so a TFDS builder, its parse spec and TensorFlow itself are set up once, not per task.

Everything a task writes is a pure function of its inputs: the shard bytes, the shard names (the
driver assigns each task its shard indices before the write pass) and the records, which carry
no timestamps. Timings live only in report.md.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from flower_data.action_spaces import ActionSpace
from flower_data.chunking import chunk_actions
from flower_data.episode import Episode, EpisodeError, RawEpisode, ReadSlice, Skip
from flower_data.images import resize_encode
from flower_data.manifest import DatasetEntry, Manifest
from flower_data.normalize import normalize
from flower_data.shards import ShardInfo, ShardSample, shard_name, verify_shard, write_shard
from flower_data.sources import Source, open_source
from flower_data.standardize import standardize
from flower_data.stats import ArrayStats, RunningStats

#: Bumped whenever the bytes a task writes would change for the same inputs (invalidates resume).
BUILD_FORMAT = 1
#: Bins of the per-dimension histograms of normalised actions in the report.
HIST_EDGES = np.linspace(-1.0, 1.0, 41)
#: Folder (under the output) for per-task records: statistics parts and completion records.
STATE_DIR = "_build"


class BuildError(ValueError):
    """The build cannot go on (bad data policy, a dataset with nothing usable); says which dataset."""


@dataclass(frozen=True, kw_only=True)
class BuildOptions:
    """What the user chose besides the manifest; every field that changes output bytes is fingerprinted."""

    output: str
    """Soup folder: soup.json, <dataset>/*.tar, report.md, plots/."""
    shard_size: int = 2000
    """Target samples per shard; a task's samples are split evenly over ceil(n / shard_size) shards."""
    max_episodes_per_task: int = 64
    """Largest episode range one task reads (slices are also aligned to source files)."""
    seed: int = 0
    """Seed of the sample order inside each task's shards."""
    jpeg_quality: int = 95
    """JPEG quality of the resized images."""
    strict: bool = False
    """Fail on any skipped episode instead of counting it."""

    def __post_init__(self) -> None:
        if self.shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {self.shard_size}")
        if self.max_episodes_per_task < 1:
            raise ValueError(f"max_episodes_per_task must be >= 1, got {self.max_episodes_per_task}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")


@dataclass(frozen=True, kw_only=True)
class BuildTask:
    """One unit of work: one ReadSlice of one dataset."""

    dataset: str
    """Manifest name of the dataset."""
    ordinal: int
    """Position of the slice in the dataset's plan (fixes its shard indices and sample order)."""
    part: ReadSlice
    """The episodes it reads."""

    @property
    def task_id(self) -> str:
        return f"{self.dataset}-{self.ordinal:05d}"


@dataclass(frozen=True, kw_only=True)
class BuildContext:
    """What every task needs besides its own slice; shipped once to the cluster."""

    manifest: Manifest
    """The validated manifest."""
    options: BuildOptions
    """The user's options."""

    def entry(self, dataset: str) -> DatasetEntry:
        return self.manifest.dataset(dataset)

    def space(self, dataset: str) -> ActionSpace:
        return self.manifest.action_spaces[self.entry(dataset).action_space]


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _atomic_write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(obj, sort_keys=True, separators=(",", ":")) + "\n")
    os.replace(tmp, path)


#: Source options that turn a reader's own frame check off, by format (for the write pass: see the module docstring).
_NO_VERIFY: dict[str, dict[str, Any]] = {"rlds": {"verify_images": False}}
#: Sources opened by this process: (reader class, dataset, format, path, split, options) -> Source.
_SOURCES: dict[tuple[Any, ...], Source] = {}
_MAX_SOURCES = 16


def _source(entry: DatasetEntry, *, verify: bool = True) -> Source:
    """The entry's source, opened once per process (``verify=False``: without the reader's frame check)."""
    from flower_data.sources import READERS

    src = entry.source
    options = dict(src.options)
    if not verify:
        options.update(_NO_VERIFY.get(src.format, {}))
    key = (READERS.get(src.format), entry.name, src.format, src.path, src.split, json.dumps(options, sort_keys=True))
    if key not in _SOURCES:
        if len(_SOURCES) >= _MAX_SOURCES:
            _SOURCES.pop(next(iter(_SOURCES)))
        _SOURCES[key] = open_source(entry.name, src.format, src.path, src.split, options)
    return _SOURCES[key]


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------- plan


def plan_tasks(manifest: Manifest, max_episodes: int) -> list[BuildTask]:
    """One task per ReadSlice, datasets in manifest order, slices in stored order."""
    tasks: list[BuildTask] = []
    for d in manifest.datasets:
        src = open_source(d.name, d.source.format, d.source.path, d.source.split, d.source.options)
        for i, part in enumerate(src.plan(max_episodes)):
            tasks.append(BuildTask(dataset=d.name, ordinal=i, part=part))
    return tasks


def stats_fingerprint(ctx: BuildContext, task: BuildTask) -> str:
    """Everything the statistics part of ``task`` depends on (weights are not among them)."""
    entry = asdict(ctx.entry(task.dataset))
    entry.pop("weight")
    entry.pop("share")
    return _digest(
        {
            "format": BUILD_FORMAT,
            "entry": entry,
            "space": ctx.space(task.dataset).to_dict(),
            "part": task.part.to_dict(),
        }
    )


# ---------------------------------------------------------------- statistics pass


def check_frame(frame: bytes | np.ndarray) -> str | None:
    """None if the frame decodes as an RGB(able) image, else why not. Encoded frames are decoded in
    JPEG draft mode (about 1/8 of the pixels), which still reads the whole compressed stream."""
    if isinstance(frame, np.ndarray):
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
            return f"expected uint8 [H, W, 3] pixels, got {frame.dtype} {list(frame.shape)}"
        return None
    from PIL import Image

    try:
        with Image.open(io.BytesIO(frame)) as im:
            im.draft("RGB", (max(1, im.width // 8), max(1, im.height // 8)))
            im.load()
    except Exception as e:  # PIL raises many types for bad bytes; all mean "cannot decode"
        return f"{type(e).__name__}: {e}"
    return None


def _check_images(ep: Episode, entry: DatasetEntry, *, encoded: bool) -> None:
    """Check every frame; encoded ones only with ``encoded`` (else the reader checked those bytes already)."""
    for view, frames in ep.images.items():
        for t, frame in enumerate(frames):
            if not encoded and not isinstance(frame, np.ndarray):
                continue
            why = check_frame(frame)
            if why is not None:
                key = entry.images.get(view, view)
                raise EpisodeError(ep.dataset, ep.episode_id, key, "undecodable_image", f"frame {t}: {why}")


def _episodes(
    ctx: BuildContext, task: BuildTask, *, check_images: bool
) -> Iterator[tuple[RawEpisode | Skip, Episode | Skip]]:
    """The task's episodes standardised, or the Skip that replaced each. ``check_images``: the statistics
    pass (every frame is checked once: by the reader if it verifies frames itself, else here);
    otherwise the write pass (no draft-mode check at all: its full decode fails loudly instead)."""
    entry, space = ctx.entry(task.dataset), ctx.space(task.dataset)
    src = _source(entry, verify=check_images)
    reader_checked = bool(getattr(src, "verify_images", False))
    for raw in src.read(task.part, images=True, errors="skip"):
        if isinstance(raw, Skip):
            yield raw, raw
            continue
        try:
            ep = standardize(raw, entry, space)
            if check_images:
                _check_images(ep, entry, encoded=not reader_checked)
        except EpisodeError as e:
            yield raw, e.to_skip(raw.index)
            continue
        yield raw, ep


def stats_task(ctx: BuildContext, task: BuildTask) -> dict[str, Any]:
    """Statistics part of one slice (JSON-able; cached under ``_build/stats`` for resume)."""
    fp = stats_fingerprint(ctx, task)
    cache = Path(ctx.options.output) / STATE_DIR / "stats" / task.dataset / f"{task.task_id}.json"
    cached = _read_json(cache)
    if isinstance(cached, dict) and cached.get("fingerprint") == fp:
        return cached
    entry, space = ctx.entry(task.dataset), ctx.space(task.dataset)
    action = RunningStats(space.dim)
    proprio: RunningStats | None = None
    kept: list[list[int]] = []  # [episode index, length]
    skips: list[dict[str, Any]] = []
    for _, ep in _episodes(ctx, task, check_images=True):
        if isinstance(ep, Skip):
            skips.append(asdict(ep))
            continue
        action.update(ep.actions.astype(np.float64))
        if ep.proprio is not None:
            if proprio is None:
                proprio = RunningStats(ep.proprio.shape[1])
            proprio.update(ep.proprio.astype(np.float64))
        kept.append([ep.index, ep.length])
    part = {
        "fingerprint": fp,
        "task_id": task.task_id,
        "dataset": task.dataset,
        "has_proprio": entry.proprio is not None,
        "action": action.to_dict(),
        "proprio": proprio.to_dict() if proprio is not None else None,
        "episodes": kept,
        "skips": skips,
    }
    _atomic_write_json(cache, part)
    return part


@dataclass(kw_only=True)
class DatasetStats:
    """A dataset's statistics pass, merged on the driver in plan order."""

    dataset: str
    """Manifest name."""
    action: RunningStats | None = None
    """Merged action statistics (None before the first part)."""
    proprio: RunningStats | None = None
    """Merged proprio statistics, None where the dataset has none."""
    episodes: int = 0
    """Episodes kept."""
    samples: int = 0
    """Samples (= transitions) kept."""
    task_samples: dict[int, int] = field(default_factory=dict)
    """Task ordinal -> samples it will write."""
    task_skips: dict[int, list[int]] = field(default_factory=dict)
    """Task ordinal -> skipped episode indices."""
    skips: list[Skip] = field(default_factory=list)
    """Every skip, in plan order."""

    def add(self, ordinal: int, part: Mapping[str, Any]) -> None:
        """Merge the next part; callers add parts in plan order so the floating-point result is fixed."""
        a = RunningStats.from_dict(part["action"])
        self.action = a if self.action is None else self.action.merge(a)
        if part["proprio"] is not None:
            p = RunningStats.from_dict(part["proprio"])
            self.proprio = p if self.proprio is None else self.proprio.merge(p)
        self.episodes += len(part["episodes"])
        n = sum(length for _, length in part["episodes"])
        self.samples += n
        self.task_samples[ordinal] = n
        self.task_skips[ordinal] = sorted(int(s["index"]) for s in part["skips"])
        self.skips.extend(Skip(**s) for s in part["skips"])

    def skip_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for s in self.skips:
            counts[s.reason] = counts.get(s.reason, 0) + 1
        return dict(sorted(counts.items()))


def check_skips(all_stats: Sequence[DatasetStats], *, strict: bool) -> None:
    """Fail on an all-bad dataset always, and on any skip with ``strict``; messages name the dataset."""
    for ds in all_stats:
        if ds.episodes == 0:
            counts = ds.skip_counts()
            first = f"; first: {ds.skips[0].message()}" if ds.skips else ""
            raise BuildError(
                f"dataset {ds.dataset!r}: no usable episodes ({sum(counts.values())} skipped: {counts}){first}"
            )
    if strict:
        bad = [s for ds in all_stats for s in ds.skips]
        if bad:
            lines = "\n  ".join(s.message() for s in bad[:20])
            more = f"\n  ... and {len(bad) - 20} more" if len(bad) > 20 else ""
            raise BuildError(f"--strict: {len(bad)} episode(s) would be skipped:\n  {lines}{more}")


def norm_bounds(stats: RunningStats, mask: np.ndarray) -> dict[str, list[Any]]:
    """The statistics as the soup index records them (the write pass normalises with exactly these)."""
    return ArrayStats.from_running(stats, mask).to_dict()


# ---------------------------------------------------------------- write pass


@dataclass(frozen=True, kw_only=True)
class WritePlan:
    """What the driver tells one write task; ``fingerprint`` covers all of it."""

    task: BuildTask
    """The slice."""
    first_shard: int
    """Global index (within the dataset) of the task's first shard."""
    num_shards: int
    """Shards it writes: ceil(samples / shard_size)."""
    samples: int
    """Samples the statistics pass counted; the write pass must produce exactly these."""
    skip: tuple[int, ...]
    """Episode indices the statistics pass skipped."""
    action_norm: Mapping[str, list[Any]]
    """q01, q99, mask of the actions."""
    proprio_norm: Mapping[str, list[Any]] | None
    """q01, q99, mask of the proprio, or None."""
    fingerprint: str
    """Digest of all inputs of the task's output bytes."""

    def shard_names(self) -> list[str]:
        split = self.task.part.split
        return [shard_name(self.task.dataset, split, self.first_shard + i) for i in range(self.num_shards)]


def assign_shards(ctx: BuildContext, tasks: Sequence[BuildTask], ds: DatasetStats) -> list[WritePlan]:
    """Give each task of one dataset a fixed, contiguous range of shard indices, in plan order."""
    space = ctx.space(ds.dataset)
    assert ds.action is not None
    action_norm = norm_bounds(ds.action, space.norm_mask())
    proprio_norm = norm_bounds(ds.proprio, np.ones(ds.proprio.dim, dtype=bool)) if ds.proprio is not None else None
    o = ctx.options
    plans: list[WritePlan] = []
    next_shard = 0
    for t in sorted(tasks, key=lambda t: t.ordinal):
        n = ds.task_samples[t.ordinal]
        k = math.ceil(n / o.shard_size)
        fp = _digest(
            {
                "stats": stats_fingerprint(ctx, t),
                "first_shard": next_shard,
                "num_shards": k,
                "samples": n,
                "skip": ds.task_skips[t.ordinal],
                "action_norm": action_norm,
                "proprio_norm": proprio_norm,
                "chunk_length": ctx.manifest.chunk_length,
                "image_size": list(ctx.manifest.image_size),
                "jpeg_quality": o.jpeg_quality,
                "seed": o.seed,
                "robot_type": ctx.entry(t.dataset).robot_type,
                "control_hz": ctx.entry(t.dataset).control_hz,
            }
        )
        plans.append(
            WritePlan(
                task=t,
                first_shard=next_shard,
                num_shards=k,
                samples=n,
                skip=tuple(ds.task_skips[t.ordinal]),
                action_norm=action_norm,
                proprio_norm=proprio_norm,
                fingerprint=fp,
            )
        )
        next_shard += k
    return plans


def record_path(output: str, task: BuildTask) -> Path:
    return Path(output) / STATE_DIR / "done" / task.dataset / f"{task.task_id}.json"


def finished_record(output: str, plan: WritePlan) -> dict[str, Any] | None:
    """The completion record of an earlier run of ``plan``, if it matches and all its shards verify."""
    rec = _read_json(record_path(output, plan.task))
    if not isinstance(rec, dict) or rec.get("fingerprint") != plan.fingerprint:
        return None
    for s in rec["shards"]:
        if not verify_shard(Path(output) / s["name"], ShardInfo.from_dict(s)):
            return None
    return rec


def _arr(bounds: Mapping[str, list[Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # ArrayStats.arrays(): the float32 bounds a loader uses to unnormalise, so both sides agree.
    a = ArrayStats.from_dict(bounds).arrays()
    return a["q01"], a["q99"], a["mask"]


def episode_samples(ctx: BuildContext, plan: WritePlan, ep: Episode) -> list[ShardSample]:
    """The samples of one standardised episode: one per step (chunk, mask, proprio, images, meta)."""
    entry, space, m = ctx.entry(ep.dataset), ctx.space(ep.dataset), ctx.manifest
    chunks, valid = chunk_actions(ep.actions.astype(np.float64), m.chunk_length, space.pad_repeat_mask())
    q01, q99, mask = _arr(plan.action_norm)
    actions = normalize(chunks, q01, q99, mask).astype(np.float32)
    proprio = None
    if ep.proprio is not None and plan.proprio_norm is not None:
        pq01, pq99, pmask = _arr(plan.proprio_norm)
        proprio = normalize(ep.proprio.astype(np.float64), pq01, pq99, pmask).astype(np.float32)
    size = (int(m.image_size[0]), int(m.image_size[1]))
    quality = ctx.options.jpeg_quality
    jpegs = {view: [resize_encode(f, size, quality) for f in frames] for view, frames in ep.images.items()}
    out: list[ShardSample] = []
    for t in range(ep.length):
        out.append(
            ShardSample(
                key=f"{ep.index:09d}_{t:05d}",
                images={v: jpegs[v][t] for v in jpegs},
                actions=np.ascontiguousarray(actions[t]),
                actions_valid=np.ascontiguousarray(valid[t].astype(bool)),
                proprio=None if proprio is None else np.ascontiguousarray(proprio[t]),
                meta={
                    "dataset": ep.dataset,
                    "robot_type": entry.robot_type,
                    "action_space": space.name,
                    "language": ep.language,
                    "episode": ep.index,
                    "step": t,
                    "episode_length": ep.length,
                    "control_hz": float(entry.control_hz),
                },
            )
        )
    return out


def sample_order(seed: int, dataset: str, ordinal: int, n: int) -> np.ndarray:
    """The seeded permutation of a task's samples (stable across runs and machines)."""
    rng = np.random.default_rng([seed, zlib.crc32(dataset.encode()), ordinal])
    return rng.permutation(n)


def write_task(ctx: BuildContext, plan: WritePlan) -> dict[str, Any]:
    """Write the task's shards and its completion record; reuse an earlier run's if they verify."""
    out = ctx.options.output
    rec = finished_record(out, plan)
    if rec is not None:
        return {**rec, "reused": True}
    task = plan.task
    skip = set(plan.skip)
    samples: list[ShardSample] = []
    hist = np.zeros((ctx.space(task.dataset).dim, len(HIST_EDGES) - 1), dtype=np.int64)
    episodes = 0
    for raw, ep in _episodes(ctx, task, check_images=False):
        index = raw.index
        if index in skip:
            continue
        if isinstance(ep, Skip):
            # The statistics pass kept this episode: the data changed or a check is not deterministic.
            raise RuntimeError(f"{task.part.label()}: episode kept by the statistics pass now fails: {ep.message()}")
        try:
            new = episode_samples(ctx, plan, ep)
        except Exception as e:
            raise RuntimeError(f"{task.part.label()}: episode {ep.episode_id} failed in the write pass: {e}") from e
        first = np.clip(np.stack([s.actions[0] for s in new]), -1.0, 1.0)
        for d in range(hist.shape[0]):
            hist[d] += np.histogram(first[:, d], bins=HIST_EDGES)[0]
        samples.extend(new)
        episodes += 1
    if len(samples) != plan.samples:
        raise RuntimeError(
            f"{task.part.label()}: the write pass made {len(samples)} samples, the statistics pass counted {plan.samples}"
        )
    order = sample_order(ctx.options.seed, task.dataset, task.ordinal, len(samples))
    shards: list[dict[str, Any]] = []
    for name, idx in zip(plan.shard_names(), np.array_split(order, plan.num_shards), strict=True):
        info = write_shard(Path(out) / name, (samples[i] for i in idx), name=name)
        shards.append(info.to_dict())
    rec = {
        "fingerprint": plan.fingerprint,
        "task_id": task.task_id,
        "dataset": task.dataset,
        "episodes": episodes,
        "samples": len(samples),
        "shards": shards,
        "hist": hist.tolist(),
    }
    _atomic_write_json(record_path(out, task), rec)
    return {**rec, "reused": False}


# ---------------------------------------------------------------- running the passes


class Executor(Protocol):
    """Runs one pass's tasks somewhere (in-process for tests, Ray for the job)."""

    def map(
        self, fn: Callable[[BuildContext, Any], dict[str, Any]], ctx: BuildContext, items: Sequence[Any], desc: str
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        """Yield ``(position in items, result)`` as tasks finish, in any order."""
        ...


class LocalExecutor:
    """Serial, in-process executor with a tqdm bar (tests, debugging)."""

    def map(
        self, fn: Callable[[BuildContext, Any], dict[str, Any]], ctx: BuildContext, items: Sequence[Any], desc: str
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        from tqdm import tqdm

        for i, item in enumerate(tqdm(items, desc=desc, unit="task", mininterval=1.0)):
            yield i, fn(ctx, item)


def in_order(results: Iterable[tuple[int, dict[str, Any]]]) -> Iterator[tuple[int, dict[str, Any]]]:
    """Re-order ``(i, result)`` pairs to i = 0, 1, 2, ... holding back only those that arrive early."""
    pending: dict[int, dict[str, Any]] = {}
    nxt = 0
    for i, r in results:
        pending[i] = r
        while nxt in pending:
            yield nxt, pending.pop(nxt)
            nxt += 1
    assert not pending, f"results missing for positions before {min(pending)}"

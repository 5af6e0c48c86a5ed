"""The soup build, stage by stage, as plain functions (no Ray here; ``flower_data.ray_build`` runs them).

    plan_tasks      manifest ──► BuildTask per ReadSlice (one source file / episode range each)
    stats_task      BuildTask ──► StatsPart: RunningStats of actions and proprio after
                    standardisation, the episodes kept (index, length) and every Skip with its reason
    merge_stats     StatsParts of a dataset, in plan order ──► DatasetStats (exact merge)
    assign_shards   DatasetStats ──► WritePlan per task: its fixed range of global shard indices,
                    the episodes to write, the normalisation bounds and a fingerprint of all of it
    write_task      WritePlan ──► shards + a completion record (TaskRecord) with the write pass's
                    own skips, or the record of an earlier run when it and its shards verify (resume)

The statistics pass reads no pixels: it reads with ``images=False`` (an RLDS reader then leaves the
image features out of the parse) and standardises with the entry's image mapping left out, so it
decides every check that does not need the frames (the reader's record checks, missing keys, shapes,
NaN actions or proprio, too short, a transform's filters). The frames are looked at once, in the
write pass, which decodes every one of them anyway (decode, resize, JPEG): a frame that does not
decode, or whose size differs from the one the source declares, makes its episode a ``Skip``
(``undecodable_image``, naming dataset, episode, field and step), as does any other check that needs
the image fields (an absent image field, a frame count that differs from the action count). An
episode is decided as a whole before any of its samples goes into a shard, so a shard never holds
part of a skipped episode. Consequence: the normalisation statistics cover the episodes whose
actions and state are valid, including the few a bad frame drops later; their actions are fine, so
the bounds stay sound, and the shard names and statistics are known before the write pass starts.

Sources are opened once per worker process and dataset (``_source``): Ray reuses a worker for many
tasks, so a TFDS builder, its parse spec and TensorFlow itself are set up once, not per task. Both
passes use the same source, with the reader's own frame check off (``_NO_VERIFY``): the statistics
pass reads no frames, and the write pass's full decode is the check.

Everything a task writes is a pure function of its inputs (skips included: each is decided by the
input data alone): the shard bytes, the shard names (the driver assigns each task its range of shard
indices before the write pass) and the records, which carry no timestamps. Timings live only in
report.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from flower_data.action_spaces import ActionSpace
from flower_data.build_frames import declared_frame_sizes, encode_frames
from flower_data.chunking import chunk_actions
from flower_data.episode import Episode, EpisodeError, ReadSlice, Skip
from flower_data.manifest import DatasetEntry, Manifest
from flower_data.normalize import normalize
from flower_data.shards import ShardInfo, ShardSample, shard_name, verify_shard, write_shard
from flower_data.sources import Source, open_source
from flower_data.standardize import standardize
from flower_data.stats import ArrayStats, RunningStats

#: Bumped whenever the bytes a task writes would change for the same inputs (invalidates resume).
#: 3: the passes parse only the step fields the entry can use (``read_keys``), so a damaged field
#: the entry does not use no longer skips its episode.
#: 4: a statistics task updates its RunningStats with blocks of episodes (``_StatsBlock``), not one
#: episode at a time: its mean and std round differently in the last bits.
#: 5: zarr and LIBERO HDF5 sources, too, read only the fields the entry can use (``keys`` is part of
#: the Source protocol), so a damaged field the entry does not use no longer skips its episode.
BUILD_FORMAT = 5
#: Rows a statistics task gathers before one RunningStats.update (bounded: 4096 x D float64).
STATS_BLOCK_ROWS = 4096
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
    allow_foreign_files: bool = False
    """Build into an output folder that holds files this build did not write (they are left untouched);
    without it such a folder is refused (``build_driver.inspect_output``)."""

    def __post_init__(self) -> None:
        if self.shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {self.shard_size}")
        if self.max_episodes_per_task < 1:
            raise ValueError(f"max_episodes_per_task must be >= 1, got {self.max_episodes_per_task}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be in [0, 2**32), got {self.seed}")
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


def atomic_write_json(path: Path, obj: Any, *, indent: int | None = None) -> None:
    """Write ``obj`` as sorted-key JSON (compact, or indented by ``indent``) via a temporary file and rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
    text = (
        json.dumps(obj, sort_keys=True, separators=(",", ":"))
        if indent is None
        else json.dumps(obj, indent=indent, sort_keys=True)
    )
    try:
        tmp.write_text(text + "\n")
        os.replace(tmp, path)
    except BaseException as e:
        # A failed write (a full disk) leaves no temporary file behind and names the file: the
        # error of a write to an open file names none.
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(e, OSError) and e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise


#: Source options that turn a reader's own frame check off, by format (see the module docstring).
_NO_VERIFY: dict[str, dict[str, Any]] = {"rlds": {"verify_images": False}}
#: Sources opened by this process: (reader class, dataset, format, path, split, options) -> Source.
_SOURCES: dict[tuple[Any, ...], Source] = {}
_MAX_SOURCES = 16


def _source(entry: DatasetEntry) -> Source:
    """The entry's source, opened once per process, without the reader's own frame check."""
    from flower_data.sources import READERS

    src = entry.source
    options = dict(src.options)
    options.update(_NO_VERIFY.get(src.format, {}))
    key = (READERS.get(src.format), entry.name, src.format, src.path, src.split, json.dumps(options, sort_keys=True))
    if key not in _SOURCES:
        if len(_SOURCES) >= _MAX_SOURCES:
            _SOURCES.pop(next(iter(_SOURCES)))
        _SOURCES[key] = open_source(entry.name, src.format, src.path, src.split, options)
    return _SOURCES[key]


def read_keys(src: Source, entry: DatasetEntry, *, images: bool) -> set[str]:
    """The step fields the entry can use, for ``read(keys=...)``: each read field costs (RLDS: a
    parse per feature and episode; zarr and HDF5: an array read), and the statistics pass needs
    three of a dataset's eleven.

    A field is used when its key is one the entry names (``action``, ``proprio``, ``language``,
    ``transform_options.proprio_extra``, with ``images`` the mapped views) or extends one with
    ``/`` or ``_``: transforms read fields under the action key (fractal ``action/world_vector``,
    droid ``action_dict/...``) and numbered instructions (droid ``language_instruction_2``)."""
    names = {entry.action, entry.language, *(entry.transform_options or {}).get("proprio_extra", ())}
    if entry.proprio is not None:
        names.add(entry.proprio)
    if images:
        names.update(entry.images.values())
    return {k for k in src.step_keys() if any(k == n or k.startswith((f"{n}/", f"{n}_")) for n in names)}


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


def _stats_episodes(ctx: BuildContext, task: BuildTask) -> Iterator[Episode | Skip]:
    """The task's episodes standardised without their image fields, or the Skip that replaced each."""
    entry, space = ctx.entry(task.dataset), ctx.space(task.dataset)
    # Without the image mapping, standardisation neither asks for the (unread) frames nor checks them.
    no_images = replace(entry, images={})
    src = _source(entry)
    for raw in src.read(task.part, images=False, errors="skip", keys=read_keys(src, entry, images=False)):
        if isinstance(raw, Skip):
            yield raw
            continue
        try:
            yield standardize(raw, no_images, space)
        except EpisodeError as e:
            yield e.to_skip(raw.index)


class _StatsBlock:
    """Rows gathered into blocks of about ``STATS_BLOCK_ROWS`` before each ``RunningStats.update``.

    An update's fixed cost (per-dimension histogram of NBINS bins built and re-binned into the
    running one) is about 0.5 ms however few rows it gets: one update per episode of ~30 steps was
    half of a statistics task's CPU. Memory stays bounded by the block."""

    def __init__(self, stats: RunningStats):
        self.stats = stats
        self.rows: list[np.ndarray] = []
        self.n = 0

    def add(self, x: np.ndarray) -> None:
        if x.ndim != 2 or x.shape[1] != self.stats.dim:
            self.stats.update(x)  # raises its ValueError for the shape, as an update per episode would
        self.rows.append(np.asarray(x, dtype=np.float64))
        self.n += len(x)
        if self.n >= STATS_BLOCK_ROWS:
            self._flush()

    def _flush(self) -> None:
        if self.rows:
            self.stats.update(np.concatenate(self.rows))
        self.rows, self.n = [], 0

    def done(self) -> RunningStats:
        self._flush()
        return self.stats


def stats_task(ctx: BuildContext, task: BuildTask) -> dict[str, Any]:
    """Statistics part of one slice (JSON-able; cached under ``_build/stats`` for resume)."""
    fp = stats_fingerprint(ctx, task)
    cache = Path(ctx.options.output) / STATE_DIR / "stats" / task.dataset / f"{task.task_id}.json"
    cached = _read_json(cache)
    if isinstance(cached, dict) and cached.get("fingerprint") == fp:
        return cached
    entry, space = ctx.entry(task.dataset), ctx.space(task.dataset)
    action = _StatsBlock(RunningStats(space.dim))
    proprio: _StatsBlock | None = None
    first_proprio = ""  # the episode that set the proprio width
    kept: list[list[int]] = []  # [episode index, length]
    skips: list[dict[str, Any]] = []
    for ep in _stats_episodes(ctx, task):
        if isinstance(ep, Skip):
            skips.append(asdict(ep))
            continue
        action.add(ep.actions)
        if ep.proprio is not None:
            if proprio is None:
                proprio = _StatsBlock(RunningStats(ep.proprio.shape[1]))
                first_proprio = ep.episode_id
            elif ep.proprio.shape[1] != proprio.stats.dim:
                raise BuildError(
                    f"dataset {task.dataset!r}, episode {ep.episode_id}, field {entry.proprio!r}: proprio has "
                    f"{ep.proprio.shape[1]} dims, episode {first_proprio} of the same task {proprio.stats.dim}; "
                    "a dataset's proprio must have one width (map it with a transform)"
                )
            proprio.add(ep.proprio)
        kept.append([ep.index, ep.length])
    part = {
        "fingerprint": fp,
        "task_id": task.task_id,
        "dataset": task.dataset,
        "has_proprio": entry.proprio is not None,
        "action": action.done().to_dict(),
        "proprio": proprio.done().to_dict() if proprio is not None else None,
        "episodes": kept,
        "skips": skips,
    }
    atomic_write_json(cache, part)
    return part


@dataclass(kw_only=True)
class DatasetStats:
    """A dataset's statistics pass merged on the driver in plan order, then what its write pass dropped."""

    dataset: str
    """Manifest name."""
    action: RunningStats | None = None
    """Merged action statistics (None before the first part)."""
    proprio: RunningStats | None = None
    """Merged proprio statistics, None where the dataset has none."""
    episodes: int = 0
    """Episodes the statistics pass kept (the statistics' ``num_trajectories``)."""
    samples: int = 0
    """Samples (= transitions) the statistics pass kept (the statistics' ``num_transitions``)."""
    task_episodes: dict[int, list[list[int]]] = field(default_factory=dict)
    """Task ordinal -> [episode index, length] of every episode the statistics pass kept."""
    task_skips: dict[int, list[Skip]] = field(default_factory=dict)
    """Task ordinal -> skips of both passes (the write pass's added by ``add_written``)."""
    written_episodes: int | None = None
    """Episodes in the shards (None before the write pass)."""
    written_samples: int | None = None
    """Samples in the shards (None before the write pass)."""

    def add(self, ordinal: int, part: Mapping[str, Any]) -> None:
        """Merge the next part; callers add parts in plan order so the floating-point result is fixed."""
        a = RunningStats.from_dict(part["action"])
        self.action = a if self.action is None else self.action.merge(a)
        if part["proprio"] is not None:
            p = RunningStats.from_dict(part["proprio"])
            if self.proprio is not None and p.dim != self.proprio.dim:
                raise BuildError(
                    f"dataset {self.dataset!r}: proprio has {p.dim} dims in task {part['task_id']} and "
                    f"{self.proprio.dim} in the tasks before it; a dataset's proprio must have one width"
                )
            self.proprio = p if self.proprio is None else self.proprio.merge(p)
        self.episodes += len(part["episodes"])
        self.samples += sum(length for _, length in part["episodes"])
        self.task_episodes[ordinal] = [[int(i), int(n)] for i, n in part["episodes"]]
        self.task_skips[ordinal] = [Skip(**s) for s in part["skips"]]

    def add_written(self, ordinal: int, record: Mapping[str, Any]) -> None:
        """Count one write task's record (any order): its episodes, samples and its own skips."""
        self.written_episodes = (self.written_episodes or 0) + int(record["episodes"])
        self.written_samples = (self.written_samples or 0) + int(record["samples"])
        skips = self.task_skips.setdefault(ordinal, []) + [Skip(**s) for s in record["skips"]]
        self.task_skips[ordinal] = sorted(skips, key=lambda s: s.index)

    @property
    def skips(self) -> list[Skip]:
        """Every skip, in plan order (by task, then episode)."""
        return [s for o in sorted(self.task_skips) for s in self.task_skips[o]]

    @property
    def usable_episodes(self) -> int:
        """Episodes that made it so far: into the shards after the write pass, else past the statistics pass."""
        return self.episodes if self.written_episodes is None else self.written_episodes

    def skip_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for s in self.skips:
            counts[s.reason] = counts.get(s.reason, 0) + 1
        return dict(sorted(counts.items()))


def check_skips(all_stats: Sequence[DatasetStats], *, strict: bool) -> None:
    """Fail on an all-bad dataset always, and on any skip with ``strict``; messages name the dataset.
    Called after the statistics pass and again after the write pass (which adds its own skips)."""
    for ds in all_stats:
        if ds.usable_episodes == 0:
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
    """Shard indices reserved for it: ceil(samples / shard_size). It writes that many, or fewer where
    the write pass skips episodes (then the last indices of its range stay unused)."""
    episodes: tuple[tuple[int, int], ...]
    """(index, length) of the episodes the statistics pass kept, in read order: the ones to write."""
    action_norm: Mapping[str, list[Any]]
    """q01, q99, mask of the actions."""
    proprio_norm: Mapping[str, list[Any]] | None
    """q01, q99, mask of the proprio, or None."""
    fingerprint: str
    """Digest of all inputs of the task's output bytes."""

    @property
    def samples(self) -> int:
        """Samples the statistics pass counted: the most the write pass can produce."""
        return sum(n for _, n in self.episodes)

    def shard_names(self, count: int | None = None) -> list[str]:
        """Names of the first ``count`` (default all) of the task's shard indices."""
        split = self.task.part.split
        k = self.num_shards if count is None else count
        assert 0 <= k <= self.num_shards
        return [shard_name(self.task.dataset, split, self.first_shard + i) for i in range(k)]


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
        episodes = tuple((int(i), int(n)) for i, n in ds.task_episodes[t.ordinal])
        k = math.ceil(sum(n for _, n in episodes) / o.shard_size)
        fp = _digest(
            {
                "stats": stats_fingerprint(ctx, t),
                "first_shard": next_shard,
                "num_shards": k,
                "episodes": episodes,
                "action_norm": action_norm,
                "proprio_norm": proprio_norm,
                "chunk_length": ctx.manifest.chunk_length,
                "image_size": list(ctx.manifest.image_size),
                "jpeg_quality": o.jpeg_quality,
                "shard_size": o.shard_size,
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
                episodes=episodes,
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


def episode_samples(
    ctx: BuildContext, plan: WritePlan, ep: Episode, declared: Mapping[str, tuple[int, int]] | None = None
) -> list[ShardSample]:
    """The samples of one standardised episode: one per step (chunk, mask, proprio, images, meta).
    Frames are encoded first, so a bad one (``EpisodeError``) rejects the episode before any sample exists."""
    entry, space, m = ctx.entry(ep.dataset), ctx.space(ep.dataset), ctx.manifest
    size = (int(m.image_size[0]), int(m.image_size[1]))
    jpegs = encode_frames(ep, entry, declared or {}, size, ctx.options.jpeg_quality)
    chunks, valid = chunk_actions(ep.actions.astype(np.float64), m.chunk_length, space.pad_repeat_mask())
    q01, q99, mask = _arr(plan.action_norm)
    actions = normalize(chunks, q01, q99, mask).astype(np.float32)
    proprio = None
    if ep.proprio is not None and plan.proprio_norm is not None:
        pq01, pq99, pmask = _arr(plan.proprio_norm)
        proprio = normalize(ep.proprio.astype(np.float64), pq01, pq99, pmask).astype(np.float32)
    out: list[ShardSample] = []
    for t in range(ep.length):
        out.append(
            ShardSample(
                key=f"{ep.index:09d}_{t:05d}",
                images={v: jpegs[v][t] for v in jpegs},
                actions=np.ascontiguousarray(actions[t]),
                actions_valid=valid[t],  # chunk_actions gives bool [T, H]: each row is contiguous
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
    """Write the task's shards and its completion record; reuse an earlier run's if they verify.

    Every episode the statistics pass kept is read with its frames, standardised and encoded; one
    that fails now (a frame that does not decode or has the wrong size, an absent image field, a
    frame count that does not match) is a Skip in the record and contributes no sample."""
    out = ctx.options.output
    rec = finished_record(out, plan)
    if rec is not None:
        return {**rec, "reused": True}
    task = plan.task
    entry, space = ctx.entry(task.dataset), ctx.space(task.dataset)
    src = _source(entry)
    declared = declared_frame_sizes(src, entry)
    lengths = dict(plan.episodes)
    samples: list[ShardSample] = []
    skips: list[Skip] = []
    hist = np.zeros((space.dim, len(HIST_EDGES) - 1), dtype=np.int64)
    seen: list[int] = []
    for raw in src.read(task.part, images=True, errors="skip", keys=read_keys(src, entry, images=True)):
        if raw.index not in lengths:
            continue  # skipped by the statistics pass
        seen.append(raw.index)
        if isinstance(raw, Skip):
            skips.append(raw)
            continue
        try:
            ep = standardize(raw, entry, space)
            new = episode_samples(ctx, plan, ep, declared)
        except EpisodeError as e:
            skips.append(e.to_skip(raw.index))
            continue
        if ep.length != lengths[raw.index]:
            # The statistics pass standardised the same record to another length: the data changed under us.
            raise RuntimeError(
                f"{task.part.label()}: episode {ep.episode_id} has {ep.length} steps in the write pass, "
                f"{lengths[raw.index]} in the statistics pass"
            )
        first = np.clip(np.stack([s.actions[0] for s in new]), -1.0, 1.0)
        for d in range(hist.shape[0]):
            hist[d] += np.histogram(first[:, d], bins=HIST_EDGES)[0]
        samples.extend(new)
    if seen != [i for i, _ in plan.episodes]:
        raise RuntimeError(
            f"{task.part.label()}: the write pass read episodes {seen}, the statistics pass kept {list(lengths)}"
        )
    # Fewer samples than planned (skips) fill fewer shards: the first ceil(n / shard_size) of the range.
    k = math.ceil(len(samples) / ctx.options.shard_size)
    order = sample_order(ctx.options.seed, task.dataset, task.ordinal, len(samples))
    shards: list[dict[str, Any]] = []
    for name, idx in zip(plan.shard_names(k), np.array_split(order, k) if k else [], strict=True):
        info = write_shard(Path(out) / name, (samples[i] for i in idx), name=name)
        shards.append(info.to_dict())
    rec = {
        "fingerprint": plan.fingerprint,
        "task_id": task.task_id,
        "dataset": task.dataset,
        "episodes": len(plan.episodes) - len(skips),
        "samples": len(samples),
        "shards": shards,
        "skips": [asdict(s) for s in skips],
        "hist": hist.tolist(),
    }
    atomic_write_json(record_path(out, task), rec)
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

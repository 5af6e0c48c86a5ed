"""LeRobot v3.0 metadata for the ``lerobot`` reader: ``meta/info.json``, ``meta/tasks.parquet`` and
the episodes table under ``meta/episodes/`` (see ``flower_data.sources.lerobot``).

    parse_info(dataset, root, text) ──► Info         features as StepSpecs, path templates, fps, splits
    load_tasks(dataset, root)       ──► {task_index: task}
    load_episodes(dataset, root, info) ──► [EpisodeRow] sorted by episode_index

The layout, as LeRobot's own code writes it (``lerobot.datasets``: ``utils``, ``dataset_metadata``,
``dataset_writer``): ``info.json`` holds ``codebase_version`` ("v3.0"), ``fps``, ``features`` (name ->
``dtype``, ``shape``, ``names``; ``dtype`` "video" or "image" for cameras), ``splits`` ("train": "0:N",
episode ranges), ``chunks_size`` and the ``data_path`` / ``video_path`` templates. ``tasks.parquet`` is a
pandas frame written with ``to_parquet``: column ``task_index`` and the task string as its index (named
``task`` by the recorder, unnamed ``__index_level_0__`` after the v2.1 -> v3.0 conversion). The
episodes table has one row per episode: ``episode_index``, ``length``, ``tasks``, ``data/chunk_index``,
``data/file_index``, ``dataset_from_index``, ``dataset_to_index`` (global frame indices, ``to``
exclusive) and per video key ``videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp}``,
plus ``stats/...`` columns that the reader never reads (column projection).

Every file is opened through ``flower_data.fs``, so a dataset folder may be local or on object storage.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from flower_data import fs
from flower_data.sources.checks import StepSpec

#: The major version of ``codebase_version`` this reader reads.
CODEBASE_MAJOR = 3
#: LeRobot's own conversion of a v2.1 dataset to v3.0 (v2.0 converts to v2.1 first).
CONVERT_V21 = "python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=<repo_id>"
CONVERT_V20 = "python -m lerobot.datasets.v21.convert_dataset_v20_to_v21 --repo-id=<repo_id>"
#: The step key of the task string (LeRobot's ``item["task"]``), looked up from ``task_index``.
TASK_KEY = "task"
INFO_PATH = "meta/info.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
_NUMERIC = {
    "bool",
    "float16",
    "float32",
    "float64",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "uint64",
}


@dataclass(frozen=True)
class VideoRef:
    """Where one episode's frames of one camera are: an mp4 of the video template, and the episode's
    start and end time in it (seconds; the frame at step t is at ``start + timestamp[t]``)."""

    chunk: int
    file: int
    start: float
    stop: float


@dataclass(frozen=True)
class EpisodeRow:
    """One row of the episodes table (the columns the reader uses)."""

    episode_index: int
    length: int
    tasks: tuple[str, ...]
    data_chunk: int
    data_file: int
    start: int
    """``dataset_from_index``: global index of the episode's first frame."""
    stop: int
    """``dataset_to_index``: one past its last frame."""
    videos: Mapping[str, VideoRef]


@dataclass(frozen=True, kw_only=True)
class Info:
    """``meta/info.json``, checked."""

    version: str
    fps: float
    robot_type: str | None
    data_path: str
    video_path: str | None
    splits: Mapping[str, tuple[int, int]]
    specs: Mapping[str, StepSpec]
    """Step key -> spec: every feature LeRobot stores per frame (numeric, string, image, video), and
    ``task``."""
    videos: tuple[str, ...]
    """Features with dtype ``video`` (frames in mp4 files)."""
    images: tuple[str, ...]
    """Features with dtype ``image`` (encoded images in the data parquet)."""

    def data_file(self, chunk: int, file: int) -> str:
        return self.data_path.format(chunk_index=chunk, file_index=file)

    def video_file(self, key: str, chunk: int, file: int) -> str:
        assert self.video_path is not None
        return self.video_path.format(video_key=key, chunk_index=chunk, file_index=file)


def is_absent(e: BaseException) -> bool:
    """True for a file that is not there (locally, or an object the store does not have)."""
    return isinstance(e, FileNotFoundError) or (
        isinstance(e, fs.StorageError) and isinstance(e.__cause__, FileNotFoundError)
    )


class _ReadGuard:
    """A remote file whose failed reads are ``fs.StorageError``s naming the location: pyarrow raises a
    plain OSError for a connection lost mid-read, which would otherwise pass for damaged data (pyarrow
    and PyAV both hand a Python file's exception back to the caller unchanged)."""

    def __init__(self, f: Any, location: str) -> None:
        self._f, self._location = f, location

    def read(self, n: int = -1) -> bytes:
        try:
            return bytes(self._f.read(n))
        except fs.StorageError:
            raise
        except OSError as e:
            raise fs.StorageError(f"cannot read {fs.display(self._location)}: {e}") from e

    def seek(self, offset: int, whence: int = 0) -> int:
        return int(self._f.seek(offset, whence))

    def tell(self) -> int:
        return int(self._f.tell())

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    @property
    def closed(self) -> bool:
        return bool(self._f.closed)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> _ReadGuard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_file(location: str) -> Any:
    """A seekable binary file of ``location`` for pyarrow and PyAV (see ``_ReadGuard``)."""
    f = fs.open_input(location)
    return _ReadGuard(f, location) if fs.is_remote(location) else f


def _major(version: str) -> int | None:
    v = version.strip().lstrip("vV")
    head = v.split(".", 1)[0]
    return int(head) if head.isdigit() else None


def check_version(dataset: str, root: str, version: Any) -> str:
    """The ``codebase_version``, or a ValueError: v2.x names LeRobot's conversion tool."""
    where = f"dataset {dataset!r}: {fs.display(root)}"
    if not isinstance(version, str) or _major(version) is None:
        raise ValueError(f"{where}: {INFO_PATH} has no readable codebase_version (got {version!r}); expected 'v3.0'")
    major = _major(version)
    if major == CODEBASE_MAJOR:
        return version
    if major in (1, 2):
        v = version.lstrip("vV")
        older = "from a LeRobot release from before v3.0 support: later releases no longer ship"
        if v.startswith("2.1"):
            hint = CONVERT_V21
        elif v.startswith("2"):
            hint = f"{CONVERT_V20} ({older} it), then {CONVERT_V21}"
        else:  # v1.x: to v2.0, then v2.1, with the converters of older LeRobot releases
            v1 = "lerobot.datasets.v2.convert_dataset_v1_to_v2"
            hint = f"{v1}, then {CONVERT_V20} (both {older} them), then {CONVERT_V21}"
        raise ValueError(
            f"{where}: LeRobot dataset codebase_version {version!r} is not supported; this reader reads v3.0 "
            f"(many episodes per parquet and mp4 file, meta/episodes/ tables). Convert it with LeRobot's own "
            f"tool: {hint}"
        )
    raise ValueError(
        f"{where}: LeRobot dataset codebase_version {version!r} is newer than v3.x, which this reader reads"
    )


def _image_spec(key: str, ft: Mapping[str, Any], where: str) -> StepSpec:
    shape = ft.get("shape")
    if not isinstance(shape, list | tuple) or len(shape) != 3 or not all(isinstance(d, int) for d in shape):
        raise ValueError(f"{where}: feature {key!r} ({ft.get('dtype')}) needs a shape [height, width, channels]")
    names = ft.get("names") or []
    if isinstance(names, list) and names and str(names[0]).lower() in ("channel", "channels", "c"):
        shape = [shape[1], shape[2], shape[0]]  # (c, h, w) as some converters wrote it
    # ``image`` features are encoded in the parquet (LeRobot writes PNG through ``datasets.Image``).
    encoding = "png" if ft["dtype"] == "image" else None
    return StepSpec(kind="image", shape=(int(shape[0]), int(shape[1]), int(shape[2])), dtype="uint8", encoding=encoding)


def parse_info(dataset: str, root: str, text: str) -> Info:
    """``meta/info.json`` as ``Info``; a ValueError naming the dataset, the file and the field."""
    where = f"dataset {dataset!r}: {fs.display(fs.join(root, INFO_PATH))}"
    try:
        raw = json.loads(text)
    except ValueError as e:
        raise ValueError(f"{where} is not JSON: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{where} must hold a JSON object")
    version = check_version(dataset, root, raw.get("codebase_version"))
    fps = raw.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"{where}: field 'fps' must be a positive number, got {fps!r}")
    features = raw.get("features")
    if not isinstance(features, dict) or not features:
        raise ValueError(f"{where}: field 'features' must be a non-empty mapping of feature name -> spec")
    data_path = raw.get("data_path")
    if not isinstance(data_path, str) or "{chunk_index" not in data_path or "{file_index" not in data_path:
        raise ValueError(f"{where}: field 'data_path' must be a template with {{chunk_index}} and {{file_index}}")
    specs: dict[str, StepSpec] = {}
    videos: list[str] = []
    images: list[str] = []
    for key, ft in features.items():
        if not isinstance(ft, dict) or not isinstance(ft.get("dtype"), str):
            raise ValueError(f"{where}: feature {key!r} needs a mapping with a 'dtype'")
        dtype = ft["dtype"]
        if dtype in ("video", "image"):
            specs[key] = _image_spec(key, ft, where)
            (videos if dtype == "video" else images).append(key)
        elif dtype == "string":
            specs[key] = StepSpec(kind="text", dtype="str")
        elif dtype in _NUMERIC:
            shape = ft.get("shape", [1])
            if not isinstance(shape, list | tuple) or not all(isinstance(d, int) and d >= 0 for d in shape):
                raise ValueError(f"{where}: feature {key!r}: field 'shape' must be a list of sizes, got {shape!r}")
            specs[key] = StepSpec(kind="tensor", shape=tuple(shape), dtype=dtype)
        # other dtypes (audio, ...) are not per-frame step fields this reader returns
    if TASK_KEY not in specs:
        specs[TASK_KEY] = StepSpec(kind="text", dtype="str")
    video_path = raw.get("video_path")
    if videos and (not isinstance(video_path, str) or "{video_key" not in video_path):
        raise ValueError(f"{where}: features {videos} are videos but 'video_path' is not a template with {{video_key}}")
    splits: dict[str, tuple[int, int]] = {}
    for name, rng in (raw.get("splits") or {}).items():
        a, _, b = str(rng).partition(":")
        if not (a.strip().isdigit() and b.strip().isdigit()):
            raise ValueError(f"{where}: split {name!r} must be an episode range 'start:stop', got {rng!r}")
        splits[str(name)] = (int(a), int(b))
    robot_type = raw.get("robot_type")
    return Info(
        version=version,
        fps=float(fps),
        robot_type=robot_type if isinstance(robot_type, str) else None,
        data_path=data_path,
        video_path=video_path if isinstance(video_path, str) else None,
        splits=splits,
        specs=specs,
        videos=tuple(videos),
        images=tuple(images),
    )


def _parquet_table(dataset: str, location: str, columns: list[str] | None = None) -> Any:
    """A whole (small) metadata parquet file, only ``columns`` if given; a ValueError naming it."""
    import pyarrow.parquet as pq

    try:
        with open_file(location) as f:
            pf = pq.ParquetFile(f)
            names = set(pf.schema_arrow.names)
            if columns is not None:
                missing = [c for c in columns if c not in names]
                if missing:
                    raise ValueError(f"lacks column(s) {missing}")
            return pf.read(columns=columns)
    except fs.StorageError as e:
        if not is_absent(e):
            raise  # credentials, network: the store's own error, never a statement about the data
        raise ValueError(f"dataset {dataset!r}: {fs.display(location)} is missing") from None
    except (OSError, ValueError) as e:  # pyarrow's ArrowInvalid is a ValueError
        raise ValueError(f"dataset {dataset!r}: cannot read {fs.display(location)}: {type(e).__name__}: {e}") from None


def load_tasks(dataset: str, root: str) -> dict[int, str]:
    """``task_index`` -> task string from ``meta/tasks.parquet``."""
    location = fs.join(root, TASKS_PATH)
    table = _parquet_table(dataset, location)
    names = table.schema.names
    column = TASK_KEY if TASK_KEY in names else None
    if column is None:  # the pandas index, as written by to_parquet (named or not)
        meta = table.schema.pandas_metadata or {}
        index = [c for c in meta.get("index_columns", []) if isinstance(c, str) and c in names]
        column = index[0] if index else None
    if "task_index" not in names or column is None:
        raise ValueError(
            f"dataset {dataset!r}: {fs.display(location)} needs a 'task_index' column and the task strings "
            f"(a 'task' column or the pandas index); it has {names}"
        )
    out: dict[int, str] = {}
    for i, task in zip(table.column("task_index").to_pylist(), table.column(column).to_pylist(), strict=True):
        if i is None or task is None:
            raise ValueError(f"dataset {dataset!r}: {fs.display(location)} has a null task or task_index")
        out[int(i)] = str(task)
    return out


def episode_columns(info: Info) -> list[str]:
    cols = [
        "episode_index",
        "length",
        "tasks",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    for key in info.videos:
        cols += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    return cols


def load_episodes(dataset: str, root: str, info: Info) -> list[EpisodeRow]:
    """Every row of the episodes table (``meta/episodes/**/*.parquet`` in name order), sorted by
    ``episode_index``; only the columns the reader uses are read."""
    folder = fs.join(root, EPISODES_DIR)
    files = [f for f in fs.list_files(folder, recursive=True) if f.endswith(".parquet")]
    if not files:
        raise ValueError(f"dataset {dataset!r}: {fs.display(folder)} holds no episodes table (*.parquet)")
    cols = episode_columns(info)
    rows: list[EpisodeRow] = []
    for name in files:
        location = fs.join(folder, name)
        table = _parquet_table(dataset, location, cols)
        data = {c: table.column(c).to_pylist() for c in cols}
        for r in range(table.num_rows):
            values = {c: data[c][r] for c in cols}
            nulls = [c for c, v in values.items() if v is None]
            if nulls:
                raise ValueError(f"dataset {dataset!r}: {fs.display(location)} row {r} has nulls in {nulls}")
            videos = {
                k: VideoRef(
                    chunk=int(values[f"videos/{k}/chunk_index"]),
                    file=int(values[f"videos/{k}/file_index"]),
                    start=float(values[f"videos/{k}/from_timestamp"]),
                    stop=float(values[f"videos/{k}/to_timestamp"]),
                )
                for k in info.videos
            }
            rows.append(
                EpisodeRow(
                    episode_index=int(values["episode_index"]),
                    length=int(values["length"]),
                    tasks=tuple(str(t) for t in values["tasks"]),
                    data_chunk=int(values["data/chunk_index"]),
                    data_file=int(values["data/file_index"]),
                    start=int(values["dataset_from_index"]),
                    stop=int(values["dataset_to_index"]),
                    videos=videos,
                )
            )
    rows.sort(key=lambda e: e.episode_index)
    seen = [e.episode_index for e in rows]
    if len(set(seen)) != len(seen):
        dup = sorted({i for i in seen if seen.count(i) > 1})
        raise ValueError(f"dataset {dataset!r}: the episodes table under {fs.display(folder)} repeats episodes {dup}")
    return rows

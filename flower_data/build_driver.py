"""The driver of the soup build: the stages of ``flower_data.build`` in order, on any Executor.

    plan ──► statistics pass ──► skip policy ──► shard assignment ──► write pass ──► skip policy ──► outputs
    (driver)  (tasks, merged in     (driver)        (driver)           (tasks)       (again: the write
               plan order;                                             (frames)       pass's own skips)
               no pixels)

Outputs under ``options.output``: ``soup.json``, ``<dataset>/*.tar``,
``<dataset>/dataset_statistics.json``, ``report.md``, ``plots/*.png`` and ``_build/`` (per-task
statistics parts and completion records, which make a rerun resume, and per dataset the shard
names the build wrote or planned, ``_build/shards/<dataset>.json``). Shards, records and
soup.json are pure functions of the inputs; report.md alone carries timings.

The build deletes only what it wrote: shards its records or shard list name, and temporary files
of its own writers. An output folder that holds anything else where the build writes (or, if it is
not an earlier build, anything at all) is refused before any work (``inspect_output``), unless
``allow_foreign_files``: then those files are left untouched, and one the build would overwrite
still fails the build.
"""

from __future__ import annotations

import os
import re
import resource
import threading
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flower_data.build import (
    HIST_EDGES,
    STATE_DIR,
    BuildContext,
    BuildError,
    BuildOptions,
    BuildTask,
    DatasetStats,
    Executor,
    WritePlan,
    _read_json,
    assign_shards,
    atomic_write_json,
    check_skips,
    in_order,
    plan_tasks,
    stats_task,
    write_task,
)
from flower_data.chunking import PADDING_RULE
from flower_data.manifest import Manifest
from flower_data.shards import ShardInfo
from flower_data.soup import SoupDataset, SoupIndex, write_soup
from flower_data.stats import DatasetStatistics


@dataclass(frozen=True, kw_only=True)
class DatasetReport:
    """What the report says about one dataset (timings included; never written into soup.json)."""

    name: str
    """Manifest name."""
    tasks: int
    """Tasks planned."""
    planned_episodes: int
    """Episodes the plan covered."""
    skips: tuple[str, ...]
    """Skip messages, in plan order."""
    hist: np.ndarray
    """int64 [D, bins]: normalised first action of every sample (bins ``build.HIST_EDGES``)."""
    seconds: float
    """Task time of both passes, summed over tasks."""
    reused_shards: int
    """Shards kept from an earlier run (resume)."""


@dataclass(frozen=True, kw_only=True)
class BuildResult:
    """What a build produced."""

    index: SoupIndex
    """The soup index as written."""
    soup_path: Path
    """``<output>/soup.json``."""
    report_path: Path
    """``<output>/report.md``."""
    plots_dir: Path
    """``<output>/plots``."""
    datasets: tuple[DatasetReport, ...]
    """Per-dataset report rows."""
    seconds: float
    """Wall time of the whole build."""
    peak_task_rss_kib: int
    """Largest peak RSS a task's worker process reported (KiB)."""
    phase_seconds: dict[str, float]
    """Wall time of each stage on the driver: plan, statistics, write, outputs (the benchmark's breakdown)."""
    task_cpu_seconds: float
    """CPU time the tasks used (user + system of their worker, summed over tasks)."""
    worker_pids: int
    """Distinct worker processes that ran tasks (Ray reuses a worker for many tasks)."""


def _timed(fn: Callable[[BuildContext, Any], dict[str, Any]]) -> Callable[[BuildContext, Any], dict[str, Any]]:
    def run(ctx: BuildContext, item: Any) -> dict[str, Any]:
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(ctx, item)
        # ru_maxrss (KiB on Linux): the worker process's peak so far, for the memory benchmark.
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return {
            **out,
            "seconds": time.perf_counter() - t0,
            "cpu_seconds": time.process_time() - c0,
            "peak_rss_kib": int(peak),
            "pid": os.getpid(),
        }

    run.__name__ = fn.__name__
    return run


def timed_stats_task(ctx: BuildContext, task: BuildTask) -> dict[str, Any]:
    """``stats_task`` plus its wall time (the time is not part of the cached record)."""
    return _timed(stats_task)(ctx, task)


def timed_write_task(ctx: BuildContext, plan: WritePlan) -> dict[str, Any]:
    """``write_task`` plus its wall time."""
    return _timed(write_task)(ctx, plan)


#: Under the state dir: per dataset, the shard names the build wrote or planned in ``<dataset>/``.
#: Written before the write pass (so a rerun after a crash still knows every shard it may have
#: written) and rewritten to the kept shards at the end.
SHARD_LEDGER = "shards"
#: The per-dataset statistics file the build writes next to its shards.
STATS_FILE = "dataset_statistics.json"
#: Top-level files the build writes.
TOP_FILES = ("soup.json", "report.md")
#: Report plots (``report.py``) and their temporary files (``.<stem>.<pid>.tmp.png``).
_PLOT = re.compile(r"(actions_.+|contact_sheet)\.png|\.(actions_.+|contact_sheet)\.\d+\.tmp\.png")
#: Temporary files of ``atomic_write_json`` (``.<name>.<pid>.tmp``), the only writer in the state dir.
_STATE_TEMP = re.compile(r"\..+\.json\.\d+\.tmp")


def ledger_path(output: Path, dataset: str) -> Path:
    return output / STATE_DIR / SHARD_LEDGER / f"{dataset}.json"


def _temp_of(name: str, targets: Collection[str]) -> bool:
    """``name`` is a temporary file of the build's atomic writers for one of ``targets``
    (``.<target>.<pid>[.<random>].tmp``: write_shard, write_soup, atomic_write_json, the report)."""
    if not (name.startswith(".") and name.endswith(".tmp")):
        return False
    return any(name[i] == "." and name[1:i] in targets for i in range(2, len(name) - 4))


def _owned_shards(output: Path, dataset: str) -> frozenset[str]:
    """Shard names (``<dataset>/<file>.tar``) the build's shard list and completion records say it wrote."""
    names: set[str] = set()
    ledger = _read_json(ledger_path(output, dataset))
    if isinstance(ledger, dict) and isinstance(ledger.get("shards"), list):
        names.update(n for n in ledger["shards"] if isinstance(n, str))
    for path in sorted((output / STATE_DIR / "done" / dataset).glob("*.json")):
        rec = _read_json(path)
        if isinstance(rec, dict) and isinstance(rec.get("shards"), list):
            names.update(s["name"] for s in rec["shards"] if isinstance(s, dict) and isinstance(s.get("name"), str))
    # Plain tar names directly in the dataset's folder only: nothing makes the build delete elsewhere.
    prefix = f"{dataset}/"
    return frozenset(n for n in names if n.startswith(prefix) and "/" not in n[len(prefix) :] and n.endswith(".tar"))


@dataclass(frozen=True, kw_only=True)
class OutputState:
    """What the output folder held before the build (``inspect_output``)."""

    earlier_build: bool
    """It holds an earlier build (its state dir has statistics parts or completion records)."""
    owned: Mapping[str, frozenset[str]]
    """Dataset -> shard names an earlier run wrote or planned there: the only tars a rerun may remove."""
    foreign: frozenset[Path]
    """Files (and folders) the build did not write, in the places it writes: never removed nor overwritten."""


def inspect_output(output: Path, datasets: Sequence[str], *, allow_foreign: bool) -> OutputState:
    """Sort what ``output`` holds into the build's own files and foreign ones; refuse foreign ones
    unless ``allow_foreign``, and always refuse one at a path the build writes (it would be overwritten).

    Places the build writes: ``soup.json``, ``report.md``, ``plots/``, ``_build/`` and each
    ``<dataset>/``. In an earlier build, what the build writes there is its own (shards only where
    its records or shard list name them); a folder that is not an earlier build has nothing of it."""
    if output.exists() and not output.is_dir():
        raise BuildError(f"output {output}: exists and is not a folder")
    if not output.is_dir():
        return OutputState(earlier_build=False, owned={n: frozenset() for n in datasets}, foreign=frozenset())
    state = output / STATE_DIR
    earlier = (state / "stats").is_dir() or (state / "done").is_dir()
    owned = {n: _owned_shards(output, n) if earlier else frozenset() for n in datasets}
    foreign: list[Path] = []
    for p in sorted(output.iterdir()):
        if p.name == STATE_DIR and p.is_dir():
            if not earlier:
                foreign.extend(x for x in sorted(p.rglob("*")) if not x.is_dir())
        elif p.name == "plots" and p.is_dir():
            foreign.extend(x for x in sorted(p.iterdir()) if not (earlier and x.is_file() and _PLOT.fullmatch(x.name)))
        elif p.name in datasets and p.is_dir():
            targets = {s.split("/", 1)[1] for s in owned[p.name]} | {STATS_FILE}
            foreign.extend(
                x
                for x in sorted(p.iterdir())
                if not (earlier and x.is_file() and (x.name in targets or _temp_of(x.name, targets)))
            )
        elif p.name in TOP_FILES or _temp_of(p.name, TOP_FILES):
            if not (earlier and p.is_file()):
                foreign.append(p)
        elif not earlier or p.name in (STATE_DIR, "plots", *datasets):  # (the last: a file where a folder goes)
            foreign.append(p)
    if foreign and not allow_foreign:
        shown = ", ".join(str(p) for p in foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        what = "holds files this build did not write" if earlier else "is not empty and not an earlier build"
        raise BuildError(
            f"output {output}: {what}: {shown}; build into a new or empty folder, or pass "
            "--allow-foreign-files to build beside them (they are left untouched)"
        )
    writes = {output / f for f in TOP_FILES} | {output / "plots" / "contact_sheet.png"}
    folders = {output / STATE_DIR, output / "plots"}
    for n in datasets:
        writes |= {output / "plots" / f"actions_{n}.png", output / n / STATS_FILE, ledger_path(output, n)}
        folders.add(output / n)
    for p in foreign:
        if p in writes or (p in folders and not p.is_dir()):
            raise BuildError(_clash(output, p))
    return OutputState(earlier_build=earlier, owned=owned, foreign=frozenset(foreign))


def _clash(output: Path, path: Path) -> str:
    return (
        f"output {output}: {path} was not written by this build and is where the build writes; "
        "move it away (foreign files are never overwritten, --allow-foreign-files or not)"
    )


def remove_stale(
    output: Path, dataset: str, keep: Collection[str], owned: Collection[str], foreign: Collection[Path] = ()
) -> list[str]:
    """Delete the tars of ``dataset`` the build wrote (``owned``) that are not in ``keep`` (an earlier
    build with other options) and temporary files of its killed writers; nothing in ``foreign``, nothing
    else. Runs after every task has finished, so no writer is still using them."""
    removed: list[str] = []
    folder = output / dataset
    if not folder.is_dir():
        return removed
    prefix = f"{dataset}/"
    mine = {s[len(prefix) :] for s in owned if s.startswith(prefix)}
    kept = {s[len(prefix) :] for s in keep if s.startswith(prefix)}
    targets = mine | kept | {STATS_FILE}
    for p in sorted(folder.iterdir()):
        if p in foreign or not p.is_file():
            continue
        if (p.name in mine and p.name not in kept) or _temp_of(p.name, targets):
            p.unlink()
            removed.append(prefix + p.name)
    return removed


def remove_temps(output: Path, foreign: Collection[Path] = ()) -> list[Path]:
    """Delete temporary files the build's writers left outside the dataset folders (a worker killed,
    a full disk): in the state dir, of ``soup.json`` and ``report.md``, of the plots. Nothing in ``foreign``."""
    found = [p for p in (output / STATE_DIR).rglob(".*.tmp") if _STATE_TEMP.fullmatch(p.name)]
    found += [p for p in output.glob(".*.tmp") if _temp_of(p.name, TOP_FILES)]
    found += [p for p in (output / "plots").glob(".*.tmp.png") if _PLOT.fullmatch(p.name)]
    removed = []
    for p in sorted(found):
        if p not in foreign and p.is_file():
            p.unlink()
            removed.append(p)
    return removed


def _import_plotting() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot


def run_build(
    manifest: Manifest, options: BuildOptions, executor: Executor, *, log: Callable[[str], None] = print
) -> BuildResult:
    """Build the soup of ``manifest`` into ``options.output``; resumes from what is there."""
    from flower_data.report import write_report

    t_start = time.perf_counter()
    # The report's plots need matplotlib (0.5 s to import, measured): import it while the driver
    # only waits for the passes' tasks, not after them, where it would add to the build's time.
    plotting = threading.Thread(target=_import_plotting, name="import-matplotlib", daemon=True)
    plotting.start()
    out = Path(options.output)
    names = [d.name for d in manifest.datasets]
    found = inspect_output(out, names, allow_foreign=options.allow_foreign_files)
    if found.foreign:
        log(f"output: {len(found.foreign)} file(s) this build did not write are left untouched")
    out.mkdir(parents=True, exist_ok=True)
    ctx = BuildContext(manifest=manifest, options=options)

    phases: dict[str, float] = {}
    tasks = plan_tasks(manifest, options.max_episodes_per_task)
    by_ds: dict[str, list[BuildTask]] = {n: [] for n in names}
    for t in tasks:
        by_ds[t.dataset].append(t)
    log(f"plan: {len(tasks)} tasks, {sum(t.part.num_episodes for t in tasks)} episodes in {len(names)} datasets")
    for n in names:
        eps = sum(t.part.num_episodes for t in by_ds[n])
        log(f"  {n}: {len(by_ds[n])} tasks, {eps} episodes")
        if eps == 0:
            raise BuildError(f"dataset {n!r}: the source {manifest.dataset(n).source.path!r} has no episodes")

    seconds = dict.fromkeys(names, 0.0)
    merged = {n: DatasetStats(dataset=n) for n in names}
    peak_rss = 0
    cpu = 0.0
    pids: set[int] = set()
    phases["plan"] = time.perf_counter() - t_start
    for i, part in in_order(executor.map(timed_stats_task, ctx, tasks, "statistics")):
        t = tasks[i]
        peak_rss = max(peak_rss, int(part.get("peak_rss_kib", 0)))
        cpu += float(part.get("cpu_seconds", 0.0))
        pids.add(int(part.get("pid", 0)))
        merged[t.dataset].add(t.ordinal, part)
        seconds[t.dataset] += float(part.get("seconds", 0.0))
    check_skips([merged[n] for n in names], strict=options.strict)

    plans: list[WritePlan] = []
    for n in names:
        plans.extend(p for p in assign_shards(ctx, by_ds[n], merged[n]) if p.num_shards > 0)
    # Before any shard is written, the shard list names every shard this run may write, so a
    # rerun after a crash knows them for its own (and removes those it does not keep).
    planned = {n: {s for p in plans if p.task.dataset == n for s in p.shard_names()} for n in names}
    for n in names:
        clash = sorted(p for p in (out / s for s in planned[n]) if p in found.foreign)
        if clash:
            raise BuildError(_clash(out, clash[0]))
        atomic_write_json(ledger_path(out, n), {"dataset": n, "shards": sorted(found.owned[n] | planned[n])})
    records: dict[int, dict[str, Any]] = {}
    phases["statistics"] = time.perf_counter() - t_start - sum(phases.values())
    for i, rec in executor.map(timed_write_task, ctx, plans, "write"):
        records[i] = rec
        merged[plans[i].task.dataset].add_written(plans[i].task.ordinal, rec)
        peak_rss = max(peak_rss, int(rec.get("peak_rss_kib", 0)))
        cpu += float(rec.get("cpu_seconds", 0.0))
        pids.add(int(rec.get("pid", 0)))
        seconds[plans[i].task.dataset] += float(rec.get("seconds", 0.0))
    reused = sum(1 for r in records.values() if r.get("reused"))
    if reused:
        log(f"write: {reused} of {len(plans)} tasks reused from an earlier run (their shards verified)")
    # The write pass decodes the frames: an episode with a bad one is a skip like any other (--strict
    # fails on it, a dataset left with nothing fails). soup.json is not written then.
    check_skips([merged[n] for n in names], strict=options.strict)

    phases["write"] = time.perf_counter() - t_start - sum(phases.values())
    spaces = [manifest.action_spaces[s] for s in manifest.used_action_spaces()]
    soup_datasets: list[SoupDataset] = []
    reports: list[DatasetReport] = []
    for n in names:
        entry, ds = manifest.dataset(n), merged[n]
        space = manifest.action_spaces[entry.action_space]
        mine = [(p, records[i]) for i, p in enumerate(plans) if p.task.dataset == n]
        shards = [ShardInfo.from_dict(s) for _, r in mine for s in r["shards"]]
        samples = sum(s.samples for s in shards)
        if samples != ds.written_samples:
            raise RuntimeError(f"dataset {n!r}: shards hold {samples} samples, the write records {ds.written_samples}")
        assert ds.action is not None and ds.written_episodes is not None
        # Over the statistics pass's episodes (valid actions and state), which include any the write
        # pass then dropped for a bad frame: num_trajectories/num_transitions may exceed episodes/samples.
        statistics = DatasetStatistics.from_running(
            action=ds.action, action_mask=space.norm_mask(), proprio=ds.proprio, num_trajectories=ds.episodes
        )
        keep = {s.name for s in shards}
        removed = remove_stale(out, n, keep, found.owned[n] | planned[n], found.foreign)
        if removed:
            log(f"  {n}: removed {len(removed)} stale file(s) from an earlier build")
        atomic_write_json(ledger_path(out, n), {"dataset": n, "shards": sorted(keep)})
        atomic_write_json(out / n / "dataset_statistics.json", statistics.to_openvla_dict(n), indent=2)
        soup_datasets.append(
            SoupDataset(
                name=n,
                weight=entry.share,
                robot_type=entry.robot_type,
                action_space=entry.action_space,
                control_hz=float(entry.control_hz),
                episodes=ds.written_episodes,
                samples=samples,
                shards=tuple(shards),
                statistics=statistics,
                skipped=ds.skip_counts(),
                has_proprio=ds.proprio is not None,
                proprio_dim=0 if ds.proprio is None else ds.proprio.dim,
                action_dim=space.dim,
            )
        )
        hist = np.zeros((space.dim, len(HIST_EDGES) - 1), dtype=np.int64)
        for _, r in mine:
            hist += np.asarray(r["hist"], dtype=np.int64)
        reports.append(
            DatasetReport(
                name=n,
                tasks=len(by_ds[n]),
                planned_episodes=sum(t.part.num_episodes for t in by_ds[n]),
                skips=tuple(s.message() for s in ds.skips),
                hist=hist,
                seconds=seconds[n],
                reused_shards=sum(len(r["shards"]) for _, r in mine if r.get("reused")),
            )
        )
        size = sum(s.bytes for s in shards)
        log(
            f"{n}: {ds.written_episodes} episodes, {samples} samples, {len(shards)} shards, {size / 1e6:.1f} MB, "
            f"skipped {sum(ds.skip_counts().values())} {ds.skip_counts() or ''}".rstrip()
        )

    index = SoupIndex(
        name=manifest.name,
        manifest_sha256=manifest.sha256,
        chunk_length=manifest.chunk_length,
        image_size=(int(manifest.image_size[0]), int(manifest.image_size[1])),
        padding_rule=PADDING_RULE,
        action_spaces=tuple(spaces),
        datasets=tuple(soup_datasets),
    )
    soup_path = write_soup(out / "soup.json", index)
    elapsed = time.perf_counter() - t_start
    plotting.join()
    report_path, plots_dir = write_report(out, index, reports, options=options, seconds=elapsed)
    temps = remove_temps(out, found.foreign)
    if temps:
        log(f"removed {len(temps)} temporary file(s) left by an earlier run")
    assert (out / STATE_DIR).is_dir()
    phases["outputs"] = time.perf_counter() - t_start - sum(phases.values())
    return BuildResult(
        index=index,
        soup_path=soup_path,
        report_path=report_path,
        plots_dir=plots_dir,
        datasets=tuple(reports),
        seconds=elapsed,
        peak_task_rss_kib=peak_rss,
        phase_seconds=phases,
        task_cpu_seconds=cpu,
        worker_pids=len(pids),
    )

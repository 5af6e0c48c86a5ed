"""The output folder: what the build writes there, what it owns, and the only files it may delete.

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

The output is a location of ``flower_data.fs``: a local folder (plain ``os`` calls, as always) or a
prefix on object storage (``s3://bucket/soups/x``), where the same rules hold over its listing: an
object store has no folders, so a "folder" is a prefix with objects under it, and the build's own
writers leave no temporary objects there (each object is one upload); only a write probe
(``fs.check_writable``) of a killed driver can be left, and it is removed like a temporary file.
"""

from __future__ import annotations

import json
import re
from collections.abc import Collection, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flower_data import fs
from flower_data.build.plan import STATE_DIR, BuildError

#: Under the state dir: per dataset, the shard names the build wrote or planned in ``<dataset>/``.
#: Written before the write pass (so a rerun after a crash still knows every shard it may have
#: written) and rewritten to the kept shards at the end.
SHARD_LEDGER = "shards"
#: The per-dataset statistics file the build writes next to its shards.
STATS_FILE = "dataset_statistics.json"
#: Top-level files the build writes.
TOP_FILES = ("soup.json", "report.md")
#: Report plots (``report.py``) and their temporary files (``.<name>.<pid>.<random>.tmp.png``;
#: ``.<stem>.<pid>.tmp.png`` from earlier versions).
_PLOT = re.compile(r"(actions_.+|contact_sheet)\.png|\.(actions_.+|contact_sheet)(\.png)?\.\d+(\.[0-9a-f]+)?\.tmp\.png")
#: Temporary files of ``flower_data.atomic.write_json_atomic``, the only writer in the state dir
#: (``.<name>.<pid>.<random>.tmp``; ``.<name>.<pid>.tmp`` from earlier versions).
_STATE_TEMP = re.compile(r"\..+\.json\.\d+(\.[0-9a-f]+)?\.tmp")
#: The probe of ``fs.check_writable`` (``_build/.write-probe.<pid>.<random>.tmp``), left where a driver died.
_PROBE = re.compile(r"\.write-probe\.\d+\.[0-9a-f]+\.tmp")
#: Completion records read at once from object storage (one request each).
_READERS = 16


def show(location: str | Path) -> str:
    """``location`` for messages: a local path as it is, a remote one without any secret (``fs.display``)."""
    s = str(location)
    return fs.display(s) if fs.is_remote(s) else str(fs.local_path(s))


def read_json(path: str | Path) -> Any | None:
    """The JSON in ``path``, or None where it is missing or not JSON (then it is redone)."""
    try:
        return json.loads(fs.read_text(path) if fs.is_remote(path) else Path(path).read_text())
    except (OSError, ValueError):
        return None


def _read_all(paths: Sequence[str]) -> list[Any | None]:
    """``read_json`` of each of ``paths``; on object storage several requests at once."""
    if len(paths) < 2 or not fs.is_remote(paths[0]):
        return [read_json(p) for p in paths]
    with ThreadPoolExecutor(min(_READERS, len(paths))) as pool:
        return list(pool.map(read_json, paths))


def ledger_path(output: str | Path, dataset: str) -> str:
    return fs.join(str(output), STATE_DIR, SHARD_LEDGER, f"{dataset}.json")


def check_writable(output: str) -> None:
    """Raise ``fs.StorageError`` unless the build can write under ``output``: on object storage the
    bucket must exist (asked first: some stores make a missing bucket on a first write) and a probe
    object is written and deleted (``fs.check_writable``), so bad credentials, a missing bucket or
    missing rights fail before any work, naming the bucket and the operation. Locally nothing."""
    scheme = fs.scheme_of(output)
    if scheme in ("s3", "gs", "gcs"):
        rest, sep, query = output.split("://", 1)[1].partition("?")
        bucket = rest.split("/", 1)[0]
        try:
            missing = not fs.exists(f"{scheme}://{bucket}{sep}{query}")
        except OSError:  # not allowed to ask (HeadBucket): the probe's write below says why
            missing = False
        if missing:
            raise fs.StorageError(f"cannot write {fs.display(output)}: bucket {bucket!r} does not exist")
    fs.check_writable(output)


def _children(folder: str) -> list[tuple[str, str]]:
    """(name, kind) of what is directly in ``folder``, by name; kind is ``dir``, ``file`` or ``other``
    (a local socket, a broken link). On object storage: the objects and the prefixes under it."""
    if fs.is_remote(folder):
        return sorted([(n, "file") for n in fs.list_files(folder)] + [(n, "dir") for n in fs.list_dirs(folder)])
    root = fs.local_path(folder)
    if not root.is_dir():
        return []
    return [(p.name, "dir" if p.is_dir() else "file" if p.is_file() else "other") for p in sorted(root.iterdir())]


def _tree(folder: str) -> list[str]:
    """Names (``/``-separated, relative to ``folder``) of everything under it that is not a folder,
    in path order."""
    if fs.is_remote(folder):
        return sorted(fs.list_files(folder, recursive=True), key=lambda n: n.split("/"))
    root = fs.local_path(folder)
    return [x.relative_to(root).as_posix() for x in sorted(root.rglob("*")) if not x.is_dir()]


def _temp_of(name: str, targets: Collection[str]) -> bool:
    """``name`` is a temporary file of the build's atomic writers for one of ``targets``
    (``.<target>.<pid>[.<random>].tmp``: write_shard, write_soup, write_json_atomic, the report)."""
    if not (name.startswith(".") and name.endswith(".tmp")):
        return False
    return any(name[i] == "." and name[1:i] in targets for i in range(2, len(name) - 4))


def _owned_shards(output: str, dataset: str) -> frozenset[str]:
    """Shard names (``<dataset>/<file>.tar``) the build's shard list and completion records say it wrote."""
    names: set[str] = set()
    ledger = read_json(ledger_path(output, dataset))
    if isinstance(ledger, dict) and isinstance(ledger.get("shards"), list):
        names.update(n for n in ledger["shards"] if isinstance(n, str))
    done = fs.join(output, STATE_DIR, "done", dataset)
    for rec in _read_all([fs.join(done, n) for n, _ in _children(done) if n.endswith(".json")]):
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
    foreign: frozenset[str]
    """Locations of files (and folders) the build did not write, in the places it writes: never
    removed nor overwritten."""


def _not_a_folder(output: str) -> bool:
    if fs.is_remote(output):
        return fs.stat(output) is not None  # an object at the prefix's own name
    p = fs.local_path(output)
    return p.exists() and not p.is_dir()


def inspect_output(output: str | Path, datasets: Sequence[str], *, allow_foreign: bool) -> OutputState:
    """Sort what ``output`` holds into the build's own files and foreign ones; refuse foreign ones
    unless ``allow_foreign``, and always refuse one at a path the build writes (it would be overwritten).

    Places the build writes: ``soup.json``, ``report.md``, ``plots/``, ``_build/`` and each
    ``<dataset>/``. In an earlier build, what the build writes there is its own (shards only where
    its records or shard list name them); a folder that is not an earlier build has nothing of it."""
    out = str(output)
    if _not_a_folder(out):
        raise BuildError(f"output {show(out)}: exists and is not a folder")
    top = _children(out)
    if not top:
        return OutputState(earlier_build=False, owned={n: frozenset() for n in datasets}, foreign=frozenset())
    state = fs.join(out, STATE_DIR)
    earlier = any(k == "dir" and n in ("stats", "done") for n, k in _children(state))
    owned = {n: _owned_shards(out, n) if earlier else frozenset() for n in datasets}
    foreign: list[str] = []
    for name, kind in top:
        p = fs.join(out, name)
        if name == STATE_DIR and kind == "dir":
            if not earlier:
                foreign.extend(fs.join(p, x) for x in _tree(p) if not _PROBE.fullmatch(x))
        elif name == "plots" and kind == "dir":
            foreign.extend(
                fs.join(p, x) for x, k in _children(p) if not (earlier and k == "file" and _PLOT.fullmatch(x))
            )
        elif name in datasets and kind == "dir":
            targets = {s.split("/", 1)[1] for s in owned[name]} | {STATS_FILE}
            foreign.extend(
                fs.join(p, x)
                for x, k in _children(p)
                if not (earlier and k == "file" and (x in targets or _temp_of(x, targets)))
            )
        elif name in TOP_FILES or _temp_of(name, TOP_FILES):
            if not (earlier and kind == "file"):
                foreign.append(p)
        elif not earlier or name in (STATE_DIR, "plots", *datasets):  # (the last: a file where a folder goes)
            foreign.append(p)
    if foreign and not allow_foreign:
        shown = ", ".join(show(p) for p in foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        what = "holds files this build did not write" if earlier else "is not empty and not an earlier build"
        raise BuildError(
            f"output {show(out)}: {what}: {shown}; build into a new or empty folder, or pass "
            "--allow-foreign-files to build beside them (they are left untouched)"
        )
    writes = {fs.join(out, f) for f in TOP_FILES} | {fs.join(out, "plots", "contact_sheet.png")}
    folders = {fs.join(out, STATE_DIR), fs.join(out, "plots")}
    for n in datasets:
        writes |= {fs.join(out, "plots", f"actions_{n}.png"), fs.join(out, n, STATS_FILE), ledger_path(out, n)}
        folders.add(fs.join(out, n))
    for p in foreign:
        if p in writes or (p in folders and not fs.is_dir(p)):
            raise BuildError(clash_message(out, p))
    return OutputState(earlier_build=earlier, owned=owned, foreign=frozenset(foreign))


def clash_message(output: str | Path, path: str | Path) -> str:
    """The error for a foreign file at ``path``, where the build writes."""
    return (
        f"output {show(output)}: {show(path)} was not written by this build and is where the build writes; "
        "move it away (foreign files are never overwritten, --allow-foreign-files or not)"
    )


def remove_stale(
    output: str | Path, dataset: str, keep: Collection[str], owned: Collection[str], foreign: Collection[str] = ()
) -> list[str]:
    """Delete the tars of ``dataset`` the build wrote (``owned``) that are not in ``keep`` (an earlier
    build with other options) and temporary files of its killed writers; nothing in ``foreign``, nothing
    else. Runs after every task has finished, so no writer is still using them."""
    removed: list[str] = []
    folder = fs.join(str(output), dataset)
    prefix = f"{dataset}/"
    mine = {s[len(prefix) :] for s in owned if s.startswith(prefix)}
    kept = {s[len(prefix) :] for s in keep if s.startswith(prefix)}
    targets = mine | kept | {STATS_FILE}
    for name, kind in _children(folder):
        p = fs.join(folder, name)
        if p in foreign or kind != "file":
            continue
        if (name in mine and name not in kept) or _temp_of(name, targets):
            fs.delete(p)
            removed.append(prefix + name)
    return removed


def remove_temps(output: str | Path, foreign: Collection[str] = ()) -> list[str]:
    """Delete temporary files the build's writers left outside the dataset folders (a worker killed,
    a full disk): in the state dir (and a write probe there), of ``soup.json`` and ``report.md``, of
    the plots. Nothing in ``foreign``."""
    out = str(output)
    state, plots = fs.join(out, STATE_DIR), fs.join(out, "plots")
    found = [
        fs.join(state, x)
        for x in _tree(state)
        if _STATE_TEMP.fullmatch(x.rsplit("/", 1)[-1]) or _PROBE.fullmatch(x.rsplit("/", 1)[-1])
    ]
    found += [fs.join(out, n) for n, k in _children(out) if k == "file" and _temp_of(n, TOP_FILES)]
    found += [fs.join(plots, n) for n, k in _children(plots) if k == "file" and _PLOT.fullmatch(n)]
    removed = []
    for p in sorted(found):
        if fs.basename(p).startswith(".") and p not in foreign and (fs.is_remote(p) or Path(p).is_file()):
            fs.delete(p)
            removed.append(p)
    return removed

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
"""

from __future__ import annotations

import json
import re
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flower_data.build.plan import STATE_DIR, BuildError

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
#: Temporary files of ``flower_data.atomic.write_json_atomic`` (``.<name>.<pid>.tmp``), the only writer in the state dir.
_STATE_TEMP = re.compile(r"\..+\.json\.\d+\.tmp")


def read_json(path: Path) -> Any | None:
    """The JSON in ``path``, or None where it is missing or not JSON (then it is redone)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def ledger_path(output: Path, dataset: str) -> Path:
    return output / STATE_DIR / SHARD_LEDGER / f"{dataset}.json"


def _temp_of(name: str, targets: Collection[str]) -> bool:
    """``name`` is a temporary file of the build's atomic writers for one of ``targets``
    (``.<target>.<pid>[.<random>].tmp``: write_shard, write_soup, write_json_atomic, the report)."""
    if not (name.startswith(".") and name.endswith(".tmp")):
        return False
    return any(name[i] == "." and name[1:i] in targets for i in range(2, len(name) - 4))


def _owned_shards(output: Path, dataset: str) -> frozenset[str]:
    """Shard names (``<dataset>/<file>.tar``) the build's shard list and completion records say it wrote."""
    names: set[str] = set()
    ledger = read_json(ledger_path(output, dataset))
    if isinstance(ledger, dict) and isinstance(ledger.get("shards"), list):
        names.update(n for n in ledger["shards"] if isinstance(n, str))
    for path in sorted((output / STATE_DIR / "done" / dataset).glob("*.json")):
        rec = read_json(path)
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
            raise BuildError(clash_message(output, p))
    return OutputState(earlier_build=earlier, owned=owned, foreign=frozenset(foreign))


def clash_message(output: Path, path: Path) -> str:
    """The error for a foreign file at ``path``, where the build writes."""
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

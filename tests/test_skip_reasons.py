"""SkipReason: one string enum for every skip reason; members behave as their counter strings, the
docs' reason tables name only members, and no reason is written as a bare string in the code."""

from __future__ import annotations

import ast
import json
import pickle
import re
from dataclasses import asdict
from pathlib import Path

import pytest

from flower_data.episode import EpisodeError, Skip
from flower_data.skip_reasons import EPISODE_REASONS, LOADER_REASONS, SkipReason

ROOT = Path(__file__).resolve().parents[1]
VALUES = {m.value for m in SkipReason}


def test_members_are_their_strings() -> None:
    m = SkipReason.CORRUPT_RECORD
    assert m == "corrupt_record" and "corrupt_record".__eq__(m)
    assert str(m) == "corrupt_record" and f"{m}" == "corrupt_record" and "-".join([m]) == "corrupt_record"
    assert f"{m:>16}" == "  corrupt_record" and format(m, "") == "corrupt_record"
    assert json.dumps(m) == '"corrupt_record"'
    assert json.dumps({m: 1, SkipReason.FILTERED_UNSUCCESSFUL: 2}, sort_keys=True) == (
        '{"corrupt_record": 1, "filtered:unsuccessful": 2}'
    )
    assert hash(m) == hash("corrupt_record") and {m: 1}["corrupt_record"] == 1 and {"corrupt_record": 1}[m] == 1
    assert SkipReason("corrupt_record") is m
    assert pickle.loads(pickle.dumps(m)) is m
    assert isinstance(m, str)


def test_values_are_unique_and_grouped() -> None:
    assert len(VALUES) == len(SkipReason)
    assert set(SkipReason) == EPISODE_REASONS | LOADER_REASONS
    assert {SkipReason.WRONG_SHAPE} == EPISODE_REASONS & LOADER_REASONS  # both an episode's and a sample's


def test_skip_round_trips_through_json_as_a_member() -> None:
    skip = EpisodeError("d", "e #1", "action", SkipReason.NAN_ACTION, "NaN at step 3").to_skip(3)
    assert skip.reason is SkipReason.NAN_ACTION
    text = json.dumps(asdict(skip), sort_keys=True)
    assert '"reason": "nan_action"' in text
    back = Skip(**json.loads(text))
    assert back == skip and back.reason is SkipReason.NAN_ACTION
    assert skip.message() == "dataset 'd', episode e #1, field 'action': nan_action: NaN at step 3"
    assert str(EpisodeError("d", "e #1", None, SkipReason.TOO_SHORT, "x")) == "dataset 'd', episode e #1: too_short: x"
    with pytest.raises(ValueError):
        Skip(dataset="d", index=0, episode_id="e", reason="no_such_reason")  # type: ignore[arg-type]


def _table_reasons(doc: Path) -> set[str]:
    """Backticked names in the first column of every ``| reason | ... |`` table of ``doc``."""
    found: set[str] = set()
    in_table = False
    for line in doc.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.lstrip().startswith("|") else []
        if not cells:
            in_table = False
        elif cells[0] == "reason":
            in_table = True
        elif in_table and not set(cells[0]) <= set("-: "):
            found.update(re.findall(r"`([^`]+)`", cells[0]))
    return found


@pytest.mark.parametrize(
    ("doc", "group"), [("docs/datasets.md", EPISODE_REASONS), ("docs/streaming.md", LOADER_REASONS)]
)
def test_the_docs_reason_tables_name_the_members(doc: str, group: frozenset[SkipReason]) -> None:
    named = _table_reasons(ROOT / doc)
    assert named, f"no reason table found in {doc}"
    assert named <= VALUES, f"{doc} names reasons that are not SkipReason members: {sorted(named - VALUES)}"
    missing = {m.value for m in group} - named
    assert not missing, f"{doc}'s reason tables leave out {sorted(missing)}"


def _bare_reasons(path: Path) -> list[str]:
    """``file:line 'value'`` for each string constant equal to a reason (docstrings left out)."""
    tree = ast.parse(path.read_text(), str(path))
    docstrings = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
    return [
        f"{path.relative_to(ROOT)}:{n.lineno} {n.value!r}"
        for n in ast.walk(tree)
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value in VALUES and id(n) not in docstrings
    ]


def _files(*places: str) -> list[Path]:
    out: list[Path] = []
    for place in places:
        p = ROOT / place
        out.extend(sorted(p.rglob("*.py")) if p.is_dir() else [p] if p.exists() else [])
    return [p for p in out if p.name != "skip_reasons.py"]


def test_the_scan_finds_a_bare_reason() -> None:
    f = ROOT / "tests" / "test_skip_reasons.py"
    assert any("'corrupt_record'" in hit for hit in _bare_reasons(f))  # this file compares against strings


def test_readers_transforms_and_build_use_the_members() -> None:
    files = _files("flower_data/sources", "flower_data/standardize.py", "flower_data/episode.py", "flower_data/build")
    assert len(files) > 10
    hits = [h for f in files for h in _bare_reasons(f)]
    assert not hits, hits


def test_the_loader_uses_the_members() -> None:
    files = _files("flower_data/streaming", "flower_data/shards", "flower_data/shards.py")
    assert files
    hits = [h for f in files for h in _bare_reasons(f)]
    assert not hits, hits

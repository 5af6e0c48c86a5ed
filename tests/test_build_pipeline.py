"""The build stages in-process (no Ray): values against numpy, skips, strict, resume, determinism."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from build_helpers import FAKE_DATA, FakeSource, fake_soup, ref_chunks, ref_normalize, tree_digest
from PIL import Image

from flower_data.build import BuildError, BuildOptions, LocalExecutor, check_frame, in_order, sample_order
from flower_data.build_driver import run_build
from flower_data.manifest import load_manifest
from flower_data.shards import read_shard
from flower_data.soup import load_soup
from flower_data.sources import READERS

BAD = {2: "nan_action", 5: "missing_key", 7: "undecodable_image", 9: "too_short"}


@pytest.fixture(autouse=True)
def fake_reader(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(READERS, "fake", FakeSource)


def build(tmp: Path, out: str, **kw: object) -> object:
    manifest = load_manifest(tmp / "fake.yaml")
    opts = {"output": str(tmp / out), "shard_size": 16, "max_episodes_per_task": 4, "seed": 3, **kw}
    return run_build(manifest, BuildOptions(**opts), LocalExecutor(), log=lambda s: None)  # type: ignore[arg-type]


def test_every_sample_matches_numpy_reference(tmp_path: Path) -> None:
    fake_soup(tmp_path, bad=BAD)
    build(tmp_path, "soup")
    soup = load_soup(tmp_path / "soup")
    assert [d.name for d in soup.datasets] == ["arm_a", "arm_b"]
    assert [s.name for s in soup.action_spaces] == ["eef_delta", "joint_pos"]  # order of first use
    assert soup.datasets[0].weight == pytest.approx(0.75)
    H = soup.chunk_length
    for d in soup.datasets:
        raw = {e.index: e for e in FAKE_DATA[str(tmp_path / ("src_a" if d.name == "arm_a" else "src_b"))]}
        good = {i: e for i, e in raw.items() if i not in BAD or d.name != "arm_a"}
        space = soup.action_space(d.action_space)
        # Statistics: exact moments, quantiles within 0.1% of the range, over all kept transitions.
        acts = np.concatenate([np.asarray(e.steps["action"], dtype=np.float64) for e in good.values()])
        st = d.statistics.action
        np.testing.assert_allclose(st.mean, acts.mean(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(st.std, acts.std(0), rtol=1e-9, atol=1e-12)
        rng_ = acts.max(0) - acts.min(0)
        assert np.all(np.abs(np.asarray(st.q01) - np.quantile(acts, 0.01, axis=0)) <= 1e-3 * rng_ + 1e-12)
        assert np.all(np.abs(np.asarray(st.q99) - np.quantile(acts, 0.99, axis=0)) <= 1e-3 * rng_ + 1e-12)
        assert list(st.mask) == [i not in space.gripper for i in range(space.dim)]
        assert d.statistics.num_trajectories == d.episodes == len(good)
        assert d.statistics.num_transitions == d.samples == len(acts)
        q01, q99 = np.float32(st.q01), np.float32(st.q99)
        repeat = np.array([space.kind == "absolute" or i in space.gripper for i in range(space.dim)])
        seen: dict[int, set[int]] = {}
        total = 0
        for info in d.shards:
            episodes_in_shard = set()
            for s in read_shard(tmp_path / "soup" / info.name):
                total += 1
                ep, t = int(s.meta["episode"]), int(s.meta["step"])
                episodes_in_shard.add(ep)
                seen.setdefault(ep, set()).add(t)
                a = np.asarray(good[ep].steps["action"], dtype=np.float64)
                chunk, valid = ref_chunks(a, H, repeat)
                want = ref_normalize(chunk[t], q01, q99, np.asarray(st.mask))
                np.testing.assert_allclose(s.actions, want, atol=1e-6)
                assert s.actions.dtype == np.float32
                np.testing.assert_array_equal(s.actions_valid, valid[t])
                assert s.actions[:, 1].tolist() == [0.0] * H  # constant dim -> 0
                if d.has_proprio:
                    p = d.statistics.proprio
                    assert p is not None
                    wantp = ref_normalize(
                        good[ep].steps["state"][t].astype(np.float64),
                        np.float32(p.q01),
                        np.float32(p.q99),
                        np.ones(len(p.q01), bool),
                    )
                    np.testing.assert_allclose(s.proprio, wantp, atol=1e-6)
                else:
                    assert s.proprio is None
                assert dict(s.meta) == {
                    "dataset": d.name,
                    "robot_type": d.robot_type,
                    "action_space": d.action_space,
                    "language": f"task {ep % 3} of {d.name}",
                    "episode": ep,
                    "step": t,
                    "episode_length": len(a),
                    "control_hz": d.control_hz,
                }
                img = np.asarray(Image.open(io.BytesIO(s.images["primary"])).convert("RGB"), dtype=np.float64)
                src = good[ep].steps["image"][t]
                src_img = Image.open(io.BytesIO(src)).convert("RGB") if isinstance(src, bytes) else Image.fromarray(src)
                ref = np.asarray(src_img.resize((20, 16), Image.Resampling.LANCZOS), dtype=np.float64)
                assert img.shape == (16, 20, 3) and np.abs(img - ref).mean() < 6
            assert len(episodes_in_shard) > 1 or d.samples <= 16  # shards mix episodes
            assert info.samples == sum(1 for _ in read_shard(tmp_path / "soup" / info.name))
        assert total == d.samples
        assert seen == {i: set(range(len(np.asarray(e.steps["action"])))) for i, e in good.items()}
    assert dict(soup.datasets[0].skipped) == {"missing_key": 1, "nan_action": 1, "too_short": 1, "undecodable_image": 1}
    assert dict(soup.datasets[1].skipped) == {}
    ovla = json.loads((tmp_path / "soup" / "arm_a" / "dataset_statistics.json").read_text())
    assert set(ovla["arm_a"]) == {"action", "proprio", "num_transitions", "num_trajectories"}
    report = (tmp_path / "soup" / "report.md").read_text()
    assert "undecodable_image: 1" in report and "arm_a #7" in report
    assert {p.name for p in (tmp_path / "soup" / "plots").iterdir()} == {
        "actions_arm_a.png",
        "actions_arm_b.png",
        "contact_sheet.png",
    }


def test_rebuild_and_resume_are_byte_identical(tmp_path: Path) -> None:
    fake_soup(tmp_path, bad=BAD)
    build(tmp_path, "a")
    ref = tree_digest(tmp_path / "a")
    assert any(k.endswith(".tar") for k in ref) and "soup.json" in ref
    build(tmp_path, "b")
    assert tree_digest(tmp_path / "b") == ref  # from scratch
    # Simulated crash: a shard gone, one truncated, a completion record gone, a temp file left.
    tars = sorted((tmp_path / "a" / "arm_a").glob("*.tar"))
    tars[0].unlink()
    tars[-1].write_bytes(tars[-1].read_bytes()[:1000])
    next((tmp_path / "a" / "_build" / "done" / "arm_b").glob("*.json")).unlink()
    (tmp_path / "a" / "arm_a" / ".arm_a-train-000001.tar.123.abc.tmp").write_bytes(b"partial")
    (tmp_path / "a" / "soup.json").unlink()
    res = build(tmp_path, "a")
    assert tree_digest(tmp_path / "a") == ref
    assert sum(r.reused_shards for r in res.datasets) > 0  # type: ignore[attr-defined]
    # Other options into the same folder: stale shards are removed, result equals a fresh build.
    build(tmp_path, "a", shard_size=1000)
    build(tmp_path, "c", shard_size=1000)
    assert tree_digest(tmp_path / "a") == tree_digest(tmp_path / "c") != ref


def test_strict_fails_on_any_skip(tmp_path: Path) -> None:
    fake_soup(tmp_path, bad={3: "too_short"})
    with pytest.raises(BuildError, match=r"(?s)--strict: 1 episode.*arm_a #3.*too_short"):
        build(tmp_path, "soup", strict=True)
    assert not (tmp_path / "soup" / "soup.json").exists()


def test_all_bad_dataset_fails_naming_it(tmp_path: Path) -> None:
    fake_soup(tmp_path, all_bad_b=True)
    with pytest.raises(BuildError, match=r"dataset 'arm_b': no usable episodes \(6 skipped: \{'nan_action': 6\}\)"):
        build(tmp_path, "soup")


def test_check_frame_and_order_helpers() -> None:
    from build_helpers import frame, jpeg

    good = jpeg(frame(np.random.default_rng(0), 40, 48))
    assert check_frame(good) is None
    assert check_frame(good[: len(good) // 2]) is not None
    assert check_frame(b"not an image") is not None
    assert check_frame(np.zeros((4, 4, 3), np.uint8)) is None
    assert check_frame(np.zeros((4, 4), np.uint8)) is not None
    assert list(in_order([(2, {"x": 2}), (0, {"x": 0}), (1, {"x": 1})])) == [
        (0, {"x": 0}),
        (1, {"x": 1}),
        (2, {"x": 2}),
    ]
    p = sample_order(0, "d", 1, 50)
    assert sorted(p.tolist()) == list(range(50)) and p.tolist() != list(range(50))
    assert np.array_equal(p, sample_order(0, "d", 1, 50)) and not np.array_equal(p, sample_order(1, "d", 1, 50))


def test_copy_of_build_verifies_elsewhere(tmp_path: Path) -> None:
    """Records hold relative names only: a moved soup folder still resumes without rebuilding."""
    fake_soup(tmp_path)
    build(tmp_path, "a")
    shutil.copytree(tmp_path / "a", tmp_path / "moved")
    res = build(tmp_path, "moved")
    assert all(r.reused_shards == len(load_soup(tmp_path / "moved").dataset(r.name).shards) for r in res.datasets)  # type: ignore[attr-defined]

"""Raw LIBERO HDF5 reader: exact read-back, numeric demo order, folders of task files, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from flower_data import synth
from flower_data.episode import EpisodeError, RawEpisode, Skip
from flower_data.sources import open_source
from flower_data.sources.libero_hdf5 import LiberoHdf5Source
from tests.helpers import factories

EPISODES = 12  # demo_10 and demo_11 must come after demo_9


@pytest.fixture(scope="module")
def task_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return factories.write_libero_hdf5(tmp_path_factory.mktemp("libero"), EPISODES, seed=6)


@pytest.fixture()
def copy(task_file: Path, tmp_path: Path) -> Path:
    return Path(shutil.copy(task_file, tmp_path / task_file.name))


def _read(path: Path, max_episodes: int = 5, **kw: object) -> list[RawEpisode | Skip]:
    src = open_source("libero", "libero_hdf5", str(path))
    return [e for p in src.plan(max_episodes) for e in src.read(p, **kw)]  # type: ignore[arg-type]


def test_read_back_equals_what_synth_wrote_in_numeric_demo_order(task_file: Path) -> None:
    truth = synth.generate(synth.LIBERO_HDF5, EPISODES, seed=6)
    got = _read(task_file)
    assert [e.episode_id for e in got] == [f"{task_file.name}/data/demo_{i}" for i in range(EPISODES)]
    for i, (ep, want) in enumerate(zip(got, truth, strict=True)):
        assert isinstance(ep, RawEpisode) and ep.index == i
        assert set(ep.steps) == set(want.steps)
        for key, value in want.steps.items():
            np.testing.assert_array_equal(ep.steps[key], value, err_msg=key)
        assert ep.metadata["language_instruction"] == want.metadata["language_instruction"] != ""
        assert ep.metadata["problem_info"]["language_instruction"] == want.metadata["language_instruction"]
        assert ep.metadata["demo"] == f"demo_{i}"
    src = open_source("libero", "libero_hdf5", str(task_file))
    assert {
        "obs/agentview_rgb",
        "obs/eye_in_hand_rgb",
        "obs/ee_states",
        "obs/gripper_states",
        "obs/joint_states",
    } <= src.step_keys()
    assert {"actions", "language_instruction"} <= src.step_keys()


def test_a_folder_of_task_files_plans_per_file(tmp_path: Path) -> None:
    factories.write_libero_hdf5(tmp_path, 3, seed=0, task="A_task")
    factories.write_libero_hdf5(tmp_path, 4, seed=1, task="B_task")
    src = open_source("libero", "libero_hdf5", str(tmp_path / "libero_hdf5"))
    plan = src.plan(2)
    assert [(p.file, p.start, p.stop) for p in plan] == [
        ("A_task_demo.hdf5", 0, 2),
        ("A_task_demo.hdf5", 2, 3),
        ("B_task_demo.hdf5", 3, 5),
        ("B_task_demo.hdf5", 5, 7),
    ]
    got = [e for p in plan for e in src.read(p)]
    b_truth = synth.generate(synth.LIBERO_HDF5, 4, seed=1)
    assert isinstance(got[4], RawEpisode) and got[4].episode_id == "B_task_demo.hdf5/data/demo_1"
    np.testing.assert_array_equal(got[4].steps["actions"], b_truth[1].steps["actions"])


def test_images_false_leaves_pixels_out(task_file: Path) -> None:
    ep = _read(task_file, images=False)[0]
    assert isinstance(ep, RawEpisode) and not any(k.endswith("_rgb") for k in ep.steps) and "actions" in ep.steps


def _replace(path: Path, demo: int, key: str, value: np.ndarray | None) -> None:
    with h5py.File(path, "r+") as f:
        g = f[f"data/demo_{demo}"]
        del g[key]
        if value is not None:
            g.create_dataset(key, data=value)


def _get(path: Path, demo: int, key: str) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return np.asarray(f[f"data/demo_{demo}/{key}"][()])


def _nan(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[1, 2] = np.nan
    return a


CASES = {
    "missing_key": ("actions", lambda a: None, "missing_key", "actions"),
    "wrong_dtype": ("actions", lambda a: a.astype(np.int32), "wrong_dtype", "actions"),
    "wrong_shape": ("actions", lambda a: a[:, :6], "wrong_shape", "actions"),
    "inconsistent_length": ("actions", lambda a: a[:-1], "inconsistent_length", None),
    "nan_action": ("actions", _nan, "nan_action", "actions"),
    "nan_state": ("obs/joint_states", _nan, "non_finite", "obs/joint_states"),
    "image_dtype": ("obs/agentview_rgb", lambda a: a.astype(np.float32), "wrong_dtype", "obs/agentview_rgb"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_demo_raises_or_is_skipped(copy: Path, case: str) -> None:
    key, change, reason, field = CASES[case]
    _replace(copy, 3, key, change(_get(copy, 3, key)))
    out = _read(copy, errors="skip")
    assert [i for i, e in enumerate(out) if isinstance(e, Skip)] == [3]
    skip = out[3]
    assert isinstance(skip, Skip) and skip.reason == reason and skip.field == field
    with pytest.raises(EpisodeError) as err:
        _read(copy)
    assert f"{copy.name}/data/demo_3" in str(err.value) and "'libero'" in str(err.value) and reason in str(err.value)


def test_empty_demo(copy: Path) -> None:
    with h5py.File(copy, "r+") as f:
        g = f["data/demo_5"]
        for key in list(g.keys()):
            if isinstance(g[key], h5py.Dataset):
                data = g[key][()]
                del g[key]
                g.create_dataset(key, data=data[:0])
        for key in list(g["obs"].keys()):
            data = g["obs"][key][()]
            del g["obs"][key]
            g["obs"].create_dataset(key, data=data[:0])
    out = _read(copy, errors="skip")
    assert isinstance(out[5], Skip) and out[5].reason == "empty_episode"


def test_unopenable_file_and_missing_problem_info(tmp_path: Path, copy: Path) -> None:
    bad = tmp_path / "broken_demo.hdf5"
    bad.write_bytes(copy.read_bytes()[:2048])
    with pytest.raises(ValueError, match=r"'libero'.*cannot open HDF5 file .*broken_demo.hdf5"):
        LiberoHdf5Source("libero", str(bad))
    with h5py.File(copy, "r+") as f:
        del f["data"].attrs["problem_info"]
    with pytest.raises(ValueError, match="problem_info"):
        LiberoHdf5Source("libero", str(copy))


def test_keys_read_only_those_fields(task_file: Path) -> None:
    """``keys`` reads and returns only the named fields, with a full read's values; the instruction
    alone still has one entry per step; an unknown key is an error naming the dataset."""
    full = _read(task_file)
    some = _read(task_file, keys={"actions", "language_instruction"})
    only_text = _read(task_file, keys={"language_instruction"})
    for a, b, c in zip(full, some, only_text, strict=True):
        assert isinstance(a, RawEpisode) and isinstance(b, RawEpisode) and isinstance(c, RawEpisode)
        assert set(b.steps) == {"actions", "language_instruction"} and set(c.steps) == {"language_instruction"}
        np.testing.assert_array_equal(b.steps["actions"], a.steps["actions"])
        assert list(b.steps["language_instruction"]) == list(a.steps["language_instruction"])
        assert list(c.steps["language_instruction"]) == list(a.steps["language_instruction"])
    with pytest.raises(ValueError, match=r"'libero'.*\['nope'\]"):
        _read(task_file, keys={"nope"})

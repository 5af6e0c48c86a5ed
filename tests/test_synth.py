"""The synthetic twins: layouts, determinism, realistic values (values checked against numpy)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from flower_data import synth
from flower_data.synth.specs import RLDS_SPECS
from flower_data.synth.values import FRANKA_LOWER, FRANKA_UPPER


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def twins(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Path]]:
    out = tmp_path_factory.mktemp("twins")
    return out, synth.write_all(out, episodes=4, seed=3)


def test_output_layout(twins: tuple[Path, dict[str, Path]]) -> None:
    out, paths = twins
    assert list(paths) == list(synth.DATASETS)
    for name, spec in RLDS_SPECS.items():
        assert paths[name] == out / name / spec.version
        info = json.loads((paths[name] / "dataset_info.json").read_text())
        split = next(s for s in info["splits"] if s["name"] == "train")
        assert [int(n) for n in split["shardLengths"]] == [2, 2]  # several files for the build job
        assert len(list(paths[name].glob(f"{name}-train.tfrecord-*"))) == 2
    assert paths["real_kitchen_lang"] == out / "real_kitchen_lang.zarr"
    assert paths["libero_hdf5"] == out / "libero_hdf5" / f"{synth.LIBERO_HDF5_TASK}_demo.hdf5"
    assert not list(out.glob(".*")), "temporary folders left behind"


def test_byte_identical_for_a_seed(twins: tuple[Path, dict[str, Path]], tmp_path: Path) -> None:
    out, _ = twins
    synth.write_all(tmp_path, episodes=4, seed=3)
    assert _digests(tmp_path) == _digests(out)


def test_generate_deterministic_and_seed_sensitive() -> None:
    a, b = synth.generate("bridge_dataset", 3, seed=1), synth.generate("bridge_dataset", 3, seed=1)
    c = synth.generate("bridge_dataset", 3, seed=2)
    for x, y in zip(a, b, strict=True):
        for k in x.steps:
            np.testing.assert_array_equal(x.steps[k], y.steps[k])
    assert not np.array_equal(a[0].steps["observation/state"], c[0].steps["observation/state"][: a[0].length])


@pytest.mark.parametrize("name", synth.DATASETS)
def test_keys_dtypes_and_lengths_follow_the_spec(name: str) -> None:
    eps = synth.generate(name, 6, seed=0)
    lengths = [ep.length for ep in eps]
    assert min(lengths) < 20 and max(lengths) > 40
    for ep in eps:
        assert {len(v) for v in ep.steps.values()} == {ep.length}
        if name in RLDS_SPECS:
            spec = RLDS_SPECS[name]
            assert set(ep.steps) == set(spec.steps) and set(ep.metadata) == set(spec.episode)
            for key, f in spec.steps.items():
                v = ep.steps[key]
                if f.kind == "text":
                    assert v.dtype.kind == "U", key
                else:
                    assert v.dtype == np.dtype(f.dtype), key
                    assert v.shape[1:] == f.shape, key


def test_bridge_deltas_follow_state_and_gripper_is_continuous() -> None:
    eps = synth.generate("bridge_dataset", 6, seed=0)
    g = np.concatenate([ep.steps["action"][1:, 6] for ep in eps])
    assert g.min() >= 0 and g.max() <= 1
    assert ((g > 0.95) | (g < 0.05)).mean() > 0.7 and ((g > 0.1) & (g < 0.9)).any()
    assert (g < 0.05).any() and (g > 0.95).any()
    for ep in eps:
        state, action = ep.steps["observation/state"].astype(np.float64), ep.steps["action"]
        np.testing.assert_array_equal(action[0], 0.0)
        delta = state[2:, :6] - state[1:-1, :6]
        assert np.abs(action[1:-1, :6] - delta).max() < 0.002  # controller noise only
        assert 0.0005 < np.abs(delta[:, :3]).mean() < 0.01  # a few mm per step
        views = [ep.metadata[f"episode_metadata/has_image_{v}"] for v in range(4)]
        for v, has in enumerate(views):
            assert (ep.steps[f"observation/image_{v}"].max() > 0) == has


def test_fractal_relative_gripper_commands() -> None:
    g = np.concatenate(
        [ep.steps["action/gripper_closedness_action"] for ep in synth.generate("fractal20220817_data", 6)]
    )
    assert set(np.unique(np.round(g))) <= {-1.0, 0.0, 1.0} and (g == 1.0).any() and (g == -1.0).any()
    wv = np.concatenate([ep.steps["action/world_vector"] for ep in synth.generate("fractal20220817_data", 6)])
    assert np.abs(wv).max() <= 0.03


def test_droid_joints_success_failure_and_empty_instructions() -> None:
    eps = synth.generate("droid", 6)
    for ep in eps:
        for key in ("observation/joint_position", "action_dict/joint_position"):
            q = ep.steps[key]
            assert (q >= FRANKA_LOWER).all() and (q <= FRANKA_UPPER).all()
            np.testing.assert_array_equal(q, q.astype(np.float32).astype(np.float64))  # survives float32 storage
    paths = [ep.metadata["episode_metadata/file_path"] for ep in eps]
    assert any("/success/" in p for p in paths) and any("/failure/" in p for p in paths)
    empty = [
        all(ep.steps[k][0] == "" for k in ("language_instruction", "language_instruction_2", "language_instruction_3"))
        for ep in eps
    ]
    assert any(empty) and not all(empty)


def test_libero_gripper_and_image_orientation() -> None:
    from flower_data.synth.values import frames

    ep = synth.generate("libero_10_no_noops", 2)[0]
    assert set(np.unique(ep.steps["action"][:, 6])) == {-1.0, 1.0}
    # RLDS releases are upright (rotated 180 degrees from the simulator); raw HDF5 is upside down.
    np.testing.assert_array_equal(ep.steps["observation/image"], frames(ep.length, 256, 256, episode=0, view=0))
    raw = synth.generate("libero_hdf5", 2)[0]
    np.testing.assert_array_equal(
        raw.steps["obs/agentview_rgb"][:, ::-1, ::-1], frames(raw.length, 128, 128, episode=0, view=0)
    )


def test_cli_writes_selected_twins(tmp_path: Path) -> None:
    lines: list[str] = []
    assert (
        synth.main(["--out", str(tmp_path), "--episodes", "2", "--only", "real_kitchen_lang"], echo=lines.append) == 0
    )
    assert (tmp_path / "real_kitchen_lang.zarr").is_dir() and len(lines) == 1


#: Per twin, the action dims a task moves (raw units, per step), as its generator writes them.
TASK_DIMS = {
    "bridge_dataset": lambda s: s["action"][1:-1, :6],
    "fractal20220817_data": lambda s: np.concatenate([s["action/world_vector"], s["action/rotation_delta"]], axis=1),
    "cmu_play_fusion": lambda s: s["action"][:, :3],
    "dobbe": lambda s: s["action"][:-1, :6],
    "droid": lambda s: s["action_dict/joint_position"],
    "libero_10_no_noops": lambda s: s["action"][:, :6],
    "libero_goal_no_noops": lambda s: s["action"][:, :6],
    "real_kitchen_lang": lambda s: s["action"][:, :7],
    "so100_pickplace": lambda s: s["action"][:, :5],
}


@pytest.mark.parametrize("name", sorted(TASK_DIMS))
def test_the_task_decides_most_of_the_motion(name: str) -> None:
    """Episodes take turns between two tasks; on every dim the two tasks' mean actions lie more than
    two within-task standard deviations apart (what a policy reading the task can predict and the
    dataset's mean action cannot), for any seed."""
    for seed in (0, 4):
        eps = synth.generate(name, 8, seed=seed)
        by_task = [[np.asarray(TASK_DIMS[name](ep.steps), np.float64) for ep in eps[k::2]] for k in (0, 1)]
        means = [np.concatenate(a).mean(0) for a in by_task]
        within = np.sqrt(np.mean([np.concatenate(a).var(0) for a in by_task], axis=0))
        assert (np.abs(means[0] - means[1]) > 2 * within).all(), (seed, np.abs(means[0] - means[1]) / within)


def test_tasks_repeat_with_their_instruction_scene_and_grasp() -> None:
    eps = synth.generate("so100_pickplace", 6, seed=1)
    tasks = [str(ep.steps["task"][0]) for ep in eps]
    assert tasks[0::2] == [tasks[0]] * 3 and tasks[1::2] == [tasks[1]] * 3 and tasks[0] != tasks[1]
    front = "observation.images.front"
    n = min(ep.length for ep in eps)
    same = np.abs(eps[0].steps[front][:n].astype(int) - eps[2].steps[front][:n]).mean()
    other = np.abs(eps[0].steps[front][:n].astype(int) - eps[1].steps[front][:n]).mean()
    assert same < 6 and other > 4 * same  # a task's scene: alike but for the light; another task's: not
    # A grasp (pick) closes the gripper for most of the episode; a push leaves it open.
    assert all((ep.steps["observation.state"][:, 5] < 0.05).mean() > 0.5 for ep in eps[0::2])
    assert all((ep.steps["observation.state"][:, 5] > 0.95).all() for ep in eps[1::2])
    bridge = synth.generate("bridge_dataset", 4, seed=0)
    assert [str(ep.steps["language_instruction"][0]) for ep in bridge][3] == ""  # missing, the task still done

"""RLDS reader on the synthetic twins: exact read-back, planning by file shard, bad input."""

from __future__ import annotations

import io
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from flower_data import synth
from flower_data.episode import EpisodeError, RawEpisode, ReadSlice, Skip
from flower_data.sources import open_source
from flower_data.sources.rlds import RldsSource
from flower_data.synth.specs import RLDS_SPECS
from tests.helpers import factories

EPISODES, SEED = 5, 1


@pytest.fixture(scope="module")
def twins(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("rlds")
    return {name: factories.write_rlds(out, name, EPISODES, seed=SEED) for name in RLDS_SPECS}


def _src(path: Path, name: str = "ds") -> RldsSource:
    src = open_source(name, "rlds", str(path))
    assert isinstance(src, RldsSource)
    return src


#: What a read of the six-episode ``damaged_cmu`` fixture gives when record 1 alone is bad.
SECOND_SKIPPED = ["RawEpisode", "Skip", "RawEpisode", "RawEpisode", "RawEpisode", "RawEpisode"]


def _kinds(out: list[RawEpisode | Skip]) -> list[str]:
    return [type(e).__name__ for e in out]


def _read_all(src: RldsSource, max_episodes: int = 2, **kw: Any) -> list[RawEpisode | Skip]:
    return [e for part in src.plan(max_episodes) for e in src.read(part, **kw)]


def _decode(frames: list[bytes]) -> np.ndarray:
    return np.stack([np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in frames])


@pytest.mark.parametrize("name", list(RLDS_SPECS))
def test_read_back_equals_what_synth_wrote(twins: dict[str, Path], name: str) -> None:
    spec = RLDS_SPECS[name]
    truth = synth.generate(name, EPISODES, SEED)
    got = _read_all(_src(twins[name], name))
    assert [type(e) for e in got] == [RawEpisode] * EPISODES
    for i, (want, ep) in enumerate(zip(truth, got, strict=True)):
        assert isinstance(ep, RawEpisode) and ep.index == i and ep.length == want.length
        assert set(ep.steps) == set(spec.steps)
        for key, value in want.steps.items():
            f, have = spec.steps[key], ep.steps[key]
            if f.kind == "image":
                assert isinstance(have, list) and all(isinstance(b, bytes) for b in have)
                pixels = _decode(have)
                if f.encoding == "png":
                    np.testing.assert_array_equal(pixels, value, err_msg=key)
                else:
                    assert np.abs(pixels.astype(np.int16) - value).mean() < 3.0, key
            else:
                assert isinstance(have, np.ndarray) and have.dtype == value.dtype, key
                np.testing.assert_array_equal(have, value, err_msg=key)
        assert ep.metadata == dict(want.metadata)


def test_language_is_str_and_actions_keep_their_meaning(twins: dict[str, Path]) -> None:
    ep = _read_all(_src(twins["droid"]))[1]
    assert isinstance(ep, RawEpisode)
    lang = ep.steps["language_instruction"]
    assert isinstance(lang, np.ndarray) and lang.dtype.kind == "U" and isinstance(lang[0], str)
    assert ep.metadata["episode_metadata/file_path"].endswith("/trajectory.h5")
    joints = ep.steps["action_dict/joint_position"]
    assert isinstance(joints, np.ndarray) and joints.dtype == np.float64 and joints.shape[1:] == (7,)


@pytest.mark.parametrize("max_episodes", [1, 2, 100])
def test_plan_covers_every_episode_once_by_file(twins: dict[str, Path], max_episodes: int) -> None:
    src = _src(twins["bridge_dataset"])
    plan = src.plan(max_episodes)
    covered = [i for p in plan for i in range(p.start, p.stop)]
    assert covered == list(range(src.num_episodes())) == list(range(EPISODES))
    assert all(p.num_episodes <= max_episodes for p in plan)
    files = sorted(p.name for p in factories.shard_files(twins["bridge_dataset"]))
    assert sorted({p.file for p in plan}) == files and len(files) == 3
    lengths = [int(n) for n in src.builder.info.splits["train"].shard_lengths]
    for f, n in zip(files, lengths, strict=True):  # a slice never crosses a file boundary
        assert sum(p.num_episodes for p in plan if p.file == f) == n
    assert ReadSlice.from_dict(plan[0].to_dict()) == plan[0]


def test_slices_concatenated_equal_reading_everything(twins: dict[str, Path]) -> None:
    src = _src(twins["libero_goal_no_noops"])
    whole = ReadSlice(dataset="ds", format="rlds", path=src.path, split="train", start=0, stop=src.num_episodes())
    everything = list(src.read(whole))
    pieces = _read_all(src, max_episodes=1)
    assert [e.episode_id for e in pieces] == [e.episode_id for e in everything]
    for a, b in zip(pieces, everything, strict=True):
        assert isinstance(a, RawEpisode) and isinstance(b, RawEpisode) and a.index == b.index
        np.testing.assert_array_equal(a.steps["action"], b.steps["action"])
        assert a.steps["observation/image"] == b.steps["observation/image"]
    assert everything[2].episode_id == f"{factories.shard_files(twins['libero_goal_no_noops'])[1].name} #0"


def test_images_false_leaves_pixels_out(twins: dict[str, Path]) -> None:
    src = _src(twins["droid"])
    with_images = _read_all(src)
    without = _read_all(src, images=False)
    images = {k for k, s in RLDS_SPECS["droid"].steps.items() if s.kind == "image"}
    for a, b in zip(with_images, without, strict=True):
        assert isinstance(a, RawEpisode) and isinstance(b, RawEpisode)
        assert set(b.steps) == set(a.steps) - images
        np.testing.assert_array_equal(a.steps["action_dict/joint_position"], b.steps["action_dict/joint_position"])


def test_keys_parse_only_those_fields(twins: dict[str, Path]) -> None:
    """``keys`` limits the parse to the named step fields; their values equal a full read's."""
    src = _src(twins["fractal20220817_data"])
    full = _read_all(src)
    keys = {"action/world_vector", "observation/natural_language_instruction", "observation/image"}
    some = _read_all(src, keys=keys)
    no_images = _read_all(src, keys=keys, images=False)
    assert len(full) == len(some) == len(no_images) == EPISODES
    for a, b, c in zip(full, some, no_images, strict=True):
        assert isinstance(a, RawEpisode) and isinstance(b, RawEpisode) and isinstance(c, RawEpisode)
        assert set(b.steps) == keys and set(c.steps) == keys - {"observation/image"}
        assert (b.index, b.episode_id, b.metadata) == (a.index, a.episode_id, a.metadata)
        for k in keys:
            if isinstance(a.steps[k], np.ndarray):
                np.testing.assert_array_equal(b.steps[k], a.steps[k])
            else:
                assert list(b.steps[k]) == list(a.steps[k])
    part = src.plan(2)[0]
    with pytest.raises(ValueError, match=r"'ds'.*\['nope'\]"):
        next(src.read(part, keys={"nope", "action/world_vector"}))
    with pytest.raises(ValueError, match="not a str"):
        next(src.read(part, keys="action"))


def test_step_keys_come_from_features_json_without_tensorflow(twins: dict[str, Path]) -> None:
    code = (
        "import sys; from flower_data.sources import open_source; "
        f"s = open_source('b', 'rlds', {str(twins['fractal20220817_data'])!r}); "
        "print(sorted(s.step_keys())); print('tensorflow' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out[-1] == "False"
    assert eval(out[-2]) == sorted(RLDS_SPECS["fractal20220817_data"].steps)


def test_not_a_tfds_folder_and_unknown_option(tmp_path: Path, twins: dict[str, Path]) -> None:
    with pytest.raises(ValueError, match=r"'ds'.*not a prepared TFDS dataset folder"):
        open_source("ds", "rlds", str(tmp_path))
    with pytest.raises(ValueError, match="unknown rlds source option 'decode'"):
        open_source("ds", "rlds", str(twins["dobbe"]), options={"decode": True})
    with pytest.raises(ValueError, match="no split 'val'"):
        open_source("ds", "rlds", str(twins["dobbe"]), split="val").plan(4)


# ---------------------------------------------------------------------------------------------
# bad input: damage one record of the first shard (3 episodes in shard 0, 3 in shard 1)


def _edit(record: int, fn: Callable[[Any], None]) -> Callable[[Path], None]:
    def apply(path: Path) -> None:
        factories.edit_records(factories.shard_files(path)[0], lambda ex, i: fn(ex) if i == record else None)

    return apply


def _feature(ex: Any, key: str) -> Any:
    return ex.features.feature[key]


def _drop_one_float(key: str) -> Callable[[Any], None]:
    def fn(ex: Any) -> None:
        values = list(_feature(ex, key).float_list.value)
        del _feature(ex, key).float_list.value[:]
        _feature(ex, key).float_list.value.extend(values[:-1])

    return fn


def _as_int64(ex: Any) -> None:
    values = [int(v) for v in _feature(ex, "steps/action").float_list.value]
    _feature(ex, "steps/action").Clear()
    _feature(ex, "steps/action").int64_list.value.extend(values)


def _empty(ex: Any) -> None:
    for key in list(ex.features.feature):
        if key.startswith("steps/"):
            f = _feature(ex, key)
            kind = f.WhichOneof("kind")
            f.Clear()
            getattr(f, kind).SetInParent()


def _set_frame(frame: bytes) -> Callable[[Any], None]:
    def fn(ex: Any) -> None:
        _feature(ex, "steps/observation/image").bytes_list.value[2] = frame

    return fn


def _nan(key: str) -> Callable[[Any], None]:
    def fn(ex: Any) -> None:
        _feature(ex, key).float_list.value[3] = float("nan")

    return fn


BAD_CASES: dict[str, tuple[Callable[[Path], None], str, str | None]] = {
    "missing_key": (_edit(1, lambda ex: ex.features.feature.pop("steps/action")), "missing_key", "action"),
    "wrong_dtype": (_edit(1, _as_int64), "wrong_dtype", "action"),
    "wrong_shape": (_edit(1, _drop_one_float("steps/action")), "wrong_shape", "action"),
    "inconsistent_length": (_edit(1, _drop_one_float("steps/reward")), "inconsistent_length", None),
    "nan_action": (_edit(1, _nan("steps/action")), "nan_action", "action"),
    "inf_state": (_edit(1, _nan("steps/observation/state")), "non_finite", "observation/state"),
    "empty_episode": (_edit(1, _empty), "empty_episode", None),
    "undecodable_image": (_edit(1, _set_frame(factories.bad_jpeg(128, 128))), "undecodable_image", "observation/image"),
    "garbage_image": (_edit(1, _set_frame(b"not an image")), "undecodable_image", "observation/image"),
    "wrong_image_size": (_edit(1, _set_frame(factories.jpeg_of_size(64, 64))), "wrong_shape", "observation/image"),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_record_raises_or_is_skipped(damaged_cmu: Path, case: str) -> None:
    damage, reason, field = BAD_CASES[case]
    damage(damaged_cmu)
    src = _src(damaged_cmu, "cmu")
    shard0 = factories.shard_files(damaged_cmu)[0].name
    out = _read_all(src, max_episodes=10, errors="skip")
    assert _kinds(out) == SECOND_SKIPPED
    skip = out[1]
    assert isinstance(skip, Skip) and skip.reason == reason and skip.field == field and skip.index == 1
    assert skip.episode_id == f"{shard0} #1"
    with pytest.raises(EpisodeError) as err:
        _read_all(src, max_episodes=10)
    msg = str(err.value)
    assert "'cmu'" in msg and shard0 in msg and "#1" in msg and reason in msg
    if field:
        assert repr(field) in msg


def test_undecodable_image_passes_when_images_are_not_read(damaged_cmu: Path) -> None:
    BAD_CASES["undecodable_image"][0](damaged_cmu)
    out = _read_all(_src(damaged_cmu), errors="raise", images=False)
    assert all(isinstance(e, RawEpisode) for e in out)


@pytest.mark.parametrize("mode", ["flip", "truncate"])
def test_corrupt_tfrecord_loses_the_rest_of_that_file_only(damaged_cmu: Path, mode: str) -> None:
    factories.corrupt_tfrecord(factories.shard_files(damaged_cmu)[0], record=1, mode=mode)  # type: ignore[arg-type]
    src = _src(damaged_cmu, "cmu")
    out = _read_all(src, max_episodes=10, errors="skip")
    assert _kinds(out) == ["RawEpisode", "Skip", "Skip", "RawEpisode", "RawEpisode", "RawEpisode"]
    for s in out[1:3]:
        assert isinstance(s, Skip) and s.reason == "corrupt_record" and "2 episode(s) of this slice lost" in s.detail
    # Slices of the undamaged file never touch the damaged one.
    second = [p for p in src.plan(10) if p.file == factories.shard_files(damaged_cmu)[1].name]
    assert all(isinstance(e, RawEpisode) for p in second for e in src.read(p))
    with pytest.raises(EpisodeError, match=r"'cmu'.*tfrecord-00000-of-00002 #1: corrupt_record"):
        _read_all(src, max_episodes=10)


def test_nan_written_through_tfds_is_caught(tmp_path: Path) -> None:
    eps = synth.generate("libero_10_no_noops", 3, seed=0)
    action = eps[2].steps["action"].copy()
    action[4, 0] = np.inf
    eps[2] = factories.replace_step(eps[2], "action", action)
    src = _src(factories.write_rlds(tmp_path, "libero_10_no_noops", eps), "libero")
    out = _read_all(src, errors="skip")
    assert isinstance(out[2], Skip) and out[2].reason == "nan_action" and "first at step 4" in out[2].detail


def test_keys_leave_a_damaged_unused_field_unread(damaged_cmu: Path) -> None:
    """A field ``keys`` leaves out is not parsed: its damage skips nothing; a used field's still does."""
    _edit(1, _drop_one_float("steps/reward"))(damaged_cmu)
    src = _src(damaged_cmu, "cmu")
    out = _read_all(src, max_episodes=10, errors="skip", keys={"action", "observation/state"})
    assert all(isinstance(e, RawEpisode) for e in out) and len(out) == 6
    full = _read_all(src, max_episodes=10, errors="skip")
    assert [e.index for e in full if isinstance(e, Skip)] == [1]
    _edit(2, _nan("steps/action"))(damaged_cmu)
    out = _read_all(src, max_episodes=10, errors="skip", keys={"action"})
    assert [(e.index, e.reason) for e in out if isinstance(e, Skip)] == [(2, "nan_action")]


def test_slice_from_mid_file_reads_from_its_offset(damaged_cmu: Path) -> None:
    """A slice starting at record k is read from k's byte offset (earlier records are not read):
    the offsets match the file's framing, slices of one record each equal the whole read, and damage
    to an earlier record's payload costs only that record (its own slice reports it)."""
    from flower_data.sources.rlds import _offset_of

    first = factories.shard_files(damaged_cmu)[0]
    frames = factories._record_offsets(first.read_bytes())  # (payload start, length) per record
    assert [_offset_of(first, k) for k in range(len(frames))] == [start - 12 for start, _ in frames]
    assert _offset_of(first, len(frames) + 1) is None
    src = _src(damaged_cmu, "cmu")
    whole = _read_all(src, max_episodes=10)
    singles = _read_all(src, max_episodes=1)
    assert [e.episode_id for e in singles] == [e.episode_id for e in whole]
    for a, b in zip(singles, whole, strict=True):
        assert isinstance(a, RawEpisode) and isinstance(b, RawEpisode)
        np.testing.assert_array_equal(a.steps["action"], b.steps["action"])
    factories.corrupt_tfrecord(first, record=1, mode="flip")
    out = _read_all(src, max_episodes=1, errors="skip")
    assert _kinds(out) == SECOND_SKIPPED
    assert isinstance(out[1], Skip) and out[1].reason == "corrupt_record"


def test_slice_after_a_cut_in_the_file_is_lost_as_truncated(damaged_cmu: Path) -> None:
    first = factories.shard_files(damaged_cmu)[0]
    factories.corrupt_tfrecord(first, record=1, mode="truncate")
    out = _read_all(_src(damaged_cmu, "cmu"), max_episodes=1, errors="skip")
    assert _kinds(out) == ["RawEpisode", "Skip", "Skip", "RawEpisode", "RawEpisode", "RawEpisode"]
    assert all(isinstance(s, Skip) and s.reason == "corrupt_record" for s in out[1:3])
    assert isinstance(out[2], Skip) and "truncated" in out[2].detail

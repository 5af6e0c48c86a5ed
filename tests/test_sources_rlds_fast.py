"""The RLDS reader's fast parse (``flower_data.sources.rlds_fast``) against its TFDS path.

Every comparison reads the same files twice: once as the reader does by default (fast parse) and
once with ``_fast_off`` (every record through TFDS's ``deserialize_example``), and asks for the
same episodes or Skips bit for bit: keys in order, dtypes, shapes, values, bytes, metadata types.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flower_data.episode import EpisodeError, RawEpisode, Skip
from flower_data.sources import open_source
from flower_data.sources.rlds import RldsSource
from flower_data.synth.specs import RLDS_SPECS
from tests.helpers import factories

EPISODES, SEED = 4, 3


def _pair(path: Path, name: str = "ds") -> tuple[RldsSource, RldsSource]:
    """(default source, source forced onto the TFDS path)."""
    fast, ref = open_source(name, "rlds", str(path)), open_source(name, "rlds", str(path))
    assert isinstance(fast, RldsSource) and isinstance(ref, RldsSource)
    ref._fast_off = True
    return fast, ref


def _no_tfds(src: RldsSource) -> RldsSource:
    """``src`` with its TFDS parse made to fail: a record that reaches it did not go the fast way."""

    def refuse(*_: Any) -> Any:
        raise AssertionError("record went through the TFDS path")

    src._parse_tfds = refuse  # type: ignore[method-assign]
    return src


def _read(src: RldsSource, **kw: Any) -> list[RawEpisode | Skip]:
    return [e for part in src.plan(100) for e in src.read(part, **kw)]


def _same_value(a: Any, b: Any, where: str) -> None:
    assert type(a) is type(b), where
    if isinstance(a, np.ndarray):
        assert (a.dtype, a.shape, a.flags.writeable) == (b.dtype, b.shape, b.flags.writeable), where
        if a.dtype.kind in "biuf":
            assert a.tobytes() == b.tobytes(), where  # bit for bit (NaN payloads, signed zeros)
        else:
            assert a.tolist() == b.tolist(), where
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_value(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def _same(got: list[RawEpisode | Skip], want: list[RawEpisode | Skip]) -> None:
    assert [type(e) for e in got] == [type(e) for e in want]
    for a, b in zip(got, want, strict=True):
        if isinstance(a, Skip):
            assert a == b
            continue
        assert isinstance(b, RawEpisode)
        assert (a.dataset, a.index, a.episode_id) == (b.dataset, b.index, b.episode_id)
        assert list(a.steps) == list(b.steps) and list(a.metadata) == list(b.metadata)
        for key in b.steps:
            _same_value(a.steps[key], b.steps[key], f"{b.episode_id} {key}")
        for key in b.metadata:
            _same_value(a.metadata[key], b.metadata[key], f"{b.episode_id} metadata {key}")


# ---------------------------------------------------------------------------------------------
# the twins: the fast parse is used for every record and equals the TFDS parse


@pytest.fixture(scope="module")
def twins(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("rlds_fast")
    return {name: factories.write_rlds(out, name, EPISODES, seed=SEED) for name in RLDS_SPECS}


def _subset(name: str) -> frozenset[str]:
    """Some of a twin's step keys: an image, a text field, an action field and every third key."""
    steps = RLDS_SPECS[name].steps
    pick = {next(k for k, s in steps.items() if s.kind == kind) for kind in ("image", "text")}
    pick.add(next(k for k in sorted(steps) if k.startswith("action")))
    return frozenset(pick | set(sorted(steps)[::3]))


@pytest.mark.parametrize("subset", [False, True], ids=["all_keys", "some_keys"])
@pytest.mark.parametrize("images", [True, False], ids=["images", "no_images"])
@pytest.mark.parametrize("name", list(RLDS_SPECS))
def test_fast_parse_equals_tfds_parse(twins: dict[str, Path], name: str, images: bool, subset: bool) -> None:
    fast, ref = _pair(twins[name])
    keys = _subset(name) if subset else None
    got = _read(_no_tfds(fast), images=images, keys=keys)
    want = _read(ref, images=images, keys=keys)
    assert len(got) == EPISODES and all(isinstance(e, RawEpisode) for e in got)
    _same(got, want)
    assert fast._fast_declined == {(images, keys): ""}
    expected = {k for k, s in RLDS_SPECS[name].steps.items() if (images or s.kind != "image")}
    assert set(got[0].steps) == (expected if keys is None else expected & keys)


# ---------------------------------------------------------------------------------------------
# damaged records: the fast parse declines them and TFDS gives today's answer

N_EPISODES = factories.CMU_EPISODES  # of the cmu_twin fixture (tests/conftest.py): 3 per shard


def _rewrite_raw(path: Path, record: int, fn: Callable[[bytes], bytes]) -> None:
    """Replace record ``record`` of the dataset's first shard with ``fn(raw)`` (valid framing)."""
    import tensorflow as tf

    shard = factories.shard_files(path)[0]
    records = [r.numpy() for r in tf.data.TFRecordDataset(str(shard))]
    records[record] = fn(records[record])
    with tf.io.TFRecordWriter(str(shard)) as w:
        for raw in records:
            w.write(raw)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """A length-delimited protobuf field."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _example_with(key: str, feature: bytes) -> bytes:
    """A serialized Example holding one feature map entry ``key -> feature`` (raw Feature bytes).
    Appended to a record it is merged in: protobuf and TensorFlow both let the last entry win."""
    return _field(1, _field(1, _field(1, key.encode()) + _field(2, feature)))


def _floats(values: list[float]) -> bytes:
    return _field(2, _field(1, struct.pack(f"<{len(values)}f", *values)))  # Feature.float_list, packed


def _ints(values: list[int]) -> bytes:
    return _field(3, _field(1, b"".join(_varint(v & (2**64 - 1)) for v in values)))  # Feature.int64_list


def _action(raw: bytes) -> list[float]:
    from tensorflow.core.example import example_pb2

    return list(example_pb2.Example.FromString(raw).features.feature["steps/action"].float_list.value)


def _edit_example(fn: Callable[[Any], None]) -> Callable[[bytes], bytes]:
    def apply(raw: bytes) -> bytes:
        from tensorflow.core.example import example_pb2

        ex = example_pb2.Example.FromString(raw)
        fn(ex)
        return ex.SerializeToString(deterministic=True)

    return apply


def _set_feature(key: str, make: Callable[[Any, list[Any]], None]) -> Callable[[bytes], bytes]:
    def fn(ex: Any) -> None:
        f = ex.features.feature[key]
        values = list(getattr(f, f.WhichOneof("kind")).value) if f.WhichOneof("kind") else []
        f.Clear()
        make(f, values)

    return _edit_example(fn)


RAW_CASES: dict[str, Callable[[bytes], bytes]] = {
    # TFDS accepts these; the fast parse must decline them (protobuf reads them differently or
    # they are not in canonical encoding) and the episode must come out as TFDS reads it.
    "later_duplicate_key_wins": lambda raw: raw + _example_with("steps/action", _floats([x + 1 for x in _action(raw)])),
    "feature_with_two_kinds": lambda raw: (
        raw + _example_with("steps/action", _floats(_action(raw)) + _ints([1] * len(_action(raw))))
    ),
    "feature_with_two_float_lists": lambda raw: (
        raw + _example_with("steps/action", _floats(_action(raw)) + _floats([0.5] * 9))
    ),
    "unknown_field": lambda raw: raw + _varint(2 << 3) + _varint(7),
    "unpacked_floats": lambda raw: (
        raw
        + _example_with(
            "steps/action", _field(2, b"".join(_varint(1 << 3 | 5) + struct.pack("<f", x) for x in _action(raw)))
        )
    ),
    # TFDS rejects (or flags) these.
    "not_a_protobuf": lambda raw: b"\xff\xff\xff\xff",
    "empty_record": lambda raw: b"",
    "feature_without_kind": _set_feature("steps/action", lambda f, v: None),
    "present_but_no_values": _set_feature("steps/action", lambda f, v: f.float_list.SetInParent()),
    "bytes_for_floats": _set_feature("steps/action", lambda f, v: f.bytes_list.value.extend([b"x"] * len(v))),
    "floats_for_bool": _set_feature("steps/is_first", lambda f, v: f.float_list.value.extend(map(float, v))),
    "floats_for_text": _set_feature("steps/language_instruction", lambda f, v: f.float_list.value.extend([1.0])),
    "one_step_short": _set_feature("steps/is_last", lambda f, v: f.int64_list.value.extend(v[:-1])),
    "missing_text": _edit_example(lambda ex: ex.features.feature.pop("steps/language_instruction")),
    "missing_image": _edit_example(lambda ex: ex.features.feature.pop("steps/observation/image")),
    "missing_metadata": _edit_example(lambda ex: ex.features.feature.pop("episode_metadata/file_path")),
    "two_metadata_values": _set_feature("episode_metadata/file_path", lambda f, v: f.bytes_list.value.extend(v * 2)),
    "metadata_as_int": _set_feature("episode_metadata/file_path", lambda f, v: f.int64_list.value.append(3)),
    # Both accept these and the fast parse takes them: bool is ``!= 0``, text decodes with "replace".
    "bool_beyond_0_1": _set_feature("steps/is_first", lambda f, v: f.int64_list.value.extend([2, -1, *v[2:]])),
    "invalid_utf8_text": _set_feature(
        "steps/language_instruction", lambda f, v: f.bytes_list.value.extend([b"\xff\xfeok", *v[1:]])
    ),
}


def _outcome(src: RldsSource, errors: str, **kw: Any) -> list[RawEpisode | Skip] | str:
    try:
        return _read(src, errors=errors, **kw)
    except EpisodeError as e:
        return f"EpisodeError: {e}"


def _same_outcome(got: list[RawEpisode | Skip] | str, want: list[RawEpisode | Skip] | str) -> None:
    if isinstance(want, str):
        assert got == want
    else:
        assert isinstance(got, list)
        _same(got, want)


#: What TFDS makes of each case at record 1 (None = a RawEpisode), and whether the fast parse
#: takes the record itself (the rest it declines, for TFDS to parse).
EXPECTED: dict[str, tuple[str | None, bool]] = {
    **dict.fromkeys(
        ["later_duplicate_key_wins", "feature_with_two_kinds", "feature_with_two_float_lists", "unknown_field"],
        (None, False),
    ),
    "unpacked_floats": (None, False),
    "not_a_protobuf": ("corrupt_record", False),
    "empty_record": ("missing_key", False),
    "feature_without_kind": ("missing_key", False),
    "present_but_no_values": ("missing_key", False),
    "bytes_for_floats": ("wrong_dtype", False),
    "floats_for_bool": ("wrong_dtype", False),
    "floats_for_text": ("wrong_dtype", False),
    "one_step_short": ("inconsistent_length", False),
    "missing_text": ("missing_key", False),
    "missing_image": ("missing_key", False),
    "missing_metadata": ("missing_key", False),
    "two_metadata_values": ("corrupt_record", False),
    "metadata_as_int": ("wrong_dtype", False),
    "bool_beyond_0_1": (None, True),
    "invalid_utf8_text": (None, True),
}


def _record(path: Path, i: int) -> bytes:
    import tensorflow as tf

    return bytes([r.numpy() for r in tf.data.TFRecordDataset(str(factories.shard_files(path)[0]))][i])


@pytest.mark.parametrize("case", list(RAW_CASES))
def test_damaged_record_reads_as_through_tfds(damaged_cmu: Path, case: str) -> None:
    _rewrite_raw(damaged_cmu, 1, RAW_CASES[case])
    fast, ref = _pair(damaged_cmu, "cmu")
    reason, fast_takes = EXPECTED[case]
    parser = fast._fast_parser(True, None)
    assert parser is not None and (parser.parse(_record(damaged_cmu, 1)) is not None) == fast_takes
    for kw in ({}, {"images": False}, {"keys": {"action", "language_instruction"}}):
        skipped = _outcome(fast, "skip", **kw)
        _same_outcome(skipped, _outcome(ref, "skip", **kw))
        assert isinstance(skipped, list) and len(skipped) == N_EPISODES
        assert all(isinstance(e, RawEpisode) for i, e in enumerate(skipped) if i != 1)
        _same_outcome(_outcome(fast, "raise", **kw), _outcome(ref, "raise", **kw))
    whole = _outcome(fast, "skip")
    assert isinstance(whole, list)
    assert (whole[1].reason if isinstance(whole[1], Skip) else None) == reason


def test_signalling_nan_keeps_its_bits(damaged_cmu: Path) -> None:
    """Floats are taken from the packed bytes, as TensorFlow's parse does: a signalling NaN (which
    a round trip through Python floats would quieten) arrives bit for bit."""

    def plant(raw: bytes) -> bytes:
        from tensorflow.core.example import example_pb2

        n = len(example_pb2.Example.FromString(raw).features.feature["steps/reward"].float_list.value)
        packed = struct.pack("<I", 0x7FA00001) + struct.pack(f"<{n - 1}f", *([0.25] * (n - 1)))
        ex = example_pb2.Example.FromString(raw + _example_with("steps/reward", _field(2, _field(1, packed))))
        return ex.SerializeToString(deterministic=True)  # canonical again: the fast parse takes it

    _rewrite_raw(damaged_cmu, 1, plant)
    raw = _record(damaged_cmu, 1)
    fast, ref = _pair(damaged_cmu)
    parser = fast._fast_parser(False, None)
    assert parser is not None
    parsed = parser.parse(raw)
    assert parsed is not None
    want, _ = ref._parse_tfds(raw, "x", False, None)
    assert parsed[0]["reward"].tobytes() == want["reward"].tobytes()
    assert parsed[0]["reward"][:1].view(np.uint32)[0] == 0x7FA00001
    out = _read(fast, errors="skip")
    assert isinstance(out[1], Skip) and out[1].reason == "non_finite" and out[1].field == "reward"


# ---------------------------------------------------------------------------------------------
# datasets with other features: the dtypes the fast parse casts, and the features it leaves to TFDS


def _store(out: Path, name: str, steps: dict[str, Any], episode: dict[str, Any], examples: list[Any]) -> Path:
    """A TFDS dataset as TFDS itself writes it (records in TFDS's own encoding, not re-serialised)."""
    import tensorflow_datasets as tfds

    f = tfds.features
    with contextlib.redirect_stdout(io.StringIO()):
        tfds.dataset_builders.store_as_tfds_dataset(
            name=name,
            version="1.0.0",
            features=f.FeaturesDict({"steps": f.Dataset(steps), **episode}),
            split_datasets={"train": [(str(i), ex) for i, ex in enumerate(examples)]},
            data_dir=str(out),
            disable_shuffling=True,
        )
    return out / name / "1.0.0"


def _odd_features() -> tuple[dict[str, Any], dict[str, Any]]:
    import tensorflow_datasets as tfds

    f = tfds.features
    steps = {
        "action": f.Tensor(shape=(2, 3), dtype=np.float32),
        "f64": f.Tensor(shape=(2,), dtype=np.float64),
        "i8": f.Tensor(shape=(2,), dtype=np.int8),
        "u16": f.Scalar(dtype=np.uint16),
        "u32": f.Tensor(shape=(3,), dtype=np.uint32),
        "i32": f.Tensor(shape=(2, 2), dtype=np.int32),
        "i64": f.Scalar(dtype=np.int64),
        "flag": f.Scalar(dtype=np.bool_),
        "words": f.Text(),
        "names": f.Tensor(shape=(2,), dtype=np.str_),
        "obs": {"image": f.Image(shape=(8, 8, 3), encoding_format="png")},
    }
    episode = {
        "meta": {
            "f32": f.Scalar(dtype=np.float32),
            "f64": f.Tensor(shape=(2,), dtype=np.float64),
            "i64": f.Tensor(shape=(2,), dtype=np.int64),
            "u8": f.Scalar(dtype=np.uint8),
            "b": f.Scalar(dtype=np.bool_),
            "s": f.Tensor(shape=(2,), dtype=np.str_),
            "t": f.Text(),
        }
    }
    return steps, episode


def _odd_examples(n: int) -> list[Any]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        t = 3 + i
        steps = {
            "action": rng.normal(size=(t, 2, 3)).astype(np.float32),
            "f64": rng.normal(size=(t, 2)).astype(np.float32).astype(np.float64),
            "i8": rng.integers(-128, 128, (t, 2)).astype(np.int8),
            "u16": rng.integers(0, 2**16, t).astype(np.uint16),
            "u32": rng.integers(0, 2**32, (t, 3)).astype(np.uint32),
            "i32": rng.integers(-(2**31), 2**31, (t, 2, 2)).astype(np.int32),
            "i64": rng.integers(-(2**62), 2**62, t),
            "flag": rng.integers(0, 2, t).astype(bool),
            "words": [f"step {j} of {i}: café" for j in range(t)],
            "names": [[f"a{j}", f"b{j}"] for j in range(t)],
            "obs": {"image": rng.integers(0, 256, (t, 8, 8, 3), dtype=np.uint8)},
        }
        meta = {
            "f32": np.float32(i + 0.1),
            "f64": np.array([i, -0.5]),
            "i64": np.array([i, -(2**40)]),
            "u8": np.uint8(200 + i),
            "b": bool(i % 2),
            "s": ["x", f"ep {i}"],
            "t": f"episode {i}",
        }
        out.append({"steps": steps, "meta": meta})
    return out


@pytest.fixture(scope="module")
def odd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    steps, episode = _odd_features()
    return _store(tmp_path_factory.mktemp("odd"), "odd_dtypes", steps, episode, _odd_examples(3))


def test_other_dtypes_and_shapes_equal_tfds(odd: Path) -> None:
    """int8..uint32, int32 matrices, bool, float64, strings, metadata of every kind; ``names`` (a
    string tensor per step, flattened to text) read on its own."""
    fast, ref = _pair(odd)
    everything = set(fast.step_keys())
    for images in (True, False):
        for keys in (everything - {"names"}, {"names"}, {"i8", "obs/image"}):
            got = _read(_no_tfds(_pair(odd)[0]), images=images, keys=keys)
            want = _read(ref, images=images, keys=keys)
            assert all(isinstance(e, RawEpisode) for e in got)
            _same(got, want)
    got, want = _read(fast, errors="skip"), _read(ref, errors="skip")
    _same(got, want)  # all keys: ``names`` has 2 values per step, an inconsistent_length Skip either way
    assert {e.reason for e in got if isinstance(e, Skip)} == {"inconsistent_length"}
    ep = _read(fast, keys=everything - {"names"})[1]
    assert isinstance(ep, RawEpisode)
    assert ep.metadata["meta/u8"] == 201 and ep.metadata["meta/b"] is True and ep.metadata["meta/s"] == ["x", "ep 1"]
    assert ep.steps["i32"].dtype == np.int32 and ep.steps["i32"].shape == (4, 2, 2)


def _cast_values(raw: bytes) -> bytes:
    """Values beyond the fields' dtypes (TFDS casts int64 after the parse, C-style)."""
    from tensorflow.core.example import example_pb2

    ex = example_pb2.Example.FromString(raw)
    feats = ex.features.feature
    for key, big in (("steps/i8", 200), ("steps/u16", -1), ("steps/u32", 2**40 + 7), ("steps/i32", 2**31 + 5)):
        feats[key].int64_list.value[0] = big
    feats["steps/flag"].int64_list.value[0] = -3
    feats["meta/u8"].int64_list.value[0] = 300
    feats["meta/b"].int64_list.value[0] = 2
    return ex.SerializeToString(deterministic=True)


def test_out_of_range_integers_cast_as_tfds_casts(odd: Path, tmp_path: Path) -> None:
    path = tmp_path / "odd_dtypes" / "1.0.0"
    shutil.copytree(odd, path)
    _rewrite_raw(path, 0, _cast_values)
    fast, ref = _pair(path)
    keys = set(fast.step_keys()) - {"names"}
    got, want = _read(_no_tfds(fast), keys=keys), _read(ref, keys=keys)
    _same(got, want)
    ep = got[0]
    assert isinstance(ep, RawEpisode)
    assert (ep.steps["i8"][0, 0], ep.steps["u16"][0], ep.steps["flag"][0]) == (200 - 256, 2**16 - 1, True)
    assert (ep.metadata["meta/u8"], ep.metadata["meta/b"]) == (300 - 256, True)


def _unsupported(name: str) -> tuple[dict[str, Any], dict[str, Any], Callable[[int, int], Any], str]:
    """(steps, episode features, value of the odd feature for (episode, T), the key named)."""
    import tensorflow_datasets as tfds

    f = tfds.features
    cases: dict[str, tuple[dict[str, Any], dict[str, Any], Callable[[int, int], Any], str]] = {
        "zlib": (
            {"odd": f.Tensor(shape=(4,), dtype=np.float32, encoding="zlib")},
            {},
            lambda i, t: np.full((t, 4), i, np.float32),
            "steps/odd",
        ),
        "dynamic_shape_bytes": (
            {"odd": f.Tensor(shape=(None, 2), dtype=np.float32, encoding="bytes")},
            {},
            lambda i, t: np.zeros((t, i + 1, 2), np.float32),
            "steps/odd",
        ),
        "dynamic_shape_metadata": ({}, {"odd": f.Tensor(shape=(None,), dtype=np.int64)}, lambda i, t: [7] * i, "odd"),
        "nested_sequence": (
            {"odd": f.Sequence(f.Tensor(shape=(2,), dtype=np.float32))},
            {},
            lambda i, t: [np.zeros((j % 3, 2), np.float32) for j in range(t)],
            "steps/odd",
        ),
        "float16": (
            {"odd": f.Tensor(shape=(2,), dtype=np.float16)},
            {},
            lambda i, t: np.ones((t, 2), np.float16),
            "steps/odd",
        ),
        "class_label_metadata": ({}, {"odd": f.ClassLabel(num_classes=3)}, lambda i, t: i % 3, "odd"),
    }
    return cases[name]


def _anything(src: RldsSource) -> list[RawEpisode | Skip] | str:
    try:
        return _read(src, errors="skip")
    except Exception as e:  # the same failure from both paths is what is asked
        return f"{type(e).__name__}: {e}"


@pytest.mark.parametrize(
    "case",
    ["zlib", "dynamic_shape_bytes", "dynamic_shape_metadata", "nested_sequence", "float16", "class_label_metadata"],
)
def test_unsupported_feature_uses_tfds(tmp_path: Path, case: str) -> None:
    import tensorflow_datasets as tfds

    steps, episode, value, named = _unsupported(case)
    steps = {"action": tfds.features.Tensor(shape=(3,), dtype=np.float32), **steps}
    examples = []
    for i in range(3):
        t = 4 + i
        ex: dict[str, Any] = {"steps": {"action": np.full((t, 3), 0.5 + i, np.float32)}}
        if episode:
            ex["odd"] = value(i, t)
        else:
            ex["steps"]["odd"] = value(i, t)
        examples.append(ex)
    path = _store(tmp_path, f"unsupported_{case}", steps, episode, examples)
    fast, ref = _pair(path)
    got, want = _anything(fast), _anything(ref)
    if isinstance(want, str):  # a nested sequence: step_keys() does not know it, a KeyError either way
        assert got == want and case == "nested_sequence"
    else:
        assert isinstance(got, list)
        _same(got, want)
    assert fast._fast_parser(True, None) is None and named in fast._fast_declined[True, None]
    # A reader whose keys leave the odd step field out parses the fast way.
    fast_keys = _read(_no_tfds(_pair(path)[0]), keys={"action"}) if not episode else None
    if fast_keys is not None:
        _same(fast_keys, _read(ref, keys={"action"}))
        assert all(isinstance(e, RawEpisode) for e in fast_keys)

from __future__ import annotations

import hashlib
import io
import json
import tarfile

import numpy as np
import pytest
import webdataset as wds
from PIL import Image

from flower_data.shards import (
    ShardFormatError,
    ShardInfo,
    ShardSample,
    decode_sample,
    encode_sample,
    read_shard,
    sample_key,
    shard_name,
    verify_shard,
    write_shard,
)


def _jpeg(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def _sample(episode: int, step: int, *, proprio: bool = True, horizon: int = 4, dim: int = 7) -> ShardSample:
    rng = np.random.default_rng(episode * 1000 + step)
    valid = np.arange(horizon) < horizon - step
    return ShardSample(
        key=sample_key(episode, step),
        images={"primary": _jpeg(step), "wrist": _jpeg(step + 100)},
        actions=rng.uniform(-1, 1, (horizon, dim)).astype(np.float32),
        actions_valid=valid,
        proprio=rng.uniform(-1, 1, 5).astype(np.float32) if proprio else None,
        meta={
            "dataset": "bridge_dataset",
            "robot_type": "WidowX",
            "action_space": "eef_delta",
            "language": "put the spoon in the pot ☕",
            "episode": episode,
            "step": step,
            "episode_length": 3,
            "control_hz": 5.0,
        },
    )


def _same(a: ShardSample, b: ShardSample) -> None:
    assert a.key == b.key
    assert dict(a.images) == dict(b.images)
    assert a.actions.dtype == b.actions.dtype == np.float32
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.actions_valid.dtype == np.bool_
    np.testing.assert_array_equal(a.actions_valid, b.actions_valid)
    if a.proprio is None:
        assert b.proprio is None
    else:
        assert b.proprio is not None
        np.testing.assert_array_equal(a.proprio, b.proprio)
    assert dict(a.meta) == dict(b.meta)


def test_encode_members_and_values() -> None:
    s = _sample(12, 1)
    d = encode_sample(s)
    assert set(d) == {
        "__key__",
        "primary.jpg",
        "wrist.jpg",
        "actions.npy",
        "actions_valid.npy",
        "proprio.npy",
        "meta.json",
    }
    assert d["__key__"] == "000000012_00001"
    a = np.load(io.BytesIO(d["actions.npy"]), allow_pickle=False)  # type: ignore[arg-type]
    np.testing.assert_array_equal(a, s.actions)
    assert json.loads(d["meta.json"])["language"] == "put the spoon in the pot ☕"  # type: ignore[arg-type]
    assert "proprio.npy" not in encode_sample(_sample(1, 0, proprio=False))
    _same(decode_sample(d), s)


def test_write_read_round_trip_and_deterministic(tmp_path) -> None:
    samples = [_sample(e, t, proprio=e != 2) for e in (3, 1, 2) for t in range(3)]
    info = write_shard(tmp_path / "a" / "x-train-000000.tar", samples, name="x/x-train-000000.tar")
    data = (tmp_path / "a" / "x-train-000000.tar").read_bytes()
    assert info == ShardInfo(
        name="x/x-train-000000.tar", samples=9, bytes=len(data), sha256=hashlib.sha256(data).hexdigest()
    )
    back = list(read_shard(tmp_path / "a" / "x-train-000000.tar"))
    assert len(back) == len(samples)
    for a, b in zip(samples, back, strict=True):
        _same(a, b)
    # same samples, another time and place: same bytes
    info2 = write_shard(tmp_path / "b.tar", [_sample(e, t, proprio=e != 2) for e in (3, 1, 2) for t in range(3)])
    assert (tmp_path / "b.tar").read_bytes() == data and info2.sha256 == info.sha256
    # fixed tar metadata
    with tarfile.open(tmp_path / "b.tar") as tf:
        for m in tf.getmembers():
            assert (m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) == (0, 0, 0, "flower", "flower", 0o444)
    # no temp files left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b.tar"]
    assert verify_shard(tmp_path / "b.tar", info)
    assert not verify_shard(tmp_path / "missing.tar", info)


def test_webdataset_reads_our_shards(tmp_path) -> None:
    samples = [_sample(5, t) for t in range(3)]
    write_shard(tmp_path / "s.tar", samples)
    got = [decode_sample(d) for d in wds.WebDataset(str(tmp_path / "s.tar"), shardshuffle=False)]
    for a, b in zip(samples, got, strict=True):
        _same(a, b)


def test_verify_detects_corruption(tmp_path) -> None:
    info = write_shard(tmp_path / "s.tar", [_sample(1, 0)])
    raw = bytearray((tmp_path / "s.tar").read_bytes())
    raw[600] ^= 1
    (tmp_path / "s.tar").write_bytes(bytes(raw))
    assert not verify_shard(tmp_path / "s.tar", info)
    (tmp_path / "s.tar").write_bytes(bytes(raw[:-1]))
    assert not verify_shard(tmp_path / "s.tar", info)


def test_failed_write_leaves_nothing(tmp_path) -> None:
    def gen():
        yield _sample(1, 0)
        raise RuntimeError("worker died")

    with pytest.raises(RuntimeError):
        write_shard(tmp_path / "s.tar", gen())
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="twice"):
        write_shard(tmp_path / "s.tar", [_sample(1, 0), _sample(1, 0)])
    with pytest.raises(ValueError, match="no samples"):
        write_shard(tmp_path / "s.tar", [])
    assert list(tmp_path.iterdir()) == []


def test_decode_errors_name_key_and_member() -> None:
    d = encode_sample(_sample(4, 2))
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    cases = {
        "actions.npy": pickled.getvalue(),  # an object array must never be unpickled
        "actions_valid.npy": b"garbage",
        "meta.json": b"{not json",
        "primary.jpg": b"\x89PNG....",
    }
    for member, payload in cases.items():
        bad = dict(d)
        bad[member] = payload
        with pytest.raises(ShardFormatError) as ei:
            decode_sample(bad)
        assert ei.value.key == "000000004_00002" and ei.value.member == member
        assert "000000004_00002" in str(ei.value) and member in str(ei.value)
    missing = dict(d)
    del missing["actions.npy"]
    with pytest.raises(ShardFormatError, match=r"actions\.npy"):
        decode_sample(missing)
    wrong_dtype = dict(d)
    buf = io.BytesIO()
    np.save(buf, np.zeros((4, 7), np.float64))
    wrong_dtype["actions.npy"] = buf.getvalue()
    with pytest.raises(ShardFormatError, match="float32"):
        decode_sample(wrong_dtype)
    extra = dict(d)
    extra["weird.bin"] = b"x"
    with pytest.raises(ShardFormatError, match=r"weird\.bin"):
        decode_sample(extra)


def test_read_shard_names_the_shard(tmp_path) -> None:
    p = tmp_path / "bad.tar"
    with tarfile.open(p, "w") as tf:
        for name, data in (("000000001_00000.actions.npy", b"nope"), ("000000001_00000.meta.json", b"{}")):
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    with pytest.raises(ShardFormatError) as ei:
        list(read_shard(p))
    assert str(p) in str(ei.value) and "actions.npy" in str(ei.value)


def test_sample_validation_and_names() -> None:
    good = _sample(1, 0)
    with pytest.raises(ValueError, match="key"):
        ShardSample(
            key="1.0", images={}, actions=good.actions, actions_valid=good.actions_valid, proprio=None, meta=good.meta
        )
    with pytest.raises(ValueError, match="float32"):
        ShardSample(
            key=good.key,
            images={},
            actions=good.actions.astype(np.float64),
            actions_valid=good.actions_valid,
            proprio=None,
            meta=good.meta,
        )
    with pytest.raises(ValueError, match="meta lacks"):
        ShardSample(
            key=good.key, images={}, actions=good.actions, actions_valid=good.actions_valid, proprio=None, meta={}
        )
    assert shard_name("bridge_dataset", "train", 3) == "bridge_dataset/bridge_dataset-train-000003.tar"
    with pytest.raises(ValueError):
        shard_name("a/b", "train", 0)
    assert sample_key(7, 12) == "000000007_00012"


def test_tar_carries_no_per_member_pax_headers(tmp_path) -> None:
    """Every member is one 512-byte header plus its padded data: no PAX extension records, which
    a float mtime would add to each member (doubling small shards)."""
    samples = [_sample(e, s) for e in range(2) for s in range(3)]
    info = write_shard(tmp_path / "s.tar", samples)
    with tarfile.open(tmp_path / "s.tar") as tar:
        members = tar.getmembers()
    assert members and all(m.pax_headers == {} and m.type == tarfile.REGTYPE for m in members)
    assert all(m.mtime == 0 and m.uid == 0 and m.uname == "flower" for m in members)
    payload = sum(512 + -(-m.size // 512) * 512 for m in members)
    # tarfile closes with two zero blocks and pads the archive to a 10240-byte record.
    assert payload + 1024 <= info.bytes <= -(-(payload + 1024) // 10240) * 10240


def test_bytes_equal_webdataset_tarwriter(tmp_path) -> None:
    """write_shard drives tarfile directly; its bytes are exactly what webdataset's TarWriter writes
    with the same fixed metadata (so switching writers changed no shard and no sha256)."""
    samples = [_sample(e, t, proprio=e != 2) for e in (7, 2, 900) for t in range(3)]
    info = write_shard(tmp_path / "ours.tar", samples)
    with (
        open(tmp_path / "wds.tar", "wb") as f,
        wds.TarWriter(f, user="flower", group="flower", mode=0o444, mtime=0, encoder=False) as w,
    ):
        for s in samples:
            w.write(encode_sample(s))
    ref = (tmp_path / "wds.tar").read_bytes()
    assert (tmp_path / "ours.tar").read_bytes() == ref
    assert info.bytes == len(ref) and info.sha256 == hashlib.sha256(ref).hexdigest()


def test_loader_reader_reads_our_shards(tmp_path) -> None:
    from flower_data.shards import iter_tar

    samples = [_sample(3, t, proprio=t != 1) for t in range(4)]
    write_shard(tmp_path / "s.tar", samples)
    with open(tmp_path / "s.tar", "rb") as f:
        got = [decode_sample(d) for d in iter_tar(f)]
    assert len(got) == len(samples)
    for a, b in zip(samples, got, strict=True):
        _same(a, b)


def test_spliced_headers_equal_tarfiles() -> None:
    """write_shard's header splicing gives tarfile's bytes for every name length and size, and falls
    back to tarfile itself where a header needs more than USTAR (long or non-ASCII names, huge sizes)."""
    from flower_data.shards.writer import _Headers

    with tarfile.open(fileobj=io.BytesIO(), mode="w") as tar:
        headers = _Headers(tar)
        ti = tarfile.TarInfo()
        ti.mtime, ti.mode, ti.uname, ti.gname = 0, 0o444, "flower", "flower"
        names = ["a", "000000001_00002.primary.jpg", "x" * 99, "y" * 100, "z" * 101, "0_0.vue_é.jpg", "k" * 150]
        sizes = [0, 1, 511, 512, 513, 15_599, 8**11 - 1, 8**11, 10**12]
        for name in names:
            for size in sizes:
                ti.name, ti.size = name, size
                assert headers.header(name, size) == ti.tobuf(tar.format, tar.encoding, tar.errors), (name, size)


def test_npy_members_equal_np_save() -> None:
    from flower_data.shards.format import _npy_bytes

    rng = np.random.default_rng(3)
    arrays = [
        rng.uniform(-1, 1, (20, 7)).astype(np.float32),
        rng.uniform(-1, 1, (20, 7)).astype(np.float32),  # cached header
        np.arange(20) % 3 == 0,
        rng.uniform(-1, 1, 8).astype(np.float32)[::2],  # not contiguous
        np.zeros((0, 3), np.float32),
    ]
    for a in arrays:
        buf = io.BytesIO()
        np.save(buf, a, allow_pickle=False)
        assert _npy_bytes(a) == buf.getvalue()
    with pytest.raises(ValueError, match="pickle"):
        _npy_bytes(np.array([{"a": 1}], dtype=object))


def test_read_shard_names_shard_and_sample_on_tar_damage(tmp_path) -> None:
    """read_shard parses with the loader's tar reader; damage the loader counts as truncated_tar is
    a ShardTarError here, naming the shard and the sample in hand."""
    from flower_data.shards import ShardTarError

    samples = [_sample(3, t) for t in range(3)]
    write_shard(tmp_path / "s.tar", samples)
    data = (tmp_path / "s.tar").read_bytes()
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[: len(data) // 2])
    got: list[ShardSample] = []
    with pytest.raises(ShardTarError) as ei:
        got.extend(read_shard(cut))
    assert isinstance(ei.value, ShardFormatError) and isinstance(ei.value, tarfile.ReadError)
    assert ei.value.shard == str(cut) and str(cut) in str(ei.value) and ei.value.key is not None
    assert [s.key for s in got] == [s.key for s in samples[: len(got)]] and len(got) < 3
    bad_sum = bytearray(data)
    bad_sum[148] = ord("z")  # the first header's checksum field, not an octal number
    (tmp_path / "sum.tar").write_bytes(bytes(bad_sum))
    with pytest.raises(ShardTarError, match="checksum"):
        list(read_shard(tmp_path / "sum.tar"))


def test_read_shard_refuses_repeated_and_scattered_members_the_loader_steps_over(tmp_path) -> None:
    from flower_data.shards import iter_tar

    a, b = encode_sample(_sample(1, 0)), encode_sample(_sample(1, 1))

    def members(d: dict) -> list[tuple[str, bytes]]:
        return [(f"{d['__key__']}.{m}", v) for m, v in sorted(d.items()) if m != "__key__"]

    def tar(name: str, entries: list[tuple[str, bytes]]):
        with tarfile.open(tmp_path / name, "w") as tf:
            for member, data in entries:
                ti = tarfile.TarInfo(member)
                ti.size = len(data)
                tf.addfile(ti, io.BytesIO(data))
        return tmp_path / name

    twice = tar("twice.tar", [*members(a), members(a)[-1]])
    with pytest.raises(ShardFormatError, match="twice") as ei:
        list(read_shard(twice))
    assert ei.value.shard == str(twice) and ei.value.key == a["__key__"] and ei.value.member == "wrist.jpg"
    scattered = tar("scattered.tar", [*members(a), *members(b), members(a)[-1]])
    got: list[ShardSample] = []
    with pytest.raises(ShardFormatError, match="not contiguous"):
        got.extend(read_shard(scattered))
    assert [s.key for s in got] == [a["__key__"], b["__key__"]]
    with open(scattered, "rb") as f:  # the loader's reading: three groups, the decoder judges each
        assert [r["__key__"].decode() for r in iter_tar(f)] == [a["__key__"], b["__key__"], a["__key__"]]


def test_core_modules_import_without_torch() -> None:
    """The core install (no ``train`` extra) reads manifests, builds soups and reads shards: none of
    these modules imports torch. (The streaming loader does; it needs the ``train`` extra.)"""
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    code = textwrap.dedent(
        """
        import importlib, pkgutil, sys

        class NoTorch:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "torch":
                    raise ImportError(f"{name} is blocked in this test")

        sys.meta_path.insert(0, NoTorch())
        import flower_data.build, flower_data.manifest, flower_data.shards, flower_data.soup
        for m in pkgutil.walk_packages(flower_data.build.__path__, "flower_data.build."):
            importlib.import_module(m.name)
        assert not [k for k in sys.modules if k.split(".")[0] == "torch"]
        """
    )
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)

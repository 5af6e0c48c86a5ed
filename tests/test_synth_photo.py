"""Photo-like twin images (``flower_data.synth --images photo``): camera-like JPEG sizes, same
non-image values as the default twin, deterministic, and the default twin's gradients untouched."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr
from PIL import Image

from flower_data import synth
from flower_data.synth import photo, values


def _jpeg_size(img: np.ndarray) -> int:
    """Bytes as TFDS and the build store a frame: baseline JPEG, quality 95, 4:2:0 chroma."""
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95, subsampling=2)
    return len(buf.getvalue())


def _images(ep: synth.TwinEpisode) -> list[str]:
    return [k for k, v in ep.steps.items() if v.dtype == np.uint8 and v.ndim == 4]


def test_photo_twin_keeps_the_values_and_changes_only_the_images() -> None:
    plain = synth.generate("libero_10_no_noops", 3, seed=1)
    shot = synth.generate("libero_10_no_noops", 3, seed=1, images="photo")
    again = synth.generate("libero_10_no_noops", 3, seed=1, images="photo")
    for a, b, c in zip(plain, shot, again, strict=True):
        assert a.key == b.key and a.metadata == b.metadata
        for k in a.steps:
            np.testing.assert_array_equal(b.steps[k], c.steps[k])  # deterministic
            if k in _images(a):
                assert b.steps[k].shape == a.steps[k].shape and not np.array_equal(a.steps[k], b.steps[k])
            else:
                np.testing.assert_array_equal(a.steps[k], b.steps[k])
    other_seed = synth.generate("libero_10_no_noops", 1, seed=2, images="photo")[0]
    assert not np.array_equal(other_seed.steps["observation/image"][0], shot[0].steps["observation/image"][0])


def test_default_images_are_still_the_gradients() -> None:
    synth.generate("dobbe", 1, seed=0, images="photo")  # the style does not stick
    ep = synth.generate("dobbe", 2, seed=0)[1]
    want = values.frames(ep.length, 256, 256, episode=1, view=3, task=1)  # episode 1 performs task 1
    np.testing.assert_array_equal(ep.steps["observation/wrist_image"], want)
    assert photo.active_seed() is None
    with pytest.raises(ValueError, match="image style"):
        synth.generate("dobbe", 1, images="sketch")


def test_photo_frames_compress_like_camera_frames() -> None:
    """About 20 KB per 256x256 frame at the build's JPEG settings (real OXE frames: ~20 KB), where the
    gradients take a few KB; frames change with the step (the gripper moves), views differ."""
    sizes, grads = [], []
    for view in (0, 3):
        for ep in range(3):
            f = photo.frames(6, 256, 256, episode=ep, view=view, seed=(0, 5))
            sizes += [_jpeg_size(x) for x in f]
            assert all(not np.array_equal(f[t], f[t + 1]) for t in range(5))
            grads.append(_jpeg_size(values.frames(1, 256, 256, episode=ep, view=view)[0]))
    assert 16_000 < np.mean(sizes) < 25_000 and min(sizes) > 12_000, sizes
    assert max(grads) < 10_000
    a = photo.frames(1, 256, 256, episode=0, view=0, seed=(0, 5))
    assert not np.array_equal(a, photo.frames(1, 256, 256, episode=0, view=3, seed=(0, 5)))
    for h, w in ((128, 128), (180, 320), (7, 5)):
        assert photo.frames(2, h, w, episode=1, view=0).shape == (2, h, w, 3)


def test_cli_writes_a_photo_twin(tmp_path: Path) -> None:
    assert (
        synth.main(
            ["--out", str(tmp_path), "--episodes", "2", "--only", "real_kitchen_lang", "--images", "photo"],
            echo=lambda s: None,
        )
        == 0
    )
    store: Any = zarr.open_group(str(tmp_path / "real_kitchen_lang.zarr"), mode="r")
    top = np.asarray(store["data/image_top"][:4])
    ep = synth.generate("real_kitchen_lang", 2, seed=0, images="photo")[0]
    np.testing.assert_array_equal(top, ep.steps["image_top"][:4])

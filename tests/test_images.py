from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from flower_data.images import ImageDecodeError, decode, decode_resize, encode_jpeg


def _photo(h: int, w: int) -> np.ndarray:
    """A smooth, photo-like RGB image (gradients + blobs), deterministic."""
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    r = 128 + 100 * np.sin(6 * x) * np.cos(4 * y)
    g = 255 * x
    b = 128 + 120 * np.cos(9 * (x - y))
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def _encode(img: np.ndarray, fmt: str) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt, quality=95) if fmt == "JPEG" else Image.fromarray(img).save(
        buf, format=fmt
    )
    return buf.getvalue()


def test_resize_matches_pillow_lanczos() -> None:
    img = _photo(256, 320)
    ref = np.asarray(Image.fromarray(img).resize((224, 224), Image.Resampling.LANCZOS))
    for frame in (img, _encode(img, "PNG")):
        out = decode_resize(frame, (224, 224))
        assert out.dtype == np.uint8 and out.shape == (224, 224, 3)
        np.testing.assert_array_equal(out, ref)
    # JPEG source smaller than 4x the target: no draft, identical to the full decode
    jpg = _encode(img, "JPEG")
    full = np.asarray(Image.open(io.BytesIO(jpg)).convert("RGB").resize((224, 224), Image.Resampling.LANCZOS))
    np.testing.assert_array_equal(decode_resize(jpg, (224, 224)), full)
    # upscaling (DROID's 180x320 to 224x224) and non-square targets
    for src, (h, w) in ((_photo(180, 320), (224, 224)), (img, (100, 60))):
        out = decode_resize(src, (h, w))
        assert out.shape == (h, w, 3)
        np.testing.assert_array_equal(out, np.asarray(Image.fromarray(src).resize((w, h), Image.Resampling.LANCZOS)))
    # same size: unchanged pixels
    np.testing.assert_array_equal(decode_resize(img, (256, 320)), img)


def test_antialiasing() -> None:
    # a one-pixel checkerboard averages to grey when shrunk; point sampling would keep 0/255
    board = ((np.indices((448, 448)).sum(0) % 2) * 255).astype(np.uint8)
    out = decode_resize(np.repeat(board[:, :, None], 3, axis=2), (224, 224)).astype(int)
    assert abs(out.mean() - 127.5) < 2 and out.std() < 5


def test_draft_stays_within_tolerance() -> None:
    jpg = _encode(_photo(900, 900), "JPEG")
    drafted = decode_resize(jpg, (224, 224)).astype(int)
    full = decode_resize(jpg, (224, 224), draft=False).astype(int)
    d = np.abs(drafted - full)
    assert d.mean() < 1.0 and d.max() <= 16


def test_grey_and_rgba_inputs() -> None:
    grey = _photo(64, 64)[:, :, 1]
    out = decode_resize(grey, (32, 32))
    assert (out[:, :, 0] == out[:, :, 1]).all() and (out[:, :, 1] == out[:, :, 2]).all()
    rgba = np.concatenate([_photo(64, 64), np.full((64, 64, 1), 255, np.uint8)], axis=2)
    np.testing.assert_array_equal(decode(rgba), _photo(64, 64))
    np.testing.assert_array_equal(decode(_encode(_photo(40, 50), "PNG")), _photo(40, 50))


def test_undecodable_input_raises_image_decode_error() -> None:
    jpg = _encode(_photo(64, 64), "JPEG")
    for bad in (
        b"",
        b"not an image",
        jpg[: len(jpg) // 2],
        np.zeros((4, 4, 3), np.float32),
        np.zeros((4, 4, 2), np.uint8),
    ):
        with pytest.raises(ImageDecodeError):
            decode_resize(bad, (32, 32))
    assert issubclass(ImageDecodeError, ValueError)


def test_encode_jpeg_deterministic_and_faithful() -> None:
    img = _photo(224, 224)
    a, b = encode_jpeg(img), encode_jpeg(img.copy())
    assert a == b and a[:3] == b"\xff\xd8\xff"
    back = decode(a).astype(int)
    assert np.abs(back - img).mean() < 2
    assert len(encode_jpeg(img, quality=50)) < len(a)
    with pytest.raises(ValueError):
        encode_jpeg(img.astype(np.float32))

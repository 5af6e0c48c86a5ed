"""JPEG codecs side by side on photo-like frames: which library decodes and encodes for the loader and the build.

Frames: ``flower_data.synth.photo`` scenes (the ``--images photo`` twins), 256x256 as the twins store
them (quality 95, 4:2:0) and 224x224 as the build writes them (Lanczos, then quality 95, 4:2:0);
beside them the demo twins' gradients and a real photograph (matplotlib's sample portrait, cropped
and resized to 256x256, also softened by a blur as camera frames are) for size and decode time.

Decoders (each frame, one thread, interleaved rounds; the pixels against Pillow's): Pillow,
simplejpeg, PyTurboJPEG and OpenCV where installed (``pip install opencv-python-headless
PyTurboJPEG``; PyTurboJPEG bundles no library: it needs a system libturbojpeg, and its 2.x wants
libjpeg-turbo >= 3, so with Debian 12's ``apt-get install libturbojpeg0`` (2.1.5) use
``PyTurboJPEG<2``). Encoders of the build's 224x224 frames at quality 95, 4:2:0: bytes equal
to Pillow's, max abs difference and PSNR of the decoded output against Pillow's JPEG, PSNR against
the source pixels, size. Then the build's per-image floor (decode, Lanczos to 224, encode) with each
choice. Times are the median over ``--rounds`` of the mean per frame (the minimum beside it).

    python benchmarks/jpeg_codecs.py --json benchmarks/out/jpeg_codecs.json
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageFilter

from flower_data.synth import photo, values

QUALITY = 95


def pil_jpeg(im: Image.Image) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=QUALITY, subsampling=2, optimize=False, progressive=False)
    return buf.getvalue()


def pil_rgb(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def frame_sets(n: int) -> dict[str, list[np.ndarray]]:
    per = max(1, n // 8)
    shots = [photo.frames(per, 256, 256, episode=e, view=v, seed=(0, 5)) for e in range(4) for v in (0, 3)]
    sets = {"photo 256": [f for s in shots for f in s]}
    sets["gradient 256"] = [f for e in range(8) for f in values.frames(per, 256, 256, episode=e, view=0)]
    portrait = Path(__import__("matplotlib").get_data_path()) / "sample_data" / "grace_hopper.jpg"
    if portrait.exists():  # square crops of it (a frame each), resized to 256x256
        src = Image.open(portrait).convert("RGB")
        boxes = sorted({(x, y, x + s, y + s) for s in (384, 448, 512) for x in (0, 512 - s) for y in (0, 44, 600 - s)})
        for r in (0.0, 2.0, 2.5):
            im = src.filter(ImageFilter.GaussianBlur(r)) if r else src
            crops = [np.asarray(im.crop(b).resize((256, 256), Image.Resampling.LANCZOS)) for b in boxes]
            sets[f"real photo 256, blur {r}"] = crops
    return sets


def available_decoders() -> tuple[dict[str, Callable[[bytes], Any]], dict[str, str]]:
    decs: dict[str, Callable[[bytes], Any]] = {"pillow": pil_rgb}
    missing: dict[str, str] = {}
    try:
        import simplejpeg

        decs["simplejpeg"] = lambda d: simplejpeg.decode_jpeg(d, "RGB")
    except ImportError as e:
        missing["simplejpeg"] = str(e)
    try:
        import turbojpeg

        tj = turbojpeg.TurboJPEG()
        decs["pyturbojpeg"] = lambda d: tj.decode(d, pixel_format=turbojpeg.TJPF_RGB)
    except Exception as e:  # ImportError, or no (new enough) libturbojpeg on the system
        missing["pyturbojpeg"] = f"{type(e).__name__}: {str(e).splitlines()[0]}"
    try:
        import cv2

        cv2.setNumThreads(1)
        decs["opencv"] = lambda d: cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR_RGB)
    except ImportError as e:
        missing["opencv"] = str(e)
    return decs, missing


def available_encoders() -> dict[str, Callable[[Image.Image], bytes]]:
    encs: dict[str, Callable[[Image.Image], bytes]] = {"pillow": pil_jpeg}
    try:
        import simplejpeg

        encs["simplejpeg"] = lambda im: simplejpeg.encode_jpeg(np.asarray(im), QUALITY, "RGB", "420")
    except ImportError:
        pass
    try:
        import turbojpeg

        tj = turbojpeg.TurboJPEG()
        kw = {"quality": QUALITY, "pixel_format": turbojpeg.TJPF_RGB, "jpeg_subsample": turbojpeg.TJSAMP_420}
        encs["pyturbojpeg"] = lambda im: tj.encode(np.asarray(im), **kw)
        encs["pyturbojpeg accurate DCT"] = lambda im: tj.encode(
            np.asarray(im), **kw, flags=turbojpeg.TJFLAG_ACCURATEDCT
        )
    except Exception:
        pass
    try:
        import cv2

        cv2.setNumThreads(1)
        params = [
            cv2.IMWRITE_JPEG_QUALITY,
            QUALITY,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
            cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420,
        ]
        encs["opencv"] = lambda im: cv2.imencode(".jpg", np.asarray(im)[:, :, ::-1], params)[1].tobytes()
    except ImportError:
        pass
    return encs


def timed(fns: dict[str, Callable[[Any], Any]], items: list[Any], rounds: int) -> dict[str, dict[str, float]]:
    """us per item of each function, rounds interleaved: median and minimum of the per-round means."""
    per: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            for x in items:
                f(x)
            per[k].append(1e6 * (time.perf_counter() - t0) / len(items))
    return {k: {"median_us": statistics.median(v), "min_us": min(v)} for k, v in per.items()}


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255**2 / mse)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=120, help="photo-like frames per set (default 120)")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved timing rounds (default 7)")
    ap.add_argument("--json", default="benchmarks/out/jpeg_codecs.json")
    args = ap.parse_args(argv)
    from flower_data import images

    decs, missing = available_decoders()
    res: dict[str, Any] = {"missing": missing, "pillow": Image.__version__, "decode": {}, "encode": {}}
    for k, why in missing.items():
        print(f"not measured: {k} ({why})")
    sets = frame_sets(args.frames)
    pics = [Image.fromarray(f).resize((224, 224), Image.Resampling.LANCZOS) for f in sets["photo 256"]]
    jpegs = {name: [pil_jpeg(Image.fromarray(f)) for f in fr] for name, fr in sets.items()}
    jpegs["photo 224 (the build's)"] = [pil_jpeg(im) for im in pics]
    print(f"{'frames':30s} {'KB':>6s} " + " ".join(f"{k + ' us':>15s} {'maxdiff':>7s}" for k in decs))
    for name, js in jpegs.items():
        ref = [pil_rgb(d) for d in js]
        t = timed(decs, js * max(1, args.frames // len(js)), args.rounds)
        diff = {
            k: max(int(np.abs(np.asarray(f(d), np.int16) - r).max()) for d, r in zip(js, ref, strict=True))
            for k, f in decs.items()
        }
        kb = float(np.mean([len(d) for d in js])) / 1000
        res["decode"][name] = {"kb": kb, "times": t, "max_abs_diff_vs_pillow": diff}
        print(f"{name:30s} {kb:6.1f} " + " ".join(f"{t[k]['median_us']:15.1f} {diff[k]:7d}" for k in decs))
    encs = available_encoders()
    ref_j = jpegs["photo 224 (the build's)"]
    ref_px = [pil_rgb(d) for d in ref_j]
    t = timed(encs, pics, args.rounds)
    print(
        f"\n{'encoder (224, q95, 4:2:0)':26s} {'us':>7s} {'same bytes':>10s} {'KB':>6s} {'maxdiff':>7s} {'PSNR vs pillow':>14s} {'PSNR vs source':>14s}"
    )
    for k, f in encs.items():
        out = [f(im) for im in pics]
        px = [pil_rgb(o) for o in out]
        row: dict[str, Any] = {
            "times": t[k],
            "same_bytes_as_pillow": sum(o == r for o, r in zip(out, ref_j, strict=True)) / len(out),
            "kb": float(np.mean([len(o) for o in out])) / 1000,
            "max_abs_diff_vs_pillow": max(
                int(np.abs(p.astype(np.int16) - r).max()) for p, r in zip(px, ref_px, strict=True)
            ),
            "psnr_vs_pillow_db": float(np.mean([psnr(p, r) for p, r in zip(px, ref_px, strict=True)])),
            "psnr_vs_source_db": float(np.mean([psnr(p, np.asarray(im)) for p, im in zip(px, pics, strict=True)])),
        }
        res["encode"][k] = row
        print(
            f"{k:26s} {row['times']['median_us']:7.1f} {100 * row['same_bytes_as_pillow']:9.0f}% {row['kb']:6.2f} "
            f"{row['max_abs_diff_vs_pillow']:7d} {row['psnr_vs_pillow_db']:14.1f} {row['psnr_vs_source_db']:14.2f}"
        )
    res["build_floor"] = build_floor(images, jpegs["photo 256"], args.rounds)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


def build_floor(images: Any, js: list[bytes], rounds: int) -> dict[str, Any]:
    """The build's work per frame (decode, Lanczos to 224, quality-95 JPEG) with each choice."""
    sj = images._simplejpeg
    fns: dict[str, Callable[[bytes], bytes]] = {
        "pillow decode + encode (before)": lambda d: pil_jpeg(
            Image.open(io.BytesIO(d)).resize((224, 224), Image.Resampling.LANCZOS)
        ),
        "images.resize_encode": lambda d: images.resize_encode(d, (224, 224), QUALITY),
    }
    if sj is not None:

        def lanczos(d: bytes) -> Image.Image:
            px = sj.decode_jpeg(d, "RGBX")
            return images.rgbx_image(px).resize((224, 224), Image.Resampling.LANCZOS)

        fns["simplejpeg decode + pillow encode"] = lambda d: pil_jpeg(lanczos(d))
        fns["simplejpeg decode + encode (other bytes)"] = lambda d: sj.encode_jpeg(
            np.asarray(lanczos(d)), QUALITY, "RGB", "420"
        )
    t = timed(fns, js, rounds)
    same = all(images.resize_encode(d, (224, 224), QUALITY) == fns["pillow decode + encode (before)"](d) for d in js)
    print(f"\n{'build floor per frame':42s} {'us':>7s} {'min':>7s}")
    for k, v in t.items():
        print(f"{k:42s} {v['median_us']:7.1f} {v['min_us']:7.1f}")
    print(f"resize_encode gives the same bytes as the all-Pillow path: {same}")
    return {"times": t, "resize_encode_same_bytes_as_pillow": same}


if __name__ == "__main__":
    sys.exit(main())

"""LeRobot video decoding: PyAV (what the ``lerobot`` reader uses) against torchcodec, side by side.

On the LeRobot v3.0 twin's mp4 files (photo-like frames, several episodes per file), for each codec
and frame size, in each round and back to back:

    pyav_all        PyAV decodes every frame to RGB uint8 HxWx3 in a bare loop (one thread; by path)
    torchcodec_all  torchcodec's VideoDecoder (CPU, one FFmpeg thread, NHWC) decodes every frame,
                    64 at a time (``get_frames_in_range``)
    pyav_reader     the reader's own path: ``lerobot_video.VideoFile.frames_at`` at every frame's
                    timestamp, one episode-sized run of timestamps after another, as a build task asks
    torchcodec_ts   torchcodec's ``get_frames_played_at`` at the same timestamps

Every way hands its frames over in batches that are dropped at once (holding a whole 480x640 file
in memory costs page faults that swamp the decode). Wall and CPU microseconds per frame are medians
over ``--rounds``; the pixels of the two decoders
are compared frame by frame (max absolute difference). torchcodec is optional: its CPU wheel here
(0.13) needs FFmpeg's shared libraries from the system (Debian 12: libavcodec59 and the rest of
FFmpeg 5.1); without it only PyAV is measured. Example (about a minute on 2 cores)::

    python benchmarks/video_decoders.py --json benchmarks/out/video_decoders.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot_build import videos, write_twin  # the twin the LeRobot build benchmark uses

#: Frames one batch call of torchcodec returns (bounds memory; the reader's episodes are of this order).
BATCH = 64


def frame_times(path: Path) -> np.ndarray:
    """Presentation time (seconds) of every frame of ``path``, in order (from PyAV's demuxer)."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        tb = float(s.time_base or 0)
        return np.array(sorted(p.pts * tb for p in c.demux(s) if p.pts is not None))


def pyav_all(path: Path) -> Iterator[np.ndarray]:
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.codec_context.thread_count = 1
        for f in c.decode(s):
            yield f.to_ndarray(format="rgb24")[None]


def torchcodec_all(path: Path) -> Iterator[np.ndarray]:
    from torchcodec.decoders import VideoDecoder

    dec = VideoDecoder(str(path), dimension_order="NHWC", num_ffmpeg_threads=1, device="cpu")
    for a in range(0, len(dec), BATCH):
        yield dec.get_frames_in_range(a, min(len(dec), a + BATCH)).data.numpy()


def pyav_reader(path: Path, times: np.ndarray) -> Iterator[np.ndarray]:
    from flower_data.sources.lerobot_video import VideoFile

    video = VideoFile(str(path), 1e-4)
    try:
        for a in range(0, len(times), BATCH):
            yield video.frames_at(times[a : a + BATCH])
    finally:
        video.close()


def torchcodec_ts(path: Path, times: np.ndarray) -> Iterator[np.ndarray]:
    from torchcodec.decoders import VideoDecoder

    dec = VideoDecoder(str(path), dimension_order="NHWC", num_ffmpeg_threads=1, device="cpu")
    for a in range(0, len(times), BATCH):
        yield dec.get_frames_played_at(times[a : a + BATCH].tolist()).data.numpy()


def timed(batches: Iterator[np.ndarray]) -> tuple[int, float, float]:
    """(frames, wall s, CPU s) of drawing every batch (each dropped at once: memory stays bounded)."""
    n = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for x in batches:
        n += len(x)
    return n, time.perf_counter() - t0, time.process_time() - c0


def have_torchcodec() -> str | None:
    try:
        import torchcodec.decoders  # noqa: F401
    except Exception as e:  # missing, or its FFmpeg libraries are
        return f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"
    return None


def measure(files: list[Path], rounds: int, with_tc: bool) -> dict[str, Any]:
    times = {p: frame_times(p) for p in files}
    frames = sum(len(t) for t in times.values())
    ways: dict[str, Callable[[Path], Iterator[np.ndarray]]] = {
        "pyav_all": pyav_all,
        "pyav_reader": lambda p: pyav_reader(p, times[p]),
    }
    if with_tc:
        ways |= {"torchcodec_all": torchcodec_all, "torchcodec_ts": lambda p: torchcodec_ts(p, times[p])}
    wall: dict[str, list[float]] = {k: [] for k in ways}
    cpu: dict[str, list[float]] = {k: [] for k in ways}
    for _ in range(rounds):
        for name, fn in ways.items():
            w = c = 0.0
            for p in files:
                n, dw, dc = timed(fn(p))
                w, c = w + dw, c + dc
                assert n == len(times[p]), (name, p, n, len(times[p]))
            wall[name].append(w)
            cpu[name].append(c)
    diff = 0
    if with_tc:
        for p in files:
            for x, y in zip(pyav_all(p), (f[None] for b in torchcodec_all(p) for f in b), strict=True):
                diff = max(diff, int(np.abs(x.astype(np.int16) - y.astype(np.int16)).max()))
    res: dict[str, Any] = {"frames": frames, "files": len(files)}
    for name in ways:
        res[name] = {
            "wall_us_per_frame": 1e6 * statistics.median(wall[name]) / frames,
            "cpu_us_per_frame": 1e6 * statistics.median(cpu[name]) / frames,
            "cpu_us_per_round": [1e6 * x / frames for x in cpu[name]],
        }
    if with_tc:
        res["max_abs_pixel_diff"] = diff
        for a, b in (("torchcodec_all", "pyav_all"), ("torchcodec_ts", "pyav_reader")):
            res[f"{a}/{b}_cpu"] = res[a]["cpu_us_per_frame"] / res[b]["cpu_us_per_frame"]
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=40, help="episodes of the twin per size and codec (default 40)")
    p.add_argument("--sizes", default="96x128,480x640", help="frame sizes HxW (default 96x128 and 480x640)")
    p.add_argument("--codecs", default="h264,av1", help="codecs (default h264,av1)")
    p.add_argument("--rounds", type=int, default=3, help="rounds (default 3; medians)")
    p.add_argument("--json", default="benchmarks/out/video_decoders.json", help="where to write the results")
    args = p.parse_args(argv)
    missing = have_torchcodec()
    if missing:
        print(f"torchcodec not measured ({missing}); PyAV only")
    import av

    results: dict[str, Any] = {"pyav": av.__version__, "torchcodec": None if missing else _tc_version(), "runs": []}
    print(f"{'codec':6s} {'size':8s} {'frames':>6s}  {'way':15s} {'wall us':>8s} {'CPU us':>8s}")
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            h, w = (int(x) for x in size.split("x"))
            for codec in args.codecs.split(","):
                twin = write_twin(Path(tmp) / f"{codec}_{size}", args.episodes, (h, w), "photo", codec)
                res = measure(videos(twin), args.rounds, missing is None)
                res |= {"codec": codec, "size": [h, w]}
                results["runs"].append(res)
                for name in ("pyav_all", "torchcodec_all", "pyav_reader", "torchcodec_ts"):
                    if name in res:
                        r = res[name]
                        print(
                            f"{codec:6s} {size:8s} {res['frames']:6d}  {name:15s} "
                            f"{r['wall_us_per_frame']:8.0f} {r['cpu_us_per_frame']:8.0f}"
                        )
                if "max_abs_pixel_diff" in res:
                    print(f"{'':22s} max |pyav - torchcodec| per pixel: {res['max_abs_pixel_diff']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(results, indent=2))
    print(f"wrote {args.json}")
    return 0


def _tc_version() -> str:
    import torchcodec

    return str(torchcodec.__version__)


if __name__ == "__main__":
    raise SystemExit(main())

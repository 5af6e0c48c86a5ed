"""Soup build throughput on a LeRobot v3.0 twin against its per-frame floor, side by side.

    (d) decode only: the decoder the build uses (``--decoder``: auto is torchcodec where it loads,
        else PyAV) decodes every frame of the mapped cameras' mp4 files to RGB, in a bare loop (the
        microseconds per frame that RESULTS.md quotes)
    (b) the per-frame floor: (d) plus the build's own resize and JPEG encode of each frame
        (``images.resize_encode`` to 224x224, quality 95), one process
    (c) the build of a one-dataset soup of the twin (both passes, shards, soup.json, statistics,
        report and plots), in-process on the local executor: one process, like (b)

Frames per second count the frames the build encodes (every step of both cameras). (b) and (c) run
back to back in each of ``--rounds`` rounds; the ratio c/b is the median of the per-round ratios
(the machine's load then hits both sides of a round alike). Target: c/b >= 0.8. The twin's frames
are photo-like by default (``flower_data.synth.photo``), H.264 as the twin writes it; ``--codec av1``
encodes with libsvtav1 (LeRobot's default codec) and decodes with dav1d. CPU example (2-3
minutes on 2 busy cores)::

    python benchmarks/lerobot_build.py --episodes 120 --json benchmarks/out/lerobot_build.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

MANIFEST = """\
name: bench
chunk_length: 20
image_size: [224, 224]
action_spaces:
  joint_pos_6: {{dim: 6, gripper: [5], kind: absolute}}
datasets:
  - name: so100_pickplace
    weight: 1
    source: {{format: lerobot, path: "{path}", options: {{video_decoder: {decoder}}}}}
    robot_type: SO-100
    action_space: joint_pos_6
    control_hz: 30
    images: {{primary: observation.images.front, wrist: observation.images.wrist}}
    proprio: observation.state
    language: task
"""


def write_twin(out: Path, episodes: int, hw: tuple[int, int], images: str, codec: str) -> Path:
    import numpy as np

    from flower_data.synth import episode_lengths
    from flower_data.synth.lerobot import lerobot_episode, write_lerobot
    from flower_data.synth.photo import photo_images

    rng = np.random.default_rng([0, 99])
    lengths = episode_lengths(rng, episodes)
    style = photo_images([0, 99]) if images == "photo" else contextlib.nullcontext()
    with style:
        eps = [lerobot_episode(rng, i, n, sum(lengths[:i]), hw=hw)[0] for i, n in enumerate(lengths)]
    # LeRobot's default file sizes hold hundreds of episodes per file; a few dozen here, so that the
    # plan has several data files and the build several tasks.
    return write_lerobot(out, eps, codec=codec, episodes_per_data_file=40, episodes_per_video_file=40)


def videos(twin: Path) -> list[Path]:
    return sorted((twin / "videos").rglob("*.mp4"))


def decode_loop(files: list[Path], encode: bool, decoder: str) -> tuple[int, float, float]:
    """(frames, wall seconds, CPU seconds) of decoding every frame of ``files`` with ``decoder``
    ("pyav" or "torchcodec", one thread, as the reader decodes) and resizing + JPEG-encoding it."""
    from flower_data.images import resize_encode

    n = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for path in files:
        for rgb in _frames(path, decoder):
            if encode:
                resize_encode(rgb, (224, 224), 95)
            n += 1
    return n, time.perf_counter() - t0, time.process_time() - c0


def _frames(path: Path, decoder: str) -> Any:
    if decoder == "torchcodec":
        from torchcodec.decoders import VideoDecoder

        dec = VideoDecoder(str(path), dimension_order="NHWC", num_ffmpeg_threads=1, device="cpu")
        for a in range(0, len(dec), 64):
            yield from dec.get_frames_in_range(a, min(len(dec), a + 64)).data.numpy()
        return
    import av

    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        stream.codec_context.thread_count = 1
        for frame in c.decode(stream):
            yield frame.to_ndarray(format="rgb24")


def our_build(manifest: Path, out: Path) -> dict[str, Any]:
    from flower_data.build.driver import run_build
    from flower_data.build.executors import LocalExecutor
    from flower_data.build.plan import BuildOptions
    from flower_data.manifest import load_manifest

    shutil.rmtree(out, ignore_errors=True)
    m = load_manifest(manifest)
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_build(m, BuildOptions(output=str(out)), LocalExecutor(), log=lambda s: None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"seconds": wall, "cpu_seconds": cpu, "phases": res.phase_seconds}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=120, help="episodes of the twin (default 120: ~3.7k steps)")
    p.add_argument("--size", default="96x128", help="camera frames HxW (default 96x128, the twin's)")
    p.add_argument("--images", choices=("photo", "gradient"), default="photo", help="twin images (default photo)")
    p.add_argument("--codec", choices=("h264", "av1"), default="h264", help="video codec (default h264)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of (b) and (c) (default 3; ratio: median)")
    p.add_argument("--json", default="benchmarks/out/lerobot_build.json", help="where to write the results")
    p.add_argument("--workdir", default=None, help="scratch folder (default: a temporary one, removed)")
    p.add_argument(
        "--decoder",
        choices=("auto", "pyav", "torchcodec"),
        default="auto",
        help="the source's video_decoder, and the floor's decoder (default auto: torchcodec where it loads)",
    )
    args = p.parse_args(argv)
    from flower_data.sources.lerobot_video import resolve_decoder

    decoder = resolve_decoder(args.decoder)
    h, w = (int(v) for v in args.size.lower().split("x"))
    work = Path(args.workdir or tempfile.mkdtemp(prefix="lerobot_bench_"))
    try:
        t0 = time.perf_counter()
        twin = write_twin(work / "twin", args.episodes, (h, w), args.images, args.codec)
        written = time.perf_counter() - t0
        man = work / "bench.yaml"
        man.write_text(MANIFEST.format(path=twin, decoder=decoder))
        files = videos(twin)
        mb = sum(f.stat().st_size for f in files) / 1e6
        n, t_d, cpu_d = decode_loop(files, encode=False, decoder=decoder)
        print(f"twin: {n} frames ({h}x{w}, {args.images}, {args.codec}, {mb:.1f} MB of mp4) in {written:.1f} s")
        print(f"(d) decode only ({decoder}): {1e6 * t_d / n:.0f} us/frame ({1e6 * cpu_d / n:.0f} us CPU)", flush=True)
        rounds: list[dict[str, Any]] = []
        for r in range(args.rounds):
            _, t_b, cpu_b = decode_loop(files, encode=True, decoder=decoder)
            c = our_build(man, work / "soup")
            rounds.append({"b": t_b, "b_cpu": cpu_b, "c": c})
            print(
                f"round {r + 1}: b {t_b:.1f} s ({n / t_b:.0f} frames/s), c {c['seconds']:.1f} s "
                f"({n / c['seconds']:.0f} frames/s); c/b {t_b / c['seconds']:.2f} wall, "
                f"{cpu_b / c['cpu_seconds']:.2f} CPU",
                flush=True,
            )
        med = statistics.median
        t_b = med(x["b"] for x in rounds)
        t_c = med(x["c"]["seconds"] for x in rounds)
        ratio = med(x["b"] / x["c"]["seconds"] for x in rounds)
        ratio_cpu = med(x["b_cpu"] / x["c"]["cpu_seconds"] for x in rounds)
        results = {
            "frames": n,
            "size": [h, w],
            "images": args.images,
            "codec": args.codec,
            "decoder": decoder,
            "episodes": args.episodes,
            "mp4_mb": mb,
            "decode_us_per_frame": 1e6 * t_d / n,
            "decode_cpu_us_per_frame": 1e6 * cpu_d / n,
            "floor_cpu_us_per_frame": 1e6 * med(x["b_cpu"] for x in rounds) / n,
            "build_cpu_us_per_frame": 1e6 * med(x["c"]["cpu_seconds"] for x in rounds) / n,
            "c_over_b_cpu_median": ratio_cpu,
            "c_over_b_cpu_per_round": [x["b_cpu"] / x["c"]["cpu_seconds"] for x in rounds],
            "floor_us_per_frame": 1e6 * t_b / n,
            "build_us_per_frame": 1e6 * t_c / n,
            "floor_frames_per_s": n / t_b,
            "build_frames_per_s": n / t_c,
            "c_over_b_median": ratio,
            "c_over_b_per_round": [x["b"] / x["c"]["seconds"] for x in rounds],
            "phases_last_round": rounds[-1]["c"]["phases"],
            "cpus": os.cpu_count(),
            "load_average": os.getloadavg(),
        }
        print(
            f"median: floor {n / t_b:.0f} frames/s, build {n / t_c:.0f} frames/s, c/b {ratio:.2f} wall, "
            f"{ratio_cpu:.2f} CPU (target 0.8)"
        )
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Soup build throughput against its floors, in one run (images per second, one 256x256 JPEG view).

    (a) bare TFDS read: iterate the twin and decode every image (TensorFlow's decoder)
    (b) the per-image floor of the work, a bare loop in one process: decode with the fastest decoder
        installed (simplejpeg; Pillow without it), Lanczos-resize to 224x224 (Pillow), JPEG-encode
        with the fastest encoder of the same quality (Pillow's: benchmarks/jpeg_codecs.py);
        (b-pillow), once, the same loop all in Pillow (the floor before simplejpeg)
    (b2) (b) split over two processes at once: how far the machine itself scales to two busy cores
    (c) build_soup's build (both passes, shards, index, report) on a local Ray with 1 and 2 workers

(c) is the steady state: Ray and its workers are started, and each worker has imported TensorFlow
and opened the TFDS builder, before the clock starts; that start-up is timed and reported apart
(a long build pays it once per worker). The clock then covers the whole ``run_build``: planning,
both passes, shards, soup.json, statistics, report and plots.

(b), (b2), (c1) and (c2) run back to back in each of ``--rounds`` rounds; a ratio is the median of its
per-round ratios (the machine's load then hits both sides of each), seconds are medians.

The twin's frames are photo-like (``--images photo``, the default: ~20 KB per 256x256 JPEG, like
real Open X-Embodiment frames); ``--images gradient`` gives the demo's smooth ones.

Targets: c1 >= 0.8 x b; c2 >= 1.8 x c1; peak worker RSS flat between the half-size and full-size
twin (c2 at both sizes). (c)/(a) is reported too. CPU example (about 10 minutes on 2 cores; a
quick check of the script: ``--episodes 40 --rounds 1``)::

    python benchmarks/build_throughput.py --episodes 720 --json benchmarks/out/build_throughput.json
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from PIL import Image

MANIFEST = """\
name: bench
chunk_length: 20
image_size: [224, 224]
datasets:
  - name: libero_10_no_noops
    weight: 1
    source: {{format: rlds, path: "{path}", split: train}}
    robot_type: Franka Panda
    action_space: eef_delta
    control_hz: 20
    standardize: libero
    images: {{primary: observation/image}}
    proprio: observation/state
    language: language_instruction
"""


def bare_tfds(path: str) -> tuple[int, float]:
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(path)
    t0 = time.perf_counter()
    n = 0
    for ep in tfds.as_numpy(builder.as_dataset(split="train")):
        for step in ep["steps"]:
            assert step["observation"]["image"].shape[-1] == 3
            n += 1
    return n, time.perf_counter() - t0


def encoded_frames(path: str) -> list[bytes]:
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(path)
    ds = builder.as_dataset(split="train", decoders={"steps": {"observation": {"image": tfds.decode.SkipDecoding()}}})
    return [bytes(s["observation"]["image"]) for ep in tfds.as_numpy(ds) for s in ep["steps"]]


def pillow_decode(data: bytes) -> Image.Image:
    return Image.open(io.BytesIO(data)).convert("RGB")


def fastest_decode() -> tuple[str, Callable[[bytes], Image.Image]]:
    """(name, JPEG bytes -> RGB Pillow image) of the fastest decoder installed."""
    try:
        import simplejpeg
    except ImportError:
        return "pillow", pillow_decode

    def decode(data: bytes) -> Image.Image:
        px = simplejpeg.decode_jpeg(data, "RGBX")
        return Image.frombytes("RGB", (px.shape[1], px.shape[0]), px, "raw", "RGBX")

    return "simplejpeg", decode


def bare_loop(frames: list[bytes], decode: Callable[[bytes], Image.Image] | None = None) -> tuple[int, float]:
    """(b): decode, Lanczos to 224x224, quality-95 JPEG (4:2:0, the build's settings) per frame."""
    decode = decode or fastest_decode()[1]
    t0 = time.perf_counter()
    for f in frames:
        im = decode(f).resize((224, 224), Image.Resampling.LANCZOS)
        im.save(io.BytesIO(), format="JPEG", quality=95, subsampling=2, optimize=False, progressive=False)
    return len(frames), time.perf_counter() - t0


_FRAMES: list[bytes] = []  # the frames the forked (b2) processes loop over (inherited, not pickled)


def _loop_part(part: int) -> float:
    return bare_loop(_FRAMES[part::2])[1]


def bare_loop_2(frames: list[bytes]) -> float:
    """Wall seconds of (b) split over two processes at once: the machine's own scaling to two busy
    cores (shared caches, memory, the host), against which (c2)/(c1) can be read."""
    import multiprocessing

    _FRAMES[:] = frames
    try:
        with multiprocessing.get_context("fork").Pool(2) as pool:
            t0 = time.perf_counter()
            pool.map(_loop_part, [0, 1], chunksize=1)
            return time.perf_counter() - t0
    finally:
        _FRAMES.clear()


def our_build(manifest_path: Path, out: Path, workers: int, twin: str) -> dict[str, Any]:
    """Wall seconds (steady state), start-up seconds, phases, task CPU seconds, worker processes and
    peak worker RSS (KiB) of a fresh build on a local Ray with ``workers`` CPUs."""
    from flower_data.build.driver import run_build
    from flower_data.build.plan import BuildOptions
    from flower_data.build.ray_executor import RayExecutor, init_ray, shutdown_ray
    from flower_data.manifest import load_manifest

    shutil.rmtree(out, ignore_errors=True)
    manifest = load_manifest(manifest_path)
    t_start = time.perf_counter()
    init_ray("local", num_cpus=workers, log=lambda s: None)
    try:
        # Start-up, outside the steady-state clock: every worker imports TensorFlow and opens the
        # builder (6-7 s per fresh worker on 2 busy cores), as the first task of a long build would.
        import ray

        @ray.remote(num_cpus=1)
        def warm(path: str) -> int:
            import flower_data.build.driver  # noqa: F401
            from flower_data.sources.rlds import import_tf

            import_tf()
            import tensorflow_datasets as tfds

            tfds.builder_from_directory(path)
            time.sleep(0.5)  # hold the CPU so that each warm task lands on its own worker
            return os.getpid()

        warm_pids = set(ray.get([warm.remote(twin) for _ in range(workers)]))
        startup = time.perf_counter() - t_start
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        res = run_build(
            # The build's default task size (64 episodes), as build_soup.py runs it: 12 tasks per
            # pass on the full twin, an even 6 per worker with 2 workers.
            manifest,
            BuildOptions(output=str(out)),
            RayExecutor(),
            log=lambda s: None,
        )
        wall = time.perf_counter() - t0
        return {
            "seconds": wall,
            "startup_seconds": startup,
            "phases": res.phase_seconds,
            "task_cpu_seconds": res.task_cpu_seconds,
            "worker_processes": res.worker_pids,
            "warmed_workers": len(warm_pids),
            "peak_rss_kib": res.peak_task_rss_kib,
            "load_before": load0,
            "load_after": os.getloadavg()[0],
        }
    finally:
        shutdown_ray()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--episodes",
        type=int,
        default=720,
        help="episodes of the full-size twin (default 720: ~22k frames, so that (b), (c1) and (c2) each run ~20 s "
        "or more on 2 cores, as the target asks, and fixed costs do not decide the ratios)",
    )
    p.add_argument("--rounds", type=int, default=2, help="rounds of (b), (c1), (c2) (default 2; ratios: medians)")
    p.add_argument("--json", default="benchmarks/out/build_throughput.json", help="where to write the results")
    p.add_argument("--workdir", default=None, help="scratch folder (default: a temporary one, removed)")
    p.add_argument("--images", choices=("photo", "gradient"), default="photo", help="twin images (default photo)")
    args = p.parse_args(argv)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    from flower_data import synth

    work = Path(args.workdir or tempfile.mkdtemp(prefix="build_bench_"))
    results: dict[str, object] = {"episodes": args.episodes, "cpus": os.cpu_count(), "image_style": args.images}
    try:
        sizes = {"half": max(1, args.episodes // 2), "full": args.episodes}
        paths = {}
        for label, n in sizes.items():
            twin = synth.write("libero_10_no_noops", work / label, n, 0, images=args.images)
            man = work / f"{label}.yaml"
            man.write_text(MANIFEST.format(path=twin))
            paths[label] = (str(twin), man)
        twin_full, man_full = paths["full"]
        n_a, t_a = bare_tfds(twin_full)
        frames = encoded_frames(twin_full)
        n = len(frames)
        decoder = fastest_decode()[0]
        kb = sum(len(f) for f in frames) / n / 1000
        print(f"{n} frames, {args.images} images, {kb:.1f} KB per 256x256 JPEG; floor decoder: {decoder}", flush=True)
        _, t_bp = bare_loop(frames, pillow_decode)
        # Each round runs (b), (c1) and (c2) back to back, so a change in the machine's load hits a
        # round's three alike; every ratio is the median of its per-round ratios.
        rounds: list[dict[str, Any]] = []
        for r in range(args.rounds):
            _, t_b = bare_loop(frames)
            t_b2 = bare_loop_2(frames)
            c1 = our_build(man_full, work / "soup1", 1, twin_full)
            c2 = our_build(man_full, work / "soup2", 2, twin_full)
            rounds.append({"b": t_b, "b2": t_b2, "c1": c1, "c2": c2})
            print(
                f"round {r + 1}: b {t_b:.1f} s, b2 {t_b2:.1f} s, c1 {c1['seconds']:.1f} s, c2 {c2['seconds']:.1f} s; "
                f"c1/b {t_b / c1['seconds']:.2f}, c2/c1 {c1['seconds'] / c2['seconds']:.2f}, b2/b {t_b / t_b2:.2f}",
                flush=True,
            )
        c2h = our_build(paths["half"][1], work / "soup2h", 2, paths["half"][0])
        n_half = len(encoded_frames(paths["half"][0]))
        med = statistics.median
        t_b = med(x["b"] for x in rounds)
        t_b2 = med(x["b2"] for x in rounds)
        t_c1 = med(x["c1"]["seconds"] for x in rounds)
        t_c2 = med(x["c2"]["seconds"] for x in rounds)
        t_c2h = c2h["seconds"]
        rate = {
            "a_bare_tfds": n_a / t_a,
            "b_decode_resize_encode": n / t_b,
            "b_pillow_all_pillow_floor": n / t_bp,
            "b2_same_in_2_processes": n / t_b2,
            "c1_build_1_worker": n / t_c1,
            "c2_build_2_workers": n / t_c2,
            "c2_half_size": n_half / t_c2h,
        }
        per_round = {
            "c1/b": [x["b"] / x["c1"]["seconds"] for x in rounds],
            "c2/c1": [x["c1"]["seconds"] / x["c2"]["seconds"] for x in rounds],
            "b2/b": [x["b"] / x["b2"] for x in rounds],
        }
        results.update(
            floor_decoder=decoder,
            jpeg_kb=kb,
            images=n,
            images_half=n_half,
            rounds=args.rounds,
            seconds={"a": t_a, "b": t_b, "b_pillow": t_bp, "b2": t_b2, "c1": t_c1, "c2": t_c2, "c2_half": t_c2h},
            images_per_s=rate,
            ratios={
                "c1/b (target >= 0.8)": med(per_round["c1/b"]),
                "c2/c1 (target >= 1.8)": med(per_round["c2/c1"]),
                "b2/b (the machine's 2-process scaling)": med(per_round["b2/b"]),
                "c1/b_pillow (the floor before)": t_bp / t_c1,
                "c1/a": rate["c1_build_1_worker"] / rate["a_bare_tfds"],
                "c2/a": rate["c2_build_2_workers"] / rate["a_bare_tfds"],
            },
            ratios_per_round=per_round,
            peak_worker_rss_mib={
                "c1_full": max(x["c1"]["peak_rss_kib"] for x in rounds) / 1024,
                "c2_full": max(x["c2"]["peak_rss_kib"] for x in rounds) / 1024,
                "c2_half": c2h["peak_rss_kib"] / 1024,
            },
            builds={
                **{f"c1_round{i + 1}": x["c1"] for i, x in enumerate(rounds)},
                **{f"c2_round{i + 1}": x["c2"] for i, x in enumerate(rounds)},
                "c2_half": c2h,
            },
            b_seconds_per_round=[x["b"] for x in rounds],
            b2_seconds_per_round=[x["b2"] for x in rounds],
        )
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"build throughput: {results['images']} images (256x256 JPEG -> 224x224), {results['cpus']} CPUs")
    print(f"{'measure':32s} {'seconds':>8s} {'images/s':>9s}")
    secs = results["seconds"]
    assert isinstance(secs, dict)
    for (name, r), s in zip(rate.items(), secs.values(), strict=True):
        print(f"{name:32s} {s:8.1f} {r:9.1f}")
    ratios = results["ratios"]
    assert isinstance(ratios, dict)
    for k, v in ratios.items():
        print(f"{k:32s} {v:8.2f}")
    for k, v in per_round.items():
        print(f"{k + ' per round':32s} " + ", ".join(f"{x:.2f}" for x in v))
    short = [k for k in ("a", "b", "c1", "c2") if secs[k] < 20]
    if short:
        print(f"note: {', '.join(short)} ran under 20 s; the targets are for twins large enough to run >= 20 s")
    rss = results["peak_worker_rss_mib"]
    assert isinstance(rss, dict)
    print("peak worker RSS (MiB): " + ", ".join(f"{k} {v:.0f}" for k, v in rss.items()))
    builds = results["builds"]
    assert isinstance(builds, dict)
    for k, b in builds.items():
        ph = ", ".join(f"{p} {v:.1f}" for p, v in b["phases"].items())
        print(
            f"{k}: start-up {b['startup_seconds']:.1f} s (not in the clock); phases {ph}; task CPU "
            f"{b['task_cpu_seconds']:.1f} s; {b['worker_processes']} worker process(es); "
            f"load {b['load_before']:.1f} -> {b['load_after']:.1f}"
        )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Soup build throughput against its floors, in one run (images per second, one 256x256 JPEG view).

    (a) bare TFDS read: iterate the twin and decode every image (TensorFlow's decoder)
    (b) the per-image floor of the work: decode, Lanczos-resize to 224x224, JPEG-encode, one process
    (c) build_soup's build (both passes, shards, index, report) on a local Ray with 1 and 2 workers

Targets: c1 >= 0.8 x b; c2 >= 1.8 x c1; peak worker RSS flat between the half-size and full-size
twin (c2 at both sizes). (c)/(a) is reported too. CPU example (about 2-4 minutes on 2 cores)::

    python benchmarks/build_throughput.py --episodes 160 --json benchmarks/out/build_throughput.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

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


def bare_loop(frames: list[bytes]) -> tuple[int, float]:
    from flower_data.images import decode_resize, encode_jpeg

    t0 = time.perf_counter()
    for f in frames:
        encode_jpeg(decode_resize(f, (224, 224)), 95)
    return len(frames), time.perf_counter() - t0


def our_build(manifest_path: Path, out: Path, workers: int) -> tuple[float, int]:
    """Wall seconds and peak worker RSS (KiB) of a fresh build on a local Ray with ``workers`` CPUs."""
    from flower_data.build import BuildOptions
    from flower_data.build_driver import run_build
    from flower_data.manifest import load_manifest
    from flower_data.ray_build import RayExecutor, init_ray, shutdown_ray

    shutil.rmtree(out, ignore_errors=True)
    manifest = load_manifest(manifest_path)
    init_ray("local", num_cpus=workers, log=lambda s: None)
    try:
        # Start the workers (and their imports) before the clock, as a long build amortises them.
        import ray

        @ray.remote(num_cpus=1)
        def warm() -> int:
            import tensorflow_datasets  # noqa: F401

            import flower_data.build  # noqa: F401

            return os.getpid()

        ray.get([warm.remote() for _ in range(workers)])
        t0 = time.perf_counter()
        res = run_build(
            manifest, BuildOptions(output=str(out), max_episodes_per_task=16), RayExecutor(), log=lambda s: None
        )
        return time.perf_counter() - t0, res.peak_task_rss_kib
    finally:
        shutdown_ray()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=160, help="episodes of the full-size twin (default 160)")
    p.add_argument("--json", default="benchmarks/out/build_throughput.json", help="where to write the results")
    p.add_argument("--workdir", default=None, help="scratch folder (default: a temporary one, removed)")
    args = p.parse_args(argv)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    from flower_data import synth

    work = Path(args.workdir or tempfile.mkdtemp(prefix="build_bench_"))
    results: dict[str, object] = {"episodes": args.episodes, "cpus": os.cpu_count()}
    try:
        sizes = {"half": max(1, args.episodes // 2), "full": args.episodes}
        paths = {}
        for label, n in sizes.items():
            twin = synth.write("libero_10_no_noops", work / label, n, 0)
            man = work / f"{label}.yaml"
            man.write_text(MANIFEST.format(path=twin))
            paths[label] = (str(twin), man)
        twin_full, man_full = paths["full"]
        n_a, t_a = bare_tfds(twin_full)
        frames = encoded_frames(twin_full)
        n_b, t_b = bare_loop(frames)
        t_c1, rss_c1 = our_build(man_full, work / "soup1", 1)
        t_c2, rss_c2 = our_build(man_full, work / "soup2", 2)
        t_c2h, rss_c2h = our_build(paths["half"][1], work / "soup2h", 2)
        n_half = len(encoded_frames(paths["half"][0]))
        n = len(frames)
        rate = {
            "a_bare_tfds": n_a / t_a,
            "b_decode_resize_encode": n_b / t_b,
            "c1_build_1_worker": n / t_c1,
            "c2_build_2_workers": n / t_c2,
            "c2_half_size": n_half / t_c2h,
        }
        results.update(
            images=n,
            images_half=n_half,
            seconds={"a": t_a, "b": t_b, "c1": t_c1, "c2": t_c2, "c2_half": t_c2h},
            images_per_s=rate,
            ratios={
                "c1/b (target >= 0.8)": rate["c1_build_1_worker"] / rate["b_decode_resize_encode"],
                "c2/c1 (target >= 1.8)": rate["c2_build_2_workers"] / rate["c1_build_1_worker"],
                "c1/a": rate["c1_build_1_worker"] / rate["a_bare_tfds"],
                "c2/a": rate["c2_build_2_workers"] / rate["a_bare_tfds"],
            },
            peak_worker_rss_mib={"c1_full": rss_c1 / 1024, "c2_full": rss_c2 / 1024, "c2_half": rss_c2h / 1024},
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
    rss = results["peak_worker_rss_mib"]
    assert isinstance(rss, dict)
    print("peak worker RSS (MiB): " + ", ".join(f"{k} {v:.0f}" for k, v in rss.items()))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

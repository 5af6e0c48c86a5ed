"""Loader throughput: our streaming loader against a bare JPEG loop and an OpenVLA-style tf.data RLDS pipeline.

All on the same data and cores, in one run: a bridge_dataset twin (RLDS, 256x256 JPEG) and the
soup the build job (pipelines/build_soup.py) makes from it (224x224 JPEG shards).

(a) bare loop: read every shard's tar members and decode each primary JPEG (Pillow) — the floor;
(b) make_loader with 1 and 2 workers, augmentation off and on (batch 32, eval vs train);
(c) tf.data over the RLDS twin as OpenVLA does it: read episodes, 20-step action chunks,
    decode + Lanczos-resize to 224, normalise actions with q01/q99, batch 32, AUTOTUNE.
Then the resident memory (main + workers) of (b, 2 workers) after each of five passes.

Targets: (b, aug off, 1 worker) >= 0.85 x (a); (b, 2 workers) >= 3 x (c); memory within 10 %.

CPU example (about 3 minutes on 2 cores)::

    python benchmarks/loader_throughput.py --episodes 80 --out benchmarks/out/loader
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
MANIFEST = """name: loader_bench
chunk_length: 20
image_size: [224, 224]
seed: 0
datasets:
  - name: bridge_dataset
    weight: 1.0
    source: {format: rlds, path: "${DATA_ROOT}/bridge_dataset/1.0.0", split: train}
    robot_type: WidowX
    action_space: eef_delta
    control_hz: 5
    standardize: bridge
    images: {primary: observation/image_0}
    proprio: observation/state
    language: language_instruction
"""
BATCH = 32


def prepare(out: Path, episodes: int) -> tuple[Path, Path]:
    """The RLDS twin and the soup built from it (reused when already there)."""
    from flower_data import synth

    twins, soup = out / "twins", out / "soup"
    rlds = twins / "bridge_dataset" / "1.0.0"
    if not rlds.exists():
        synth.write("bridge_dataset", twins, episodes=episodes, seed=0)
    if not (soup / "soup.json").exists():
        (out / "manifest.yaml").write_text(MANIFEST)
        cmd = [
            sys.executable,
            str(REPO / "pipelines" / "build_soup.py"),
            "--manifest",
            str(out / "manifest.yaml"),
            "--data-root",
            str(twins),
            "--output",
            str(soup),
            "--shard-size",
            "500",
            "--num-cpus",
            "2",
        ]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return rlds, soup / "soup.json"


def bare_loop(soup_json: Path) -> tuple[float, int]:
    from flower_data.soup import load_soup

    index = load_soup(soup_json)
    n, t0 = 0, time.perf_counter()
    for url in index.shard_urls("bridge_dataset"):
        with tarfile.open(url, mode="r|") as tf:
            for info in tf:
                f = tf.extractfile(info)
                data = f.read() if f else b""
                if info.name.endswith(".primary.jpg"):
                    np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
                    n += 1
    return n / (time.perf_counter() - t0), n


def rss_tree(pid: int) -> int:
    p = psutil.Process(pid)
    return sum(q.memory_info().rss for q in [p, *p.children(recursive=True)])


def ours(soup_json: Path, workers: int, train: bool, samples: int, passes: int = 1) -> dict[str, Any]:
    from flower_data.streaming import make_loader

    loader = make_loader(str(soup_json), batch_size=BATCH, num_workers=workers, train=train, seed=0)
    it = iter(loader)
    warm = 2 * max(1, workers)  # worker start-up and the first window read are not throughput
    for _ in range(warm):
        next(it)
    per_pass = max(1, samples // BATCH)
    rates, rss = [], []
    for _ in range(passes):
        t0 = time.perf_counter()
        for _ in range(per_pass):
            next(it)
        rates.append(per_pass * BATCH / (time.perf_counter() - t0))
        rss.append(rss_tree(os.getpid()))
    return {"samples_per_s": float(np.median(rates)), "rss_bytes": rss, "skipped": loader.stats()["skipped_total"]}


def tfdata(rlds: Path, soup_json: Path, samples: int) -> float:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    import tensorflow as tf
    import tensorflow_datasets as tfds

    from flower_data.soup import load_soup

    st = load_soup(soup_json).datasets[0].statistics.action
    q01, q99 = tf.constant(st.q01, tf.float32), tf.constant(st.q99, tf.float32)
    mask = tf.constant(st.mask)
    builder = tfds.builder_from_directory(str(rlds))
    decoders = {
        "steps": {"observation": {k: tfds.decode.SkipDecoding() for k in ("image_0", "image_1", "image_2", "image_3")}}
    }
    episodes = builder.as_dataset(split="train", decoders=decoders, shuffle_files=False)

    def traj(ep: dict) -> tf.data.Dataset:  # type: ignore[type-arg]
        steps = ep["steps"].batch(100_000)  # the whole episode as one element (dlimp's trajectory view)
        return steps.map(
            lambda s: {
                "image": s["observation"]["image_0"],
                "action": s["action"],
                "language": s["language_instruction"],
            }
        )

    def chunk(t: dict) -> dict:  # type: ignore[type-arg]
        n = tf.shape(t["action"])[0]
        idx = tf.minimum(tf.range(n)[:, None] + tf.range(20)[None, :], n - 1)
        a = tf.gather(t["action"], idx)
        norm = tf.clip_by_value(2 * (a - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)
        return {"image": t["image"], "action": tf.where(mask, norm, a), "language": t["language"]}

    def frame(f: dict) -> dict:  # type: ignore[type-arg]
        img = tf.io.decode_jpeg(f["image"], channels=3)
        img = tf.image.resize(img, (224, 224), method="lanczos3", antialias=True)
        return {
            "image": tf.cast(tf.clip_by_value(tf.round(img), 0, 255), tf.uint8),
            "action": f["action"],
            "language": f["language"],
        }

    ds = (
        episodes.flat_map(traj)
        .map(chunk, num_parallel_calls=tf.data.AUTOTUNE)
        .unbatch()
        .map(frame, num_parallel_calls=tf.data.AUTOTUNE)
        .repeat()
        .batch(BATCH)
        .prefetch(tf.data.AUTOTUNE)
    )
    it = iter(ds)
    for _ in range(4):
        next(it)
    n = max(1, samples // BATCH)
    t0 = time.perf_counter()
    for _ in range(n):
        next(it)
    return n * BATCH / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=80, help="episodes of the bridge twin (default 80, ~2,400 samples)")
    ap.add_argument("--out", default="benchmarks/out/loader", help="work folder; results.json goes here")
    ap.add_argument("--passes", type=int, default=5, help="passes for the memory check (default 5)")
    ap.add_argument("--tfdata-only", nargs=3, metavar=("RLDS", "SOUP", "SAMPLES"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.tfdata_only:  # run in a child so TensorFlow's threads and memory stay out of our numbers
        rl, sj, n = args.tfdata_only
        print(json.dumps(tfdata(Path(rl), Path(sj), int(n))))
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rlds, soup_json = prepare(out, args.episodes)
    a, total = bare_loop(soup_json)
    res: dict[str, Any] = {"cores": os.cpu_count(), "samples": total, "batch_size": BATCH, "bare_loop": a}
    for w in (1, 2):
        for train in (False, True):
            res[f"ours_w{w}_{'aug' if train else 'noaug'}"] = ours(soup_json, w, train, total)["samples_per_s"]
    mem = ours(soup_json, 2, False, total, passes=args.passes)
    child = subprocess.run(
        [sys.executable, __file__, "--tfdata-only", str(rlds), str(soup_json), str(total)],
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "TF_CPP_MIN_LOG_LEVEL": "3"},
    )
    res["tfdata_openvla"] = float(child.stdout.strip().splitlines()[-1])
    res["rss_mb_per_pass"] = [round(r / 2**20, 1) for r in mem["rss_bytes"]]
    rss = mem["rss_bytes"]
    res["rss_growth"] = max(rss) / rss[0] - 1
    res["ratios"] = {
        "ours_w1_noaug / bare": res["ours_w1_noaug"] / a,
        "ours_w2_noaug / (2 x bare)": res["ours_w2_noaug"] / (2 * a),
        "ours_w2_noaug / tfdata": res["ours_w2_noaug"] / res["tfdata_openvla"],
        "ours_w2_aug / tfdata": res["ours_w2_aug"] / res["tfdata_openvla"],
    }
    print(f"{'pipeline':34s} {'samples/s':>10s}")
    for k in ("bare_loop", "ours_w1_noaug", "ours_w1_aug", "ours_w2_noaug", "ours_w2_aug", "tfdata_openvla"):
        print(f"{k:34s} {res[k]:10.1f}")
    for k, v in res["ratios"].items():
        print(f"{k:34s} {v:10.2f}")
    print(f"{'RSS MB per pass (2 workers)':34s} {res['rss_mb_per_pass']}  growth {100 * res['rss_growth']:.1f} %")
    (out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

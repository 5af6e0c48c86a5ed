"""Soup build to object storage vs to local disk, on the same twin, side by side in one run.

A loopback S3 server (SeaweedFS, the tests' ``tests/helpers/s3.py``) is started; each round builds
the twin once into a fresh local folder and once into a fresh ``s3://`` prefix, in alternating order
(local first in odd rounds, S3 first in even ones), so a change in the machine's load hits both
sides. The clock covers the whole ``run_build``: both passes, shards (uploaded by the tasks
themselves), records, soup.json, statistics, report and plots. Before the first round one untimed
local build warms the process (TensorFlow, the source) and one untimed S3 build the server. Per build: wall seconds, CPU seconds of this
process and of its tasks (with ``--ray``, the workers' task CPU added) and of the S3 server, per sample. The
ratio is local wall / S3 wall (S3 throughput relative to local; target >= 0.9), the median of the
per-round ratios. Every S3 build is checked to equal the local one byte for byte (report.md aside).

    python benchmarks/build_s3.py --episodes 180 --rounds 3 --json benchmarks/out/build_s3.json

The tasks run on a local Ray with all the machine's CPUs, as ``build_soup`` runs them (``--ray N``
for N CPUs; ``--ray 0`` runs them serially in this process, where nothing overlaps a task's uploads
and the ratio shows the store's latency rather than its throughput). The S3 server runs on the
same CPUs as the build, so on a small machine its own CPU time bounds the ratio.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
MANIFEST = """\
name: bench_s3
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


def _server_cpu(pid: int) -> float:
    """CPU seconds (user + system) of the server process ``pid`` and its children that have ended."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return sum(int(fields[i]) for i in (11, 12, 13, 14)) / tick


def _digest(out: str) -> dict[str, str]:
    """name -> sha256 of every file or object under ``out`` except report.md (it holds timings)."""
    from flower_data import fs

    return {
        n: hashlib.sha256(fs.read_bytes(fs.join(out, n))).hexdigest()
        for n in fs.list_files(out, recursive=True)
        if n != "report.md"
    }


def one_build(manifest_path: Path, out: str, executor: Any, server_pid: int, *, in_process: bool) -> dict[str, float]:
    """Wall, CPU (this process; plus the tasks' own where they ran on Ray workers) and S3 server CPU
    seconds of one fresh build into ``out``, its samples and phases."""
    from flower_data.build.driver import run_build
    from flower_data.build.plan import BuildOptions
    from flower_data.manifest import load_manifest

    manifest = load_manifest(manifest_path)
    s0, c0, t0 = _server_cpu(server_pid), time.process_time(), time.perf_counter()
    res = run_build(manifest, BuildOptions(output=out), executor, log=lambda s: None)
    wall, cpu, server = time.perf_counter() - t0, time.process_time() - c0, _server_cpu(server_pid) - s0
    if not in_process:
        cpu += res.task_cpu_seconds
    samples = sum(d.samples for d in res.index.datasets)
    return {"seconds": wall, "cpu_seconds": cpu, "server_cpu_seconds": server, "samples": samples, **res.phase_seconds}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=180, help="episodes of the twin (default 180, ~5,500 images)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of (local, S3) builds (default 3)")
    p.add_argument("--ray", type=int, default=os.cpu_count() or 1, help="local Ray CPUs (default: all; 0: in-process)")
    p.add_argument("--json", default="benchmarks/out/build_s3.json", help="where to write the results")
    args = p.parse_args(argv)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    sys.path.insert(0, str(REPO))
    from flower_data import fs, synth
    from flower_data.build.executors import LocalExecutor
    from tests.helpers.s3 import S3Server

    work = Path(tempfile.mkdtemp(prefix="build_s3_bench_"))
    server = S3Server.start(work / "s3")
    started_ray = False
    try:
        server.make_bucket("flower")
        os.environ.update(server.env())  # the standard variables, as a user's environment holds them
        fs.reset_clients()
        assert server.proc is not None
        twin = synth.write("libero_10_no_noops", work / "twin", args.episodes, 0)
        man = work / "bench.yaml"
        man.write_text(MANIFEST.format(path=twin))
        executor: Any = LocalExecutor()
        if args.ray:
            from flower_data.build.ray_executor import RayExecutor, init_ray

            init_ray("local", num_cpus=args.ray, log=lambda s: None)
            started_ray = True
            executor = RayExecutor()
        # Untimed warm-ups: the process (TensorFlow, the source) and the server (a fresh SeaweedFS
        # allocates its volumes at the first writes, a one-off pause that no long-running store has).
        one_build(man, str(work / "warm"), executor, server.proc.pid, in_process=not args.ray)
        one_build(man, "s3://flower/bench/warm", executor, server.proc.pid, in_process=not args.ray)
        rounds: list[dict[str, Any]] = []
        for r in range(args.rounds):
            local, remote = str(work / f"local{r}"), f"s3://flower/bench/round{r}"
            got: dict[str, Any] = {}
            for side in ("local", "s3") if r % 2 == 0 else ("s3", "local"):
                where = local if side == "local" else remote
                got[side] = one_build(man, where, executor, server.proc.pid, in_process=not args.ray)
            same = _digest(local) == _digest(remote)
            shutil.rmtree(local, ignore_errors=True)
            rounds.append({**got, "identical": same})
            lo, s3 = got["local"], got["s3"]
            print(
                f"round {r + 1}: local {lo['seconds']:.2f} s (CPU {lo['cpu_seconds']:.2f} s), "
                f"s3 {s3['seconds']:.2f} s (CPU {s3['cpu_seconds']:.2f} s + server {s3['server_cpu_seconds']:.2f} s); "
                f"local/s3 {lo['seconds'] / s3['seconds']:.3f}; byte-identical {same}",
                flush=True,
            )
    finally:
        if started_ray:
            from flower_data.build.ray_executor import shutdown_ray

            shutdown_ray()
        server.stop()
        shutil.rmtree(work, ignore_errors=True)
    med = statistics.median
    samples = rounds[0]["local"]["samples"]
    summary: dict[str, Any] = {"episodes": args.episodes, "samples": samples, "rounds": rounds, "cpus": os.cpu_count()}
    for side in ("local", "s3"):
        summary[side] = {
            "seconds": med(x[side]["seconds"] for x in rounds),
            "ms_per_sample": 1e3 * med(x[side]["seconds"] for x in rounds) / samples,
            "cpu_ms_per_sample": 1e3 * med(x[side]["cpu_seconds"] for x in rounds) / samples,
            "server_cpu_ms_per_sample": 1e3 * med(x[side]["server_cpu_seconds"] for x in rounds) / samples,
        }
    per_round = [x["local"]["seconds"] / x["s3"]["seconds"] for x in rounds]
    summary["ratio_local_over_s3"] = med(per_round)
    summary["ratio_per_round"] = per_round
    summary["identical"] = all(x["identical"] for x in rounds)
    where = f"a local Ray of {args.ray} CPUs" if args.ray else "in-process"
    print(f"build to S3 vs local disk: {samples} samples, {args.rounds} rounds, tasks {where}")
    print(f"{'':8s} {'wall s':>8s} {'ms/sample':>10s} {'CPU ms/sample':>14s} {'server CPU ms/sample':>21s}")
    for side in ("local", "s3"):
        s = summary[side]
        print(
            f"{side:8s} {s['seconds']:8.2f} {s['ms_per_sample']:10.3f} {s['cpu_ms_per_sample']:14.3f} "
            f"{s['server_cpu_ms_per_sample']:21.3f}"
        )
    print(
        f"S3 throughput / local (target >= 0.9): {summary['ratio_local_over_s3']:.3f} "
        f"(per round {', '.join(f'{x:.3f}' for x in per_round)}); byte-identical: {summary['identical']}"
    )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0 if summary["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())

"""Build a soup: manifest ──► normalised, action-space-tagged WebDataset shards (a Ray job).

On a cluster (token authentication on; the job inherits RAY_ADDRESS from the job supervisor):

    ray job submit --address http://127.0.0.1:8265 --working-dir . -- \\
        python pipelines/build_soup.py --manifest manifests/demo.yaml --output /data/soups/demo

Without a cluster it starts a local Ray itself (on 127.0.0.1, no dashboard):

    python pipelines/build_soup.py --manifest manifests/demo.yaml --output data/soups/demo --num-cpus 2

Rerunning into the same --output resumes (verified shards are kept). Stages, options and the
report: docs/build_soup.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from flower_data.build import BuildError, BuildOptions
from flower_data.build_driver import run_build
from flower_data.manifest import ManifestError, check_sources, load_manifest


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--manifest", required=True, help="soup manifest (YAML)")
    p.add_argument("--output", required=True, help="soup folder (created; an existing build there is resumed)")
    p.add_argument("--data-root", default=None, help="sets ${DATA_ROOT} in the manifest's paths")
    p.add_argument("--shard-size", type=int, default=2000, help="target samples per shard (default 2000)")
    p.add_argument("--max-episodes-per-task", type=int, default=64, help="largest episode range per task (default 64)")
    p.add_argument("--seed", type=int, default=None, help="seed of the sample order in shards (default: manifest seed)")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality of stored images (default 95)")
    p.add_argument("--strict", action="store_true", help="fail on any skipped episode instead of counting it")
    p.add_argument(
        "--address",
        default=None,
        help="Ray to use: 'local' (start one here), 'auto', host:port or ray://...; "
        "default: RAY_ADDRESS if set (as under ray job submit), else local",
    )
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local Ray (default: all)")
    p.add_argument("--cpus-per-task", type=float, default=1.0, help="CPUs reserved per task (default 1)")
    p.add_argument("--memory-per-task", type=int, default=0, help="MiB of memory reserved per task (default: none)")
    p.add_argument("--max-retries", type=int, default=3, help="retries of a task whose worker died (default 3)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    try:
        # Everything about the manifest is checked before any Ray work.
        manifest = load_manifest(args.manifest, data_root=args.data_root)
        check_sources(manifest)
        options = BuildOptions(
            output=os.path.abspath(args.output),  # printed in full: under a job, cwd is a temporary copy
            shard_size=args.shard_size,
            max_episodes_per_task=args.max_episodes_per_task,
            seed=manifest.seed if args.seed is None else args.seed,
            jpeg_quality=args.jpeg_quality,
            strict=args.strict,
        )
    except (ManifestError, ValueError) as e:
        print(f"build_soup: error: {e}", file=sys.stderr)
        return 2

    from flower_data.ray_build import RayExecutor, init_ray, shutdown_ray

    init_ray(args.address, num_cpus=args.num_cpus)
    executor = RayExecutor(
        cpus_per_task=args.cpus_per_task, memory_per_task=args.memory_per_task << 20, max_retries=args.max_retries
    )
    try:
        result = run_build(manifest, options, executor)
    except BuildError as e:
        print(f"build_soup: error: {e}", file=sys.stderr)
        return 2
    finally:
        shutdown_ray()
    print(f"build_soup: done in {time.perf_counter() - t0:.1f} s")
    print(f"  soup index: {result.soup_path}")
    print(f"  report:     {result.report_path}")
    print(f"  plots:      {result.plots_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

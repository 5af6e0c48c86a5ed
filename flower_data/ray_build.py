"""The thin Ray layer of the soup build: connect to (or start) Ray and run a pass's tasks on it.

Ray is imported here and in ``pipelines/`` only. Tasks are ``flower_data.build`` functions run as
Ray tasks with ``max_retries`` (a worker killed mid-task is retried; tasks are idempotent and write
atomically) and ``retry_exceptions=False`` (an application error fails the job at once, with the
task's message). The shared BuildContext is put in the object store once per pass.

Where Ray runs:

* ``address=None``: ``RAY_ADDRESS`` if set (``ray job submit`` sets it for the entrypoint), else a
  local Ray started here;
* ``"local"``: always a fresh local Ray (listening on 127.0.0.1 only, no dashboard);
* ``"auto"`` or ``host:port`` / ``ray://...``: that cluster.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from flower_data.build import BuildContext

#: Name prefix of the Ray tasks (the worker's process title while running one is ``ray::<name>``).
TASK_PREFIX = "flower_build"


def init_ray(address: str | None, *, num_cpus: int | None = None, log: Callable[[str], None] = print) -> str:
    """Connect to or start Ray; returns a line saying which. Token authentication is left as Ray sets it."""
    target = address if address is not None else os.environ.get("RAY_ADDRESS") or "local"
    if target == "local":
        # On Linux Ray replaces 127.0.0.1 by the node's routable IP and listens there; with this set
        # (read when ray is imported) a local, single-node Ray keeps every server on loopback.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    if target == "local":
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=True, configure_logging=False)
        where = f"started a local Ray ({int(ray.cluster_resources().get('CPU', 0))} CPUs)"
    else:
        if num_cpus is not None:
            log("note: --num-cpus only applies to a local Ray; ignored when joining a cluster")
        ray.init(address=target, configure_logging=False)
        where = f"connected to Ray at {target} ({int(ray.cluster_resources().get('CPU', 0))} CPUs)"
    log(where)
    return where


def shutdown_ray() -> None:
    import ray

    if ray.is_initialized():
        ray.shutdown()


@dataclass(frozen=True, kw_only=True)
class RayExecutor:
    """Runs each item of a pass as one Ray task and yields results as they finish (with a tqdm bar)."""

    cpus_per_task: float = 1.0
    """CPUs Ray reserves per task (a task is single-threaded: decode, resize, encode)."""
    memory_per_task: int = 0
    """Bytes of memory Ray reserves per task (0: no reservation)."""
    max_retries: int = 3
    """Retries of a task whose worker died (system failures only)."""

    def map(
        self, fn: Callable[[BuildContext, Any], dict[str, Any]], ctx: BuildContext, items: Sequence[Any], desc: str
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        import ray
        from tqdm import tqdm

        if not items:
            return
        opts: dict[str, Any] = {
            "num_cpus": self.cpus_per_task,
            "max_retries": self.max_retries,
            "retry_exceptions": False,
            "name": f"{TASK_PREFIX}_{desc}",
        }
        if self.memory_per_task:
            opts["memory"] = self.memory_per_task
        remote = ray.remote(fn).options(**opts)
        ctx_ref = ray.put(ctx)
        refs = [remote.remote(ctx_ref, item) for item in items]
        position = {r: i for i, r in enumerate(refs)}
        pending = list(refs)
        try:
            with tqdm(total=len(refs), desc=desc, unit="task", mininterval=1.0) as bar:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1)
                    for r in done:
                        yield position[r], ray.get(r)
                        bar.update(1)
        finally:
            for r in pending:
                ray.cancel(r)

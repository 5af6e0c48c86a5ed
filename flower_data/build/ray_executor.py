"""The thin Ray layer of the soup build: connect to (or start) Ray and run a pass's tasks on it.

Ray is imported here and in ``pipelines/`` only. Tasks are the build's pass functions run as
Ray tasks with ``max_retries`` (a worker killed mid-task is retried; tasks are idempotent and write
atomically) and ``retry_exceptions=False`` (an application error fails the job at once, with the
task's message). The shared BuildContext is put in the object store once per pass.

Where Ray runs:

* ``address=None``: ``RAY_ADDRESS`` if set (``ray job submit`` sets it for the entrypoint), else a
  local Ray started here;
* ``"local"``: always a fresh local Ray (listening on 127.0.0.1 only, no dashboard);
* ``"auto"`` or ``host:port`` / ``ray://...``: that cluster.

A local Ray started here dies with its driver, even a SIGKILLed one. Ray itself ties its head
processes to the driver (``PR_SET_PDEATHSIG``), but the raylet's agents then linger for about a
minute (they try to report to the dead GCS); so a watchdog process (``_watchdog``), told of the
driver's death by the end of a pipe, SIGKILLs every process of that Ray: those of the driver's
session with a file open in the Ray's own temporary folder. (A watchdog rather than a process
group: the driver's group may hold the user's other processes, such as a ``tee``.)
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # imported lazily: the watchdog process imports this module with the standard library only
    from flower_data.build.plan import BuildContext

#: Name prefix of the Ray tasks (the worker's process title while running one is ``ray::<name>``).
TASK_PREFIX = "flower_build"
#: Prefix of a local Ray's temporary folder (under RAY_TMPDIR, else TMPDIR, else /tmp, as Ray's own).
TEMP_PREFIX = "flower_ray_"
#: Seconds the watchdog goes on killing after the driver's death (processes a dying raylet left).
_WATCH_SECONDS = 20.0
_watchdog_proc: subprocess.Popen[bytes] | None = None


class RayResourceError(ValueError):
    """No node of the Ray has the resources one task asks for: every task would wait forever."""


def resolve_address(address: str | None) -> str:
    """Where ``init_ray`` goes: ``address``, else RAY_ADDRESS, else ``"local"``."""
    return address if address is not None else os.environ.get("RAY_ADDRESS") or "local"


def init_ray(address: str | None, *, num_cpus: int | None = None, log: Callable[[str], None] = print) -> str:
    """Connect to or start Ray; returns a line saying which. Token authentication is left as Ray sets it."""
    target = resolve_address(address)
    if target == "local" and num_cpus is not None and num_cpus < 1:
        raise RayResourceError(f"--num-cpus must be >= 1 for a local Ray, got {num_cpus}: it would run no task")
    if target == "local":
        # On Linux Ray replaces 127.0.0.1 by the node's routable IP and listens there; with this set
        # (read when ray is imported) a local, single-node Ray keeps every server on loopback.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    if target == "local":
        # A fresh temporary folder: it names this Ray's processes for the watchdog, and no other
        # Ray on the machine finds this one through it (Ray's default /tmp/ray is shared).
        base = os.environ.get("RAY_TMPDIR") or os.environ.get("TMPDIR") or "/tmp"
        temp_dir = tempfile.mkdtemp(prefix=TEMP_PREFIX, dir=base)
        _start_watchdog(temp_dir)
        ray.init(
            num_cpus=num_cpus, include_dashboard=False, log_to_driver=True, configure_logging=False, _temp_dir=temp_dir
        )
        where = f"started a local Ray ({int(ray.cluster_resources().get('CPU', 0))} CPUs; logs under {temp_dir})"
    else:
        if num_cpus is not None:
            log("note: --num-cpus only applies to a local Ray; ignored when joining a cluster")
        ray.init(address=target, configure_logging=False)
        where = f"connected to Ray at {target} ({int(ray.cluster_resources().get('CPU', 0))} CPUs)"
    log(where)
    return where


def check_resources(
    cpus_per_task: float, memory_per_task: int = 0, resources: Mapping[str, float] | None = None
) -> None:
    """Fail unless some alive node of the connected Ray has ``cpus_per_task`` CPUs,
    ``memory_per_task`` bytes of memory and the custom ``resources``: Ray would queue a task that
    fits no node forever."""
    import ray

    custom = dict(resources or {})
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if any(
        r.get("CPU", 0) >= cpus_per_task
        and r.get("memory", 0) >= memory_per_task
        and all(r.get(k, 0) >= v for k, v in custom.items())
        for r in nodes
    ):
        return
    if custom and not any(all(r.get(k, 0) >= v for k, v in custom.items()) for r in nodes):
        want = ", ".join(f"{k}={v:g}" for k, v in sorted(custom.items()))
        raise RayResourceError(
            f"no node of the Ray has the custom resources a task asks for (--task-resource {want}; "
            f"{len(nodes)} node(s)): start nodes with ray start --resources, or every task would wait forever"
        )
    cpus = max((r.get("CPU", 0) for r in nodes), default=0)
    mem = max((r.get("memory", 0) for r in nodes), default=0)
    need = f"{cpus_per_task:g} CPUs" + (f" and {memory_per_task >> 20} MiB" if memory_per_task else "")
    raise RayResourceError(
        f"no node of the Ray has the {need} a task asks for (--cpus-per-task, --memory-per-task; the largest "
        f"node has {cpus:g} CPUs, {int(mem) >> 20} MiB, {len(nodes)} node(s)): every task would wait forever"
    )


def _start_watchdog(temp_dir: str) -> None:
    """Start the process that kills the local Ray of ``temp_dir`` once this driver is gone."""
    global _watchdog_proc
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])  # the folder that holds flower_data/
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    code = "from flower_data.build.ray_executor import _watchdog; _watchdog()"
    # Its own session: a Ctrl-C at the terminal does not kill it before it has done its work.
    _watchdog_proc = subprocess.Popen(
        [sys.executable, "-c", code, temp_dir, str(os.getpid()), str(os.getsid(0))],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )


def ray_pids(temp_dir: str, sid: int, exclude: Sequence[int] = ()) -> list[int]:
    """Processes of session ``sid`` with a file open under ``temp_dir`` (a Ray's own logs and
    sockets are there), except ``exclude``."""
    prefix = os.path.realpath(temp_dir) + "/"  # what /proc/<pid>/fd links show
    found: list[int] = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit() or int(entry.name) in exclude:
            continue
        pid = int(entry.name)
        try:
            if os.getsid(pid) != sid:
                continue
            fds = os.listdir(f"/proc/{pid}/fd")
            if any(os.readlink(f"/proc/{pid}/fd/{fd}").startswith(prefix) for fd in fds):
                found.append(pid)
        except OSError:  # gone meanwhile, or not ours to look at
            continue
    return found


def _watchdog() -> None:
    """Main of the watchdog process: argv temp dir, driver pid, driver session. Waits for the end of
    stdin (the driver closed the pipe or died), then SIGKILLs that Ray's processes until none is left."""
    temp_dir, driver, sid = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.stdin.buffer.read()
    deadline = time.monotonic() + _WATCH_SECONDS
    quiet = 0
    while quiet < 3 and time.monotonic() < deadline:
        pids = ray_pids(temp_dir, sid, exclude=(driver, os.getpid()))
        for pid in pids:
            with contextlib.suppress(OSError):  # gone meanwhile
                os.kill(pid, signal.SIGKILL)
        quiet = 0 if pids else quiet + 1
        time.sleep(0.2)


def shutdown_ray() -> None:
    """Stop or leave Ray; a local Ray's watchdog then kills whatever of it is left, and exits."""
    global _watchdog_proc
    import ray

    if ray.is_initialized():
        ray.shutdown()
    if _watchdog_proc is not None:
        proc, _watchdog_proc = _watchdog_proc, None
        assert proc.stdin is not None
        proc.stdin.close()
        try:
            proc.wait(_WATCH_SECONDS + 10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@dataclass(frozen=True, kw_only=True)
class RayExecutor:
    """Runs each item of a pass as one Ray task and yields results as they finish (with a tqdm bar)."""

    cpus_per_task: float = 1.0
    """CPUs Ray reserves per task (a task is single-threaded: decode, resize, encode)."""
    memory_per_task: int = 0
    """Bytes of memory Ray reserves per task (0: no reservation)."""
    max_retries: int = 3
    """Retries of a task whose worker died (system failures only)."""
    resources: Mapping[str, float] = field(default_factory=dict)
    """Custom Ray resources each task asks for (``--task-resource``): which nodes may run the build."""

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
        if self.resources:
            opts["resources"] = dict(self.resources)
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

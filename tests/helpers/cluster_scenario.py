"""The two-node scenario of tests/test_build_s3_cluster.py, run inside a private network namespace.

``unshare -rn python -m tests.helpers.cluster_scenario TWINS WORKDIR`` (the test does this) gives
the scenario a network of its own with only a loopback interface: every server it starts (the S3
server, the Ray head, the second node, their agents) is reachable from nowhere else, and Ray's
worker node, which refuses 127.0.0.1 unless multi-node clusters are enabled and then binds its
servers on every interface, stays on loopback by construction.

Here: bring ``lo`` up; start SeaweedFS; upload the twins; start a Ray head and a second node with
``ray start --address`` (each its own --temp-dir, one CPU and the custom resource
``flower_build``; token authentication on; the AWS variables in their environment only); ``ray
job submit`` the demo build from ``s3://flower/cluster/twins`` to ``s3://flower/cluster/soup``
with ``--task-resource flower_build=1`` from a client without credentials; then print one JSON
line: the job's status and log tail, sha256 of every object of the soup, and the ids of the nodes
that ran write tasks. Everything started is stopped by pid.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tests.helpers.ray_job import submit, wait_for_dashboard
from tests.helpers.s3 import S3Server

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
# Inside the namespace nothing else listens: fixed ports are free.
GCS, DASH = 6379, 8265


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)  # `ray start --block` stops what it started
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)


def _alive_nodes(env: dict[str, str]) -> list[dict[str, Any]]:
    code = (
        "import json, sys, ray; ray.init(address=sys.argv[1], log_to_driver=False, configure_logging=False); "
        "print(json.dumps([n['Resources'] for n in ray.nodes() if n['Alive']]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, f"127.0.0.1:{GCS}"], env=env, capture_output=True, text=True, timeout=120
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    return list(json.loads(out.stdout.strip().splitlines()[-1]))


def main(twins: str, workdir: str, build_args: list[str]) -> dict[str, Any]:
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    work = Path(workdir)
    server = S3Server.start(work / "s3")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        server.make_bucket("flower")
        from pyarrow import fs as pafs

        s3 = server.filesystem()
        pafs.copy_files(twins, "flower/cluster/twins", destination_filesystem=s3)

        token = secrets.token_hex(32)
        env = {k: v for k, v in os.environ.items() if not k.startswith(("AWS_", "RAY_ADDRESS"))}
        env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
        env["RAY_AUTH_TOKEN"] = token
        # A worker node may join only with multi-node clusters enabled; the namespace keeps it on loopback.
        env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "1"
        node_env = {**env, **server.env()}  # the nodes' own credentials, as on a cloud cluster
        common = ["--node-ip-address=127.0.0.1", "--num-cpus", "1", "--resources", '{"flower_build": 1}']
        common += ["--disable-usage-stats", "--block"]
        head_tmp = tempfile.mkdtemp(prefix="rayh", dir="/tmp")  # short: Ray's socket paths have a length limit
        worker_tmp = tempfile.mkdtemp(prefix="rayw", dir="/tmp")
        head = [str(BIN / "ray"), "start", "--head", "--port", str(GCS), "--dashboard-host=127.0.0.1"]
        head += ["--dashboard-port", str(DASH), "--temp-dir", head_tmp, *common]
        logs = open(work / "ray.log", "ab")  # noqa: SIM115  (the children hold it)
        procs.append(subprocess.Popen(head, env=node_env, stdout=logs, stderr=logs, start_new_session=True))
        url = f"http://127.0.0.1:{DASH}"
        wait_for_dashboard(url, token, procs[0], "the Ray head")
        worker = [str(BIN / "ray"), "start", "--address", f"127.0.0.1:{GCS}", "--temp-dir", worker_tmp, *common]
        procs.append(subprocess.Popen(worker, env=node_env, stdout=logs, stderr=logs, start_new_session=True))
        logs.close()
        deadline = time.time() + 120
        while len(nodes := _alive_nodes(env)) < 2:
            if time.time() > deadline or procs[1].poll() is not None:
                raise RuntimeError("the second Ray node did not join")
            time.sleep(2)

        build = ["python", "pipelines/build_soup.py", "--manifest", "manifests/demo.yaml"]
        build += ["--data-root", "s3://flower/cluster/twins", "--output", "s3://flower/cluster/soup"]
        build += ["--task-resource", "flower_build=1", *build_args]
        job = submit(url, build, env=env, timeout=1200)
        log = job.stdout + job.stderr

        code = (
            "import json, sys; from ray.util.state import list_tasks; "
            "ts = list_tasks(address=sys.argv[1], filters=[('name', '=', 'flower_build_write')], detail=True, limit=10000); "
            "print(json.dumps(sorted({t.node_id for t in ts if t.node_id})))"
        )
        tasks = subprocess.run([sys.executable, "-c", code, url], env=env, capture_output=True, text=True, timeout=120)
        write_nodes = json.loads(tasks.stdout.strip().splitlines()[-1]) if tasks.returncode == 0 else None

        objects: dict[str, str] = {}
        report = ""
        secret_found = False
        secret = server.env()["AWS_SECRET_ACCESS_KEY"].encode()
        for info in s3.get_file_info(pafs.FileSelector("flower/cluster/soup", recursive=True, allow_not_found=True)):
            if info.type == pafs.FileType.File:
                with s3.open_input_stream(info.path) as f:
                    data = f.read()
                rel = info.path[len("flower/cluster/soup/") :]
                objects[rel] = hashlib.sha256(data).hexdigest()
                secret_found |= secret in data
                if rel == "report.md":
                    report = data.decode()
        return {
            "returncode": job.returncode,
            "log_tail": log[-6000:],
            "secret_in_log": secret.decode() in log,
            "secret_in_objects": secret_found,
            "nodes": nodes,
            "write_nodes": write_nodes,
            "objects": objects,
            "report": report,
        }
    finally:
        for p in reversed(procs):
            _stop(p)
        server.stop()


if __name__ == "__main__":
    result = main(sys.argv[1], sys.argv[2], sys.argv[3:])
    print("SCENARIO " + json.dumps(result))

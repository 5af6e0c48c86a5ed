"""Talking to a Ray head a test started: wait for its dashboard, submit a job (token auth on)."""

from __future__ import annotations

import subprocess
import sys
import time
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def wait_for_dashboard(url: str, token: str, head: subprocess.Popen[bytes], what: str, timeout: float = 120) -> None:
    """Return once the dashboard at ``url`` answers ``/api/version`` with ``token``; RuntimeError
    naming ``what`` if ``head`` exits first or ``timeout`` seconds pass."""
    deadline = time.time() + timeout
    while True:
        try:
            req = urllib.request.Request(f"{url}/api/version", headers={"Authorization": f"Bearer {token}"})
            urllib.request.urlopen(req, timeout=2).close()
            return
        except OSError:
            if time.time() > deadline or head.poll() is not None:
                raise RuntimeError(f"{what} did not come up") from None
            time.sleep(1)


def submit(url: str, job: Sequence[str], *, env: Mapping[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
    """``ray job submit`` of ``job`` (run in the repository as working dir), repeated while a head
    that just came up refuses it with 'No available agent' (its job agent is not registered yet;
    no job exists then); the last attempt's result."""
    cmd = [str(BIN / "ray"), "job", "submit", "--address", url, "--working-dir", ".", "--", *job]
    for attempt in range(5):
        done = subprocess.run(cmd, cwd=REPO, env=dict(env), capture_output=True, text=True, timeout=timeout)
        if done.returncode == 0 or "No available agent" not in done.stdout + done.stderr or attempt == 4:
            return done
        time.sleep(5)
    raise AssertionError("unreachable")

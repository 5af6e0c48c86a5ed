"""Fixtures shared across test modules: data built once per session (what a single module needs
stays in that module).

    demo_twins      session   the twins of manifests/demo.yaml (DEMO_EPISODES, DEMO_SEED): a --data-root
    cmu_twin        session   cmu_play_fusion as RLDS, 6 episodes in 2 shards (the damage tests' base)
    damaged_cmu     function  a fresh copy of cmu_twin in tmp_path, for a test to damage
    pretrain_soup   session   pretrain_helpers.small_soup(): two datasets on two action spaces, 120 samples
    tiny_policy     session   the debug-preset FlowerPolicy over every built-in space, seed 0, with
                              model_factories.make_statistics(), in eval mode
    s3_server       session   a real S3 server (SeaweedFS) on loopback with bucket ``flower``
    s3_env          function  the AWS variables pointing clients at s3_server (set for the test,
                              filesystem clients reset before and after)

Session data is shared: a test reads it and copies what it changes (``copy.deepcopy(tiny_policy)``,
``damaged_cmu``). Each session fixture checks at teardown that nothing changed it, so a test that
writes into one fails there (an error at the teardown of the last test that used it).
"""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import pytest

from tests.helpers import factories, pretrain_helpers
from tests.helpers.s3 import S3Server

if TYPE_CHECKING:
    from flower_train.model import FlowerPolicy


def _digest(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


T = TypeVar("T")


def _unchanged(root: Path, value: T) -> Iterator[T]:
    """Yield ``value`` (data written under ``root``), then check that every file under ``root`` is
    still what it was."""
    before = _digest(root)
    yield value
    assert _digest(root) == before, f"a test changed the shared fixture data under {root}: copy it first"


@pytest.fixture(scope="session")
def demo_twins(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The synthetic twin of every dataset of manifests/demo.yaml, ``factories.DEMO_EPISODES`` episodes
    at ``factories.DEMO_SEED``: the folder to pass as the manifest's data root."""
    root = tmp_path_factory.mktemp("demo_twins")
    yield from _unchanged(root, factories.write_demo_twins(root))


@pytest.fixture(scope="session")
def cmu_twin(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """cmu_play_fusion as RLDS (``<root>/cmu_play_fusion/0.1.0``): ``factories.CMU_EPISODES`` episodes,
    3 per shard. Read-only: damage ``damaged_cmu``."""
    root = tmp_path_factory.mktemp("cmu_twin")
    yield from _unchanged(root, factories.write_cmu_twin(root))


@pytest.fixture()
def damaged_cmu(cmu_twin: Path, tmp_path: Path) -> Path:
    """A copy of ``cmu_twin`` at ``tmp_path/cmu_play_fusion/0.1.0``, the test's to damage."""
    path = tmp_path / "cmu_play_fusion" / "0.1.0"
    shutil.copytree(cmu_twin, path)
    return path


@pytest.fixture(scope="session")
def pretrain_soup(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """``pretrain_helpers.small_soup()`` (scale 1), what ``--soup`` takes: 120 samples in 5 shards, for
    runs of flower_train.pretrain (which only read it)."""
    root = tmp_path_factory.mktemp("pretrain_soup")
    yield from _unchanged(root, pretrain_helpers.small_soup(root))


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    """SeaweedFS's S3 gateway on free loopback ports with one enforced key pair and the bucket
    ``flower``; stopped by its pid at the end of the session. Tests write under their own prefix."""
    server = S3Server.start(tmp_path_factory.mktemp("s3"))
    try:
        server.make_bucket("flower")
        yield server
    finally:
        server.stop()


@pytest.fixture()
def s3_env(s3_server: S3Server, monkeypatch: pytest.MonkeyPatch) -> Iterator[S3Server]:
    """``s3_server`` with its endpoint and keys in the AWS variables of this process (and so of the
    Ray workers and subprocesses a test starts), as a user's environment would hold them."""
    from flower_data import fs

    for k, v in s3_server.env().items():
        monkeypatch.setenv(k, v)
    fs.reset_clients()
    yield s3_server
    fs.reset_clients()


@pytest.fixture(scope="session")
def tiny_policy() -> Iterator[FlowerPolicy]:
    """The debug-preset FlowerPolicy (under 1M parameters) over every built-in action space, built at
    seed 0 with ``make_statistics()`` and put in eval mode. Shared: deepcopy it to train or change it."""
    import torch

    from flower_train.model import FlowerPolicy
    from flower_train.model.config import model_preset
    from tests.helpers.model_factories import SPACES, make_statistics

    torch.manual_seed(0)
    policy = FlowerPolicy(model_preset("debug"), SPACES, make_statistics()).eval()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    yield policy
    after = policy.state_dict()
    assert after.keys() == before.keys() and all(torch.equal(after[k], before[k]) for k in before), (
        "a test changed the shared tiny_policy's weights: deepcopy it first"
    )
    assert not policy.training, "a test left the shared tiny_policy in train mode"

"""FlowerPolicy.push_to_hub / upload_checkpoint / ``python -m flower_train.model.hub push`` through
huggingface_hub's own client (create_repo, create_branch, upload_folder) to a stand-in hub on
loopback (tests/helpers/hub_server.py: the routes and NDJSON commit that client speaks, every file
sent inline), then downloaded back through huggingface_hub by from_pretrained. What cannot be
tested here: the real hub's side (authentication, LFS/Xet storage of large files, rate limits)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from huggingface_hub import constants

from flower_train.model import FlowerPolicy
from flower_train.model.hub import HubUnavailableError, main, upload_checkpoint
from tests.helpers.hub_server import FakeHub, fake_hub


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture
def hub(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> FakeHub:
    """huggingface_hub online and pointed at an empty stand-in hub (as HF_ENDPOINT would), with an empty cache."""
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    with fake_hub({}) as server:
        monkeypatch.setattr(constants, "ENDPOINT", server.url)
        monkeypatch.setattr(
            constants, "HUGGINGFACE_CO_URL_TEMPLATE", server.url + "/{repo_id}/resolve/{revision}/{filename}"
        )
        yield server


def _same_weights(a: FlowerPolicy, b: FlowerPolicy) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(v, sb[k]) for k, v in sa.items())


def test_push_to_hub_then_from_pretrained(tiny_policy: FlowerPolicy, hub: FakeHub, tmp_path: Path) -> None:
    info = tiny_policy.push_to_hub("some-org/flower-tiny", token="hf_test", private=True, commit_message="first")
    main_head = hub.repos["some-org/flower-tiny"]["main"]
    assert info.commit_url == f"{hub.url}/some-org/flower-tiny/commit/{main_head.commit}"
    assert hub.requests["create_repo"] == 1 and hub.requests["commit"] == 1
    assert set(hub.tokens) == {"Bearer hf_test"}
    saved = tiny_policy.save_pretrained(tmp_path / "local")
    assert main_head.files == _files(saved)  # exactly what save_pretrained writes, byte for byte
    assert {"model.safetensors", "config.json"} <= set(main_head.files)
    loaded = FlowerPolicy.from_pretrained("some-org/flower-tiny")  # downloaded through huggingface_hub
    assert _same_weights(loaded, tiny_policy)
    assert loaded.statistics == tiny_policy.statistics and loaded.dataset_names == tiny_policy.dataset_names
    # A second push to the existing repo: the repo is kept, a new commit made.
    tiny_policy.push_to_hub("some-org/flower-tiny", token="hf_test")
    assert hub.requests["create_repo"] == 2 and hub.requests["commit"] == 2


def test_a_run_export_to_a_branch_with_the_command(tiny_policy: FlowerPolicy, hub: FakeHub, tmp_path: Path) -> None:
    tiny_policy.push_to_hub("some-org/run")
    before = dict(hub.repos["some-org/run"]["main"].files)
    final = tiny_policy.save_pretrained(tmp_path / "final")
    (final / "training.json").write_text(json.dumps({"step": 3, "ema": False}))
    (final / "notes.txt").write_text("not part of a checkpoint")
    (final / "tokenizer" / "old_vocab.txt").write_text("a tokenizer file of an earlier push")
    assert main(["push", str(final), "some-org/run", "--revision", "step-3"]) == 0
    branch = hub.repos["some-org/run"]["step-3"].files
    assert "training.json" in branch and "notes.txt" not in branch and "tokenizer/old_vocab.txt" in branch
    assert hub.repos["some-org/run"]["main"].files == before  # the branch was made for it; main unchanged
    # The next push of that branch lacks the old tokenizer file: it is deleted in the same commit.
    (final / "tokenizer" / "old_vocab.txt").unlink()
    upload_checkpoint(final, "some-org/run", revision="step-3")
    branch = hub.repos["some-org/run"]["step-3"].files
    assert "tokenizer/old_vocab.txt" not in branch
    assert branch == {k: v for k, v in _files(final).items() if k != "notes.txt"}
    assert _same_weights(FlowerPolicy.from_pretrained("some-org/run", revision="step-3"), tiny_policy)


def test_push_refuses_offline_and_non_checkpoints(
    tiny_policy: FlowerPolicy, hub: FakeHub, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(ValueError, match=r"not a FlowerPolicy checkpoint"):
        upload_checkpoint(tmp_path, "some-org/x")
    other = tmp_path / "other"
    other.mkdir()
    (other / "model.safetensors").write_bytes(b"")
    (other / "config.json").write_text('{"format": "something_else"}')
    with pytest.raises(ValueError, match=r"format 'something_else', expected 'flower_policy'"):
        upload_checkpoint(other, "some-org/x")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(HubUnavailableError, match=r"push_to_hub\('some-org/x'\): huggingface_hub is offline"):
        tiny_policy.push_to_hub("some-org/x")
    assert sum(hub.requests.values()) == 0  # nothing was sent

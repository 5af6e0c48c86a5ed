"""FlowerPolicy.push_to_hub / upload_checkpoint without network: huggingface_hub's HfApi.create_repo and
HfApi.upload_folder are replaced by recorders (the upload copies the folder it is handed), so the
test sees exactly what would be sent: the files save_pretrained writes, which from_pretrained loads
back. What cannot be tested here: the hub's side (authentication, the commit itself, a later
download of the pushed repo)."""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path
from typing import Any

import pytest
import torch
from huggingface_hub import HfApi

from flower_train.model import FlowerPolicy
from flower_train.model.hub import HubUnavailableError, main, upload_checkpoint


def _files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


@pytest.fixture
def recorded(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[tuple[str, dict[str, Any]]]:
    """HfApi's two calls recorded (and every socket refused: nothing may reach the network)."""
    calls: list[tuple[str, dict[str, Any]]] = []

    def create_repo(self: HfApi, repo_id: str, **kw: Any) -> str:
        calls.append(("create_repo", {"repo_id": repo_id, "token": self.token, **kw}))
        return f"https://hub.invalid/{repo_id}"

    def upload_folder(self: HfApi, **kw: Any) -> Any:
        kept = tmp_path / "uploaded" / str(len(calls))
        shutil.copytree(kw["folder_path"], kept)  # the caller's folder may be temporary
        calls.append(("upload_folder", {**kw, "kept": kept}))
        return type("CommitInfo", (), {"commit_url": f"https://hub.invalid/{kw['repo_id']}/commit/0"})()

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise OSError("network disabled by the test")

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", False)
    return calls


def test_push_to_hub_uploads_what_save_pretrained_writes(
    tiny_policy: FlowerPolicy, recorded: list[tuple[str, dict[str, Any]]], tmp_path: Path
) -> None:
    info = tiny_policy.push_to_hub("some-org/flower-tiny", token="hf_test", private=True, commit_message="first")
    assert info.commit_url == "https://hub.invalid/some-org/flower-tiny/commit/0"
    (c_name, create), (u_name, upload) = recorded
    assert c_name == "create_repo" and u_name == "upload_folder"
    # exist_ok: a repo that exists is kept (and pushed to)
    assert create == {
        "repo_id": "some-org/flower-tiny",
        "token": "hf_test",
        "repo_type": "model",
        "private": True,
        "exist_ok": True,
    }
    assert upload["repo_id"] == "some-org/flower-tiny" and upload["repo_type"] == "model"
    assert upload["commit_message"] == "first" and upload["delete_patterns"] == ["tokenizer/*"]
    saved = tiny_policy.save_pretrained(tmp_path / "local")
    assert _files(upload["kept"]) == _files(saved)
    assert {"model.safetensors", "config.json"} <= set(_files(saved))
    assert all(f.startswith("tokenizer/") for f in _files(saved) if f not in ("model.safetensors", "config.json"))
    loaded = FlowerPolicy.from_pretrained(upload["kept"])
    state = tiny_policy.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in loaded.state_dict().items())
    assert loaded.statistics == tiny_policy.statistics and loaded.dataset_names == tiny_policy.dataset_names


def test_upload_checkpoint_of_a_run_export(
    tiny_policy: FlowerPolicy, recorded: list[tuple[str, dict[str, Any]]], tmp_path: Path
) -> None:
    final = tiny_policy.save_pretrained(tmp_path / "final")
    (final / "training.json").write_text(json.dumps({"step": 3, "ema": False}))
    (final / "notes.txt").write_text("not part of a checkpoint")
    assert main(["push", str(final), "some-org/run", "--revision", "dev"]) == 0
    upload = recorded[-1][1]
    assert upload["revision"] == "dev" and upload["folder_path"] == str(final)
    assert set(upload["allow_patterns"]) == {"model.safetensors", "config.json", "training.json", "tokenizer/*"}
    assert "notes.txt" not in upload["allow_patterns"]


def test_push_refuses_offline_and_non_checkpoints(
    tiny_policy: FlowerPolicy,
    recorded: list[tuple[str, dict[str, Any]]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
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
    assert recorded == []

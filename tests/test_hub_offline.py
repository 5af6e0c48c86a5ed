"""vlm_weights / tokenizer hub ids without network: a clear error at once that names the setting and
the ways out, and no network attempt (socket connects are made to fail loudly and are counted)."""

from __future__ import annotations

import dataclasses
import socket
from pathlib import Path
from typing import Any

import pytest

from flower_train import pretrain
from flower_train.model import FlowerPolicy
from flower_train.model.config import model_preset
from flower_train.model.hub import HubUnavailableError, resolve_pretrained
from tests.helpers.model_factories import SPACES

HUB_ID = model_preset("flower").vlm_weights


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[Any]:
    """An empty HF_HOME, and every socket connect / name lookup recorded and refused."""
    attempts: list[Any] = []

    def refuse(*args: Any, **kwargs: Any) -> Any:
        attempts.append(args)
        raise OSError("network disabled by the test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    return attempts


@pytest.fixture
def offline(no_network: list[Any], monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return no_network


def _assert_advice(message: str, setting: str, name: str) -> None:
    assert f"{setting}={name!r} is a Hugging Face hub id" in message
    assert f"--set {setting}=/path/to/dir" in message
    assert f"--set {setting}=none" in message


def test_flower_preset_offline_fails_at_once(offline: list[Any]) -> None:
    assert HUB_ID is not None and "/" in HUB_ID
    with pytest.raises(HubUnavailableError) as e:
        FlowerPolicy(model_preset("flower"), SPACES)
    _assert_advice(str(e.value), "model.vlm_weights", HUB_ID)
    assert "offline (HF_HUB_OFFLINE)" in str(e.value)
    assert offline == []


def test_tokenizer_setting_is_named(offline: list[Any]) -> None:
    cfg = dataclasses.replace(model_preset("debug"), tokenizer="some-org/some-tokenizer")
    with pytest.raises(HubUnavailableError) as e:
        FlowerPolicy(cfg, SPACES)
    _assert_advice(str(e.value), "model.tokenizer", "some-org/some-tokenizer")
    assert offline == []


def test_vlm_weights_resolved_before_download(offline: list[Any]) -> None:
    """The tokenizer given, the VLM's hub id is the one checked (build_vlm)."""
    from flower_train.model.vlm import build_tiny_tokenizer

    with pytest.raises(HubUnavailableError, match=r"model\.vlm_weights='florence-community/Florence-2-large'"):
        FlowerPolicy(model_preset("flower"), SPACES, tokenizer=build_tiny_tokenizer())
    assert offline == []


def test_online_without_network_fails_without_retries(no_network: list[Any], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", False)
    with pytest.raises(HubUnavailableError) as e:
        resolve_pretrained("some-org/some-model", setting="model.vlm_weights")
    _assert_advice(str(e.value), "model.vlm_weights", "some-org/some-model")
    assert "cannot be reached" in str(e.value)
    assert 1 <= len(no_network) <= 2  # one metadata request (a lookup, maybe a connect), no retries


def test_pretrain_flower_preset_offline(offline: list[Any], pretrain_soup: Path, tmp_path: Path, capsys) -> None:
    rc = pretrain.main(["--preset", "flower", "--soup", str(pretrain_soup), "--output", str(tmp_path / "run")])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("pretrain: ")
    _assert_advice(err, "model.vlm_weights", HUB_ID or "")
    assert "Traceback" not in err
    assert offline == []


def test_local_directory_stays_as_is(offline: list[Any], tmp_path: Path) -> None:
    assert resolve_pretrained(str(tmp_path), setting="model.vlm_weights") == str(tmp_path)
    with pytest.raises(HubUnavailableError, match=r"model\.vlm_weights='/no/such/dir': no such directory"):
        resolve_pretrained("/no/such/dir", setting="model.vlm_weights")
    assert offline == []


def test_offline_resolves_a_cached_snapshot(offline: list[Any], tmp_path: Path) -> None:
    """A snapshot in huggingface_hub's cache layout (written by hand here: huggingface_hub has no
    offline way to fill its cache) resolves to its directory with no network."""
    repo = tmp_path / "hf_home" / "hub" / "models--some-org--some-model"
    commit = "0123456789abcdef0123456789abcdef01234567"
    snap = repo / "snapshots" / commit
    snap.mkdir(parents=True)
    (snap / "config.json").write_text("{}")
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    assert Path(resolve_pretrained("some-org/some-model", setting="model.vlm_weights")) == snap
    assert offline == []


def _fill_cache(hf_home: Path, repo_id: str, fill: Any) -> Path:
    """huggingface_hub's cache layout for one snapshot, written by hand (no offline API writes it)."""
    repo = hf_home / "hub" / f"models--{repo_id.replace('/', '--')}"
    commit = "89abcdef0123456789abcdef0123456789abcdef"
    snap = repo / "snapshots" / commit
    fill(snap)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    return snap


def test_from_pretrained_hub_id_offline_from_cache(
    offline: list[Any], tiny_policy: FlowerPolicy, tmp_path: Path
) -> None:
    import torch

    snap = _fill_cache(tmp_path / "hf_home", "some-org/flower-tiny", tiny_policy.save_pretrained)
    loaded = FlowerPolicy.from_pretrained("some-org/flower-tiny")
    assert loaded.state_dict().keys() == tiny_policy.state_dict().keys()
    assert all(torch.equal(v, tiny_policy.state_dict()[k]) for k, v in loaded.state_dict().items())
    local = FlowerPolicy.from_pretrained(snap)  # a directory is used as is
    assert local.dataset_names == loaded.dataset_names
    assert offline == []


def test_from_pretrained_hub_id_offline_not_cached(offline: list[Any]) -> None:
    with pytest.raises(HubUnavailableError) as e:
        FlowerPolicy.from_pretrained("some-org/not-cached")
    msg = str(e.value)
    assert msg.startswith(
        "FlowerPolicy.from_pretrained('some-org/not-cached'): 'some-org/not-cached' is a Hugging Face hub id"
    )
    assert "offline (HF_HUB_OFFLINE)" in msg
    with pytest.raises(HubUnavailableError, match=r"from_pretrained\('/no/such/ckpt'\): no such directory"):
        FlowerPolicy.from_pretrained("/no/such/ckpt")
    assert offline == []

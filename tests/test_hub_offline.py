"""vlm_weights / tokenizer hub ids without network: a clear error at once that names the setting and
the ways out, and no network attempt (socket connects are made to fail loudly and are counted). The
cache the offline tests read is filled by huggingface_hub itself, downloading from a stand-in hub on
loopback (tests/helpers/hub_server.py)."""

from __future__ import annotations

import dataclasses
import socket
from pathlib import Path
from typing import Any

import pytest
from huggingface_hub import constants

from flower_train import pretrain
from flower_train.model import FlowerPolicy
from flower_train.model.config import model_preset
from flower_train.model.hub import HubUnavailableError, hub_cache_dir, resolve_pretrained
from tests.helpers.hub_server import FakeHub, fake_hub
from tests.helpers.model_factories import SPACES

HUB_ID = model_preset("flower").vlm_weights


def _cut_network(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every socket connect / name lookup from now on recorded and refused (loopback too)."""
    attempts: list[Any] = []

    def refuse(*args: Any, **kwargs: Any) -> Any:
        attempts.append(args)
        raise OSError("network disabled by the test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    return attempts


def _empty_cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> list[Any]:
    """An empty HF_HOME, and every socket connect / name lookup recorded and refused."""
    _empty_cache(monkeypatch, tmp_path)
    return _cut_network(monkeypatch)


def _online_at(hub: FakeHub, monkeypatch: pytest.MonkeyPatch) -> None:
    """huggingface_hub online and pointed at ``hub``, as ``HF_ENDPOINT`` would point it when it is imported."""
    monkeypatch.setattr(constants, "ENDPOINT", hub.url)
    monkeypatch.setattr(constants, "HUGGINGFACE_CO_URL_TEMPLATE", hub.url + "/{repo_id}/resolve/{revision}/{filename}")
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)


def _offline(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return _cut_network(monkeypatch)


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


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_offline_resolves_a_snapshot_huggingface_hub_downloaded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """huggingface_hub's own snapshot_download fills the cache from a loopback hub; offline, with every
    connection refused, the hub id then resolves to that snapshot."""
    from huggingface_hub import snapshot_download

    repo = tmp_path / "repo"
    (repo / "sub").mkdir(parents=True)
    (repo / "config.json").write_text('{"model_type": "florence2"}')
    (repo / "sub" / "weights.bin").write_bytes(bytes(range(256)) * 40)
    _empty_cache(monkeypatch, tmp_path)
    with fake_hub({"some-org/some-model": repo}) as hub:
        _online_at(hub, monkeypatch)
        snap = Path(snapshot_download("some-org/some-model", cache_dir=hub_cache_dir()))
        assert hub.requests["resolve_get"] == 2
    assert snap.is_relative_to(tmp_path / "hf_home" / "hub")
    assert snap.name == hub.repos["some-org/some-model"]["main"].commit
    attempts = _offline(monkeypatch)
    assert Path(resolve_pretrained("some-org/some-model", setting="model.vlm_weights")) == snap
    assert _files(snap) == _files(repo)
    assert attempts == []


def test_from_pretrained_downloads_a_hub_id_then_loads_it_offline(
    tiny_policy: FlowerPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Online, from_pretrained("org/name") asks the hub once for the repo and has huggingface_hub
    download it into its cache; offline, the same call loads that cache with no connection made."""
    import torch

    ckpt = tiny_policy.save_pretrained(tmp_path / "ckpt")
    _empty_cache(monkeypatch, tmp_path)
    with fake_hub({"some-org/flower-tiny": ckpt}) as hub:
        _online_at(hub, monkeypatch)
        online = FlowerPolicy.from_pretrained("some-org/flower-tiny")
        assert hub.requests["resolve_get"] == len(_files(ckpt))  # every file downloaded once
        again = dict(hub.requests)
        FlowerPolicy.from_pretrained("some-org/flower-tiny")
        assert hub.requests["resolve_get"] == again["resolve_get"]  # the second time, from the cache
    attempts = _offline(monkeypatch)
    loaded = FlowerPolicy.from_pretrained("some-org/flower-tiny")
    assert attempts == []
    want = tiny_policy.state_dict()
    for policy in (online, loaded):
        assert policy.state_dict().keys() == want.keys()
        assert all(torch.equal(v, want[k]) for k, v in policy.state_dict().items())
        assert policy.dataset_names == tiny_policy.dataset_names
    snaps = list((tmp_path / "hf_home" / "hub" / "models--some-org--flower-tiny" / "snapshots").iterdir())
    assert len(snaps) == 1 and _files(snaps[0]) == _files(ckpt)


def test_an_unknown_repo_on_a_reachable_hub_fails_at_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _empty_cache(monkeypatch, tmp_path)
    with fake_hub({}) as hub:
        _online_at(hub, monkeypatch)
        with pytest.raises(HubUnavailableError) as e:
            resolve_pretrained("some-org/not-there", setting="model.vlm_weights")
        assert hub.requests["model_info"] == 1  # one question, no retries
        with pytest.raises(HubUnavailableError, match=r"^FlowerPolicy\.from_pretrained\('some-org/not-there'\): "):
            FlowerPolicy.from_pretrained("some-org/not-there")
    assert "RepositoryNotFoundError" in str(e.value)
    _assert_advice(str(e.value), "model.vlm_weights", "some-org/not-there")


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


def test_from_pretrained_takes_a_revision(
    tiny_policy: FlowerPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A branch pushed with push_to_hub(revision=) loads by its name, or by its commit; offline from the cache."""
    import copy

    import torch

    other = copy.deepcopy(tiny_policy)
    with torch.no_grad():
        next(other.parameters()).add_(1.0)
    main_dir, branch_dir = tiny_policy.save_pretrained(tmp_path / "a"), other.save_pretrained(tmp_path / "b")
    _empty_cache(monkeypatch, tmp_path)
    first = next(n for n, _ in other.named_parameters())
    assert not torch.equal(other.state_dict()[first], tiny_policy.state_dict()[first])
    with fake_hub({"some-org/flower-tiny": {"main": main_dir, "step-1000": branch_dir}}) as hub:
        _online_at(hub, monkeypatch)
        got = FlowerPolicy.from_pretrained("some-org/flower-tiny", revision="step-1000")
        assert torch.equal(got.state_dict()[first], other.state_dict()[first])
        commit = hub.repos["some-org/flower-tiny"]["main"].commit
        assert torch.equal(
            FlowerPolicy.from_pretrained("some-org/flower-tiny", revision=commit).state_dict()[first],
            tiny_policy.state_dict()[first],
        )
        with pytest.raises(HubUnavailableError, match="RevisionNotFoundError"):
            FlowerPolicy.from_pretrained("some-org/flower-tiny", revision="no-such-branch")
    attempts = _offline(monkeypatch)
    again = FlowerPolicy.from_pretrained("some-org/flower-tiny", revision="step-1000")
    assert torch.equal(again.state_dict()[first], other.state_dict()[first]) and attempts == []

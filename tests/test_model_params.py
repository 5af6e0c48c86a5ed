"""Parameter totals of the full preset against the paper's table (meta device, nothing allocated)."""

from __future__ import annotations

import json

import pytest

from flower_train import params
from flower_train.model.config import model_preset
from tests.helpers.model_factories import SPACES


@pytest.fixture(scope="module")
def flower_counts() -> dict[str, int]:
    policy = params.build_meta_policy(model_preset("flower"), SPACES)
    return params.count_parameters(policy)


@pytest.mark.parametrize(
    ("key", "paper"),
    [
        ("total", 947e6),
        ("vit", 360e6),
        ("vlm_encoder", 205e6),
        ("flow_transformer", 339e6),
        ("flow_block", 18.88e6),
        ("global_adaln", 28.3e6),
        ("action_encoders", 3.2e6),
        ("timestep_embedder", 1.3e6),
        ("frequency_embedder", 1.3e6),
    ],
)
def test_flower_preset_matches_paper_within_1_percent(flower_counts, key, paper):
    assert abs(flower_counts[key] - paper) / paper < 0.01, (key, flower_counts[key], paper)


def test_exact_counts_of_the_flow_side(flower_counts):
    # Hand arithmetic for D=1024, 16 heads (Hd=64), SwiGLU 2816, adapter rank 256.
    attn = 4 * 1024 * 1024 + 2 * 64
    block = 2 * attn + 3 * 1024 * 2816 + 3 * 1024 + (1024 * 256 + 256) + (256 * 6144 + 6144)
    assert flower_counts["flow_block"] == block
    assert flower_counts["global_adaln"] == 3 * 1024 * 9 * 1024
    assert flower_counts["cond_proj"] == 1024 * 1024
    assert flower_counts["action_decoders"] == (7 + 8 + 14) * 1025


def test_global_adaln_six_signals_drops_dead_rows():
    policy = params.build_meta_policy(model_preset("flower", global_adaln_signals=6), SPACES)
    assert params.count_parameters(policy)["global_adaln"] == 3 * 1024 * 6 * 1024


def test_debug_preset_is_tiny():
    counts = params.count_parameters(params.build_meta_policy(model_preset("debug"), SPACES))
    assert counts["total"] < 1_000_000
    assert counts["flow_transformer"] < 300_000


def test_cli_json(capsys):
    assert params.main(["--preset", "debug", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["preset"] == "debug" and out["counts"]["total"] > 0


def test_cli_table_names_every_component(capsys):
    assert params.main(["--preset", "flower"]) == 0
    text = capsys.readouterr().out
    for label in (
        "ViT",
        "VLM text encoder",
        "action encoders",
        "action decoders",
        "Global-AdaLN",
        "condition projection",
        "condition norm",
        "timestep embedder",
        "frequency embedder",
        "Flow Transformer",
        "total",
    ):
        assert label in text


@pytest.mark.parametrize("spaces", ["eef_delta", "eef_delta:0"])
def test_cli_bad_action_spaces_is_a_usage_error(capsys, spaces):
    with pytest.raises(SystemExit) as exc:
        params.main(["--preset", "debug", "--action-spaces", spaces])
    assert exc.value.code == 2
    assert "eef_delta" in capsys.readouterr().err

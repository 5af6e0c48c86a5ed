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
    # Hand arithmetic for D=1024, 16 heads (Hd=64), SwiGLU 2816 with its two inner RMSNorms, adapter
    # rank 256, the cross-attention RMSNorm, and the two modulated RMSNorms with one weight per space.
    attn = 4 * 1024 * 1024 + 2 * 64
    swiglu = 3 * 1024 * 2816 + 2 * 2816
    norms = 1024 + 2 * 3 * 1024
    block = 2 * attn + swiglu + norms + (1024 * 256 + 256) + (256 * 6144 + 6144)
    assert flower_counts["flow_block"] == block
    assert flower_counts["per_space_norms"] == 18 * 2 * 3 * 1024
    assert flower_counts["swiglu_inner_norms"] == 18 * 2 * 2816
    assert flower_counts["global_adaln"] == 3 * 1024 * 9 * 1024
    assert flower_counts["cond_proj"] == 1024 * 1024
    assert flower_counts["action_decoders"] == (7 + 8 + 14) * 1025


def test_released_forms_drop_the_paper_norms():
    released = model_preset("flower", block_norms="shared", swiglu_inner_norm=False)
    counts = params.count_parameters(params.build_meta_policy(released, SPACES))
    attn = 4 * 1024 * 1024 + 2 * 64
    block = 2 * attn + 3 * 1024 * 2816 + 3 * 1024 + (1024 * 256 + 256) + (256 * 6144 + 6144)
    assert counts["flow_block"] == block
    assert counts["per_space_norms"] == counts["swiglu_inner_norms"] == 0


def test_two_space_soup_builds_fewer_parameters():
    # The paper's soup has no bimanual data: two spaces, so one controller, encoder, decoder and set of
    # per-space norms fewer than the paper's three-space table.
    three = params.count_parameters(params.build_meta_policy(model_preset("flower"), SPACES))
    two = params.count_parameters(params.build_meta_policy(model_preset("flower"), SPACES[:2]))
    bimanual = 14
    expected = 1024 * 9 * 1024  # Global-AdaLN controller
    expected += bimanual * 1024 + 1024 + 1024 * 1024 + 1024  # encoder MLP
    expected += 1024 * bimanual + bimanual  # decoder
    expected += 18 * 2 * 1024  # one row of each per-space norm
    assert three["total"] - two["total"] == expected
    assert 931e6 < two["total"] < 933e6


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
    assert out["action_spaces"] == "eef_delta:7,joint_pos:8,joint_pos_bimanual:14"
    assert out["run"]["action_spaces"] == "eef_delta:7,joint_pos:8"
    assert out["run"]["counts"]["total"] < out["counts"]["total"]


def test_cli_prints_the_papers_table_and_the_runs(capsys):
    assert params.main(["--preset", "flower"]) == 0
    text = capsys.readouterr().out
    paper, run = text.split("[2] a run's model")
    assert "[1] the paper's table: 3 action spaces eef_delta:7,joint_pos:8,joint_pos_bimanual:14" in paper
    assert "per-space norms (3 spaces)" in paper and "110.6K" in paper and "947.00M" in paper
    assert run.startswith(": 2 action spaces eef_delta:7,joint_pos:8, from the paper's pretraining soup")
    assert "932.30M" in run and "per-space norms (2 spaces)" in run


def test_cli_soup_counts_that_soups_spaces(tmp_path, capsys):
    from tests.helpers.soup_factory import Spec, make_soup

    specs = [
        Spec(name="a", episodes=1, steps=4, shards=1),
        Spec(name="b", episodes=1, steps=4, shards=1, action_space="joint_pos_bimanual"),
    ]
    soup = make_soup(tmp_path, specs, image_size=(8, 8))
    assert params.main(["--preset", "debug", "--soup", str(soup.path)]) == 0
    text = capsys.readouterr().out
    assert f"2 action spaces eef_delta:7,joint_pos_bimanual:14, from {soup.path}" in text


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

"""accelerate's launcher is obeyed: its mixed precision (flag or config file, passed on as
ACCELERATE_MIXED_PRECISION) over the preset's default, and FSDP / DeepSpeed / Megatron-LM launches
(ACCELERATE_USE_FSDP / _DEEPSPEED / _MEGATRON_LM, the names accelerate's launcher sets) refused at
start with a message, as is accelerate's own gradient accumulation."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from flower_train import pretrain
from flower_train.pretrain import check_launcher, resolve_mixed_precision
from flower_train.train_config import ConfigError
from tests.helpers import pretrain_helpers as ph

LAUNCHER = "the launcher (ACCELERATE_MIXED_PRECISION)"


@pytest.mark.parametrize(
    ("precision", "env", "cuda", "want"),
    [
        ("auto", None, False, ("no", "run.precision=auto on CPU")),  # plain python -m / torchrun
        ("auto", None, True, ("bf16", "run.precision=auto on GPU")),
        ("auto", "bf16", False, ("bf16", LAUNCHER)),
        ("auto", "no", True, ("no", LAUNCHER)),  # `accelerate launch` sets "no" when nothing names one
        ("auto", " BF16 ", True, ("bf16", LAUNCHER)),
        ("bf16", "no", False, ("bf16", "run.precision=bf16")),  # an explicit run.precision beats "no"
        ("bf16", "bf16", True, ("bf16", "run.precision=bf16")),
        ("fp32", "no", True, ("no", "run.precision=fp32")),
        ("fp32", None, True, ("no", "run.precision=fp32")),
    ],
)
def test_mixed_precision_precedence(precision: str, env: str | None, cuda: bool, want: tuple[str, str]) -> None:
    environ = {} if env is None else {"ACCELERATE_MIXED_PRECISION": env}
    assert resolve_mixed_precision(precision, environ, cuda=cuda) == want


def test_mixed_precision_refusals() -> None:
    with pytest.raises(ConfigError, match=r"run.precision=fp32 disagrees with the launcher's mixed precision 'bf16'"):
        resolve_mixed_precision("fp32", {"ACCELERATE_MIXED_PRECISION": "bf16"}, cuda=True)
    for mode in ("fp16", "fp8"):
        with pytest.raises(ConfigError, match=rf"mixed precision '{mode}' from the launcher.*supports bf16 or no"):
            resolve_mixed_precision("auto", {"ACCELERATE_MIXED_PRECISION": mode}, cuda=True)


@pytest.mark.parametrize(
    ("var", "name"),
    [
        ("ACCELERATE_USE_FSDP", "FSDP"),
        ("ACCELERATE_USE_DEEPSPEED", "DeepSpeed"),
        ("ACCELERATE_USE_MEGATRON_LM", "Megatron-LM"),
    ],
)
def test_sharded_launches_are_refused(var: str, name: str) -> None:
    check_launcher({var: "false"})  # what a plain config writes
    with pytest.raises(ConfigError) as e:
        check_launcher({var: "true"})
    msg = str(e.value)
    assert f"the launcher asks for {name} ({var}=true" in msg
    assert "two AdamW optimisers" in msg and "per-side gradient clipping" in msg
    assert "accelerate launch --multi_gpu --num_processes N" in msg


def test_accelerate_gradient_accumulation_is_refused() -> None:
    check_launcher({"ACCELERATE_GRADIENT_ACCUMULATION_STEPS": "1"})
    with pytest.raises(ConfigError, match=r"ACCELERATE_GRADIENT_ACCUMULATION_STEPS=4: .*run.global_batch_size"):
        check_launcher({"ACCELERATE_GRADIENT_ACCUMULATION_STEPS": "4"})


def test_pretrain_refuses_deepspeed_env_before_any_work(
    pretrain_soup: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("ACCELERATE_USE_DEEPSPEED", "true")
    run_dir = tmp_path / "run"
    rc = pretrain.main(["--preset", "debug", "--soup", str(pretrain_soup), "--output", str(run_dir)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("pretrain: the launcher asks for DeepSpeed") and "Traceback" not in err
    assert not run_dir.exists()


def _launch(tmp_path: Path, soup: Path, launch: list[str], name: str) -> tuple[int, str, Path]:
    run_dir = tmp_path / name
    args = ph.pretrain_args(soup, run_dir, steps=2, workers=0)
    cmd = [sys.executable, "-m", "accelerate.commands.launch", *launch, "--num_machines", "1"]
    cmd += ["--dynamo_backend", "no", "-m", "flower_train.pretrain", *args]
    env = ph.env() | {"HF_HOME": str(tmp_path / "hf_home")}  # no default accelerate config of the machine's
    proc = subprocess.run(cmd, cwd=ph.REPO, env=env, capture_output=True, text=True, timeout=300)
    return proc.returncode, proc.stdout + proc.stderr, run_dir


def _config_file(tmp_path: Path, mixed: str) -> Path:
    path = tmp_path / f"accelerate_{mixed}.yaml"
    path.write_text(
        "compute_environment: LOCAL_MACHINE\ndistributed_type: 'NO'\n"
        f"mixed_precision: {mixed}\nnum_processes: 1\nuse_cpu: true\n"
    )
    return path


@pytest.mark.slow
def test_launcher_mixed_precision_is_obeyed(pretrain_soup: Path, tmp_path: Path) -> None:
    """On CPU the preset alone would run fp32; the config file's bf16, and the flag over a file's no, win."""
    cases = {
        "file": ["--config_file", str(_config_file(tmp_path, "bf16"))],
        "flag": ["--config_file", str(_config_file(tmp_path, "no")), "--mixed_precision", "bf16"],
    }
    for name, launch in cases.items():
        rc, out, run_dir = _launch(tmp_path, pretrain_soup, launch, name)
        assert rc == 0, out[-3000:]
        assert f"mixed precision bf16 (from {LAUNCHER})" in out
        cfg = json.loads((run_dir / "config.json").read_text())
        assert cfg["mixed_precision"] == {"mode": "bf16", "source": LAUNCHER}
        assert (run_dir / "final" / "model.safetensors").exists()


@pytest.mark.slow
def test_fsdp_launch_is_refused(pretrain_soup: Path, tmp_path: Path) -> None:
    rc, out, run_dir = _launch(tmp_path, pretrain_soup, ["--use_fsdp", "--num_processes", "1"], "fsdp")
    assert rc != 0
    assert "pretrain: the launcher asks for FSDP (ACCELERATE_USE_FSDP=true" in out
    assert not run_dir.exists()

"""deploy/runtime_env.yaml: a runtime environment Ray accepts, installing what the build needs."""

from __future__ import annotations

from pathlib import Path

import tomllib
import yaml

REPO = Path(__file__).resolve().parents[1]


def test_the_runtime_env_is_valid_for_ray_and_installs_the_builds_requirements():
    from ray.runtime_env import RuntimeEnv

    env = yaml.safe_load((REPO / "deploy" / "runtime_env.yaml").read_text())
    RuntimeEnv(**env)  # Ray's own validation of every field
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    want = [*project["dependencies"], *extras["rlds"], *extras["lerobot"]]
    assert sorted(env["pip"]["packages"]) == sorted(want)
    # Nothing secret travels with a job: no credential variables in env_vars.
    assert not any(k.startswith(("AWS_SECRET", "AWS_SESSION", "HF_TOKEN", "GOOGLE_")) for k in env.get("env_vars", {}))
    assert env["working_dir"] == "." and {"data/", "runs/", ".venv/"} <= set(env["excludes"])

"""Training-state checkpoints: atomic, keep-last-K, and exact resume.

Layout of RUN/checkpoints/step-<k:08d>/ (k = optimiser steps done):

    model.safetensors            weights (accelerate save_state, safetensors)
    optimizer.bin, optimizer_1.bin   the two AdamW states (accelerate; torch.save)
    random_states_<r>.pkl        accelerate's per-rank RNG states (torch.save)
    rng_rank<r>.json             our own pickle-free copy of python/numpy/torch RNG states per rank
    loader_rank<r>.json          FlowerLoader.state_dict() of rank r (resumes after its last batch)
    ema.safetensors              EMA weights, only when EMA is on
    meta.json                    step, world size, config digest, file list; written last

All ranks write into RUN/checkpoints/.tmp-step-<k>; once every rank is done the main process writes
meta.json and renames the folder into place, so a folder without the `.tmp-` prefix is complete.
Only then are checkpoints beyond the last K deleted. `latest_checkpoint` skips anything that fails
validation (a half-written temp folder, a folder whose meta.json or files are missing).

Trust: optimizer.bin and random_states_*.pkl are read by accelerate with torch.load. Load
training-state checkpoints only from places you trust. Exported models (RUN/final) are
safetensors + JSON and carry no such risk.

accelerate is never imported here: functions take the `Accelerator` as an argument.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

CHECKPOINTS = "checkpoints"
META = "meta.json"
_NAME = re.compile(r"^step-(\d{8})$")


def checkpoint_name(step: int) -> str:
    """Folder name of the checkpoint after `step` optimiser steps."""
    return f"step-{step:08d}"


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON to a temp name in the same folder, fsync, then rename over `path`."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True, default=_json_default)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON-serialisable in a checkpoint: {type(o).__name__}")


# --- RNG states, pickle-free ---------------------------------------------------------------------


def capture_rng() -> dict[str, Any]:
    """Python, numpy (legacy global), torch CPU and CUDA RNG states as JSON-able lists."""
    version, internal, gauss = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    assert isinstance(keys, np.ndarray), type(keys)
    state: dict[str, Any] = {
        "python": [version, list(internal), gauss],
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state().tolist(),
    }
    if torch.cuda.is_available():
        state["cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng(state: Mapping[str, Any]) -> None:
    """Inverse of `capture_rng`."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])


# --- finding checkpoints -------------------------------------------------------------------------


def read_meta(path: str | Path) -> dict[str, Any] | None:
    """meta.json of a complete checkpoint folder, or None if it is not one (missing/corrupt/incomplete)."""
    path = Path(path)
    if not _NAME.match(path.name):
        return None
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(meta, dict) or not meta.get("complete") or meta.get("step") != int(path.name[5:]):
        return None
    if any(not (path / f).is_file() for f in meta.get("files", [])):
        return None
    return meta


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run, oldest first."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        meta = read_meta(p)
        if meta is not None:
            found.append((int(meta["step"]), p))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint of a run, or None."""
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def resolve_resume(resume: str | None, run_dir: str | Path) -> Path | None:
    """`--resume` value -> checkpoint folder: None/'' = fresh, 'auto' = latest valid (or fresh), else a path."""
    if not resume:
        return None
    if resume == "auto":
        return latest_checkpoint(run_dir)
    path = Path(resume)
    if read_meta(path) is None:
        raise ValueError(
            f"--resume {resume}: not a complete checkpoint folder (expected step-<8 digits>/ with a meta.json "
            f"marked complete and all its files)"
        )
    return path


# --- save / load ---------------------------------------------------------------------------------


def save_checkpoint(
    accelerator: Any,
    run_dir: str | Path,
    *,
    step: int,
    loader_state: Mapping[str, Any],
    keep_last: int,
    extra: Mapping[str, Any] | None = None,
    ema_state: Mapping[str, torch.Tensor] | None = None,
) -> Path:
    """Write the checkpoint after `step` optimiser steps; every rank must call this together."""
    root = Path(run_dir) / CHECKPOINTS
    final = root / checkpoint_name(step)
    tmp = root / f".tmp-{checkpoint_name(step)}"
    rank, world = accelerator.process_index, accelerator.num_processes
    if accelerator.is_main_process:
        root.mkdir(parents=True, exist_ok=True)
        if tmp.exists():  # left by a run killed while saving
            shutil.rmtree(tmp)
        tmp.mkdir()
    accelerator.wait_for_everyone()
    accelerator.save_state(str(tmp), safe_serialization=True)
    write_json_atomic(tmp / f"loader_rank{rank}.json", dict(loader_state))
    write_json_atomic(tmp / f"rng_rank{rank}.json", capture_rng())
    if ema_state is not None and accelerator.is_main_process:
        from safetensors.torch import save_file

        save_file({k: v.detach().cpu().contiguous() for k, v in ema_state.items()}, str(tmp / "ema.safetensors"))
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        files = sorted(p.name for p in tmp.iterdir() if p.is_file() and not p.name.startswith("."))
        expected = {f"loader_rank{r}.json" for r in range(world)} | {f"rng_rank{r}.json" for r in range(world)}
        missing = expected - set(files)
        if missing:
            raise RuntimeError(f"checkpoint {tmp}: ranks did not write {sorted(missing)} (not a shared filesystem?)")
        meta = {"step": step, "world_size": world, "files": files, "time": time.time(), "complete": True}
        meta.update(extra or {})
        write_json_atomic(tmp / META, meta)
        if final.exists():  # the same step saved again (a resumed run ending where it started)
            shutil.rmtree(final)
        os.replace(tmp, final)
        _fsync_dir(root)
        for _, old in list_checkpoints(run_dir)[:-keep_last]:
            shutil.rmtree(old, ignore_errors=True)
    accelerator.wait_for_everyone()
    return final


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_checkpoint(accelerator: Any, path: str | Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Load weights and optimiser states into the prepared objects; returns (meta, loader_state, rng_state).

    The RNG state is returned, not applied: the caller restores it after creating the loader's
    iterator, so that whatever that consumes does not shift the random stream of the next step.
    """
    path = Path(path)
    meta = read_meta(path)
    if meta is None:
        raise ValueError(f"{path}: not a complete checkpoint")
    world, rank = accelerator.num_processes, accelerator.process_index
    if meta["world_size"] != world:
        raise ValueError(
            f"{path}: written by {meta['world_size']} processes, resuming with {world}; the loader state is per "
            f"rank, so resume with --num_processes {meta['world_size']} (or start a new run from {path}/model.safetensors)"
        )
    accelerator.load_state(str(path))
    loader_state = json.loads((path / f"loader_rank{rank}.json").read_text())
    rng_state = json.loads((path / f"rng_rank{rank}.json").read_text())
    return meta, loader_state, rng_state


def load_ema(path: str | Path) -> dict[str, torch.Tensor] | None:
    """EMA weights of a checkpoint, or None if it has none."""
    f = Path(path) / "ema.safetensors"
    if not f.is_file():
        return None
    from safetensors.torch import load_file

    return load_file(str(f))

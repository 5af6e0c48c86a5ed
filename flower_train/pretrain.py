"""Pretrain FLOWER on a soup with accelerate: two AdamW optimisers, the paper's schedules, exact resume.

    python -m flower_train.pretrain --preset debug --soup data/demo/soup/soup.json --output runs/demo --max-steps 300
    accelerate launch -m flower_train.pretrain --preset flower --soup SOUP.json --output RUN [--set key=value ...]
    accelerate launch --multi_gpu --num_processes 2 -m flower_train.pretrain ...   # also on CPU (gloo)
    ... --resume auto        # continue from RUN's newest checkpoint that verifies (fresh start if none)

Writes RUN/config.json (the resolved config), RUN/metrics.jsonl (flower_train/metrics.py),
RUN/tensorboard/, RUN/checkpoints/step-<k>/ (flower_train/checkpoint.py), RUN/final/ (the model's
save_pretrained, with the soup's statistics and action spaces) and RUN/plots/training.png.

One optimiser step = grad_accum micro-batches of run.batch_size per process. The learning rate of
step k comes from `schedule.lr_at(k, ...)` and is written into the param groups before the update:
it is the same for any number of processes. accelerate is imported in this module only.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from flower_train.checkpoint import (
    CheckpointError,
    list_checkpoints,
    load_checkpoint,
    load_ema,
    resolve_resume,
    restore_rng,
    save_checkpoint,
    write_json_atomic,
)
from flower_train.metrics import PLOT, MetricsWriter, plot_metrics, read_metrics, truncate_metrics
from flower_train.schedule import build_optimizers, lr_at, set_lr
from flower_train.train_config import ConfigError, TrainConfig, apply_overrides, config_diff, to_dict, train_preset

# Keys that may change between a run and its resumption without breaking exactness of what follows.
RESUMABLE_CHANGES = {"run.max_steps", "run.keep_last", "run.save_every", "run.log_every", "run.tensorboard", "run.plot"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m flower_train.pretrain", description=__doc__.split("\n")[0])
    p.add_argument("--preset", required=True, choices=["debug", "flower"], help="model + optimisation + run preset")
    p.add_argument("--soup", required=True, help="soup.json (local path or http(s) URL)")
    p.add_argument("--output", required=True, help="run folder RUN")
    p.add_argument("--max-steps", type=int, help="shortcut for --set run.max_steps=N")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    p.add_argument(
        "--resume", help="'auto' (newest checkpoint in RUN that verifies, or start fresh) or a checkpoint folder"
    )
    return p.parse_args(argv)


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    """Preset, then --set overrides in order, then --max-steps."""
    cfg = apply_overrides(train_preset(args.preset), args.set)
    if args.max_steps is not None:
        cfg = apply_overrides(cfg, [f"run.max_steps={args.max_steps}"])
    return cfg


# --- accelerate --------------------------------------------------------------------------------


def make_accelerator(cfg: TrainConfig, run_dir: Path) -> Any:
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, ProjectConfiguration

    cuda = torch.cuda.is_available()
    precision = cfg.run.precision
    mixed = {"auto": "bf16" if cuda else "no", "bf16": "bf16", "fp32": "no"}[precision]
    return Accelerator(
        # Without a GPU, cpu=True is what makes accelerate join the launcher's process group (gloo);
        # otherwise each process of `accelerate launch --multi_gpu` would believe it is alone.
        cpu=not cuda,
        mixed_precision=mixed,
        log_with="tensorboard" if cfg.run.tensorboard else None,
        project_config=ProjectConfiguration(project_dir=str(run_dir), logging_dir=str(run_dir)),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=cfg.run.find_unused_parameters)],
        step_scheduler_with_optimizer=False,
    )


def check_world_size(num_processes: int, env: Mapping[str, str] | None = None) -> None:
    """Fail loudly when the processes that joined are not what the launcher started."""
    env = os.environ if env is None else env
    if "WORLD_SIZE" in env:
        expected = int(env["WORLD_SIZE"])
        if expected != num_processes:
            raise SystemExit(
                f"pretrain: the launcher started WORLD_SIZE={expected} processes but accelerate sees "
                f"{num_processes}; each process would train alone on the same data. Launch with "
                f"`accelerate launch --multi_gpu --num_processes N` or `torchrun --nproc_per_node N`."
            )
    elif env.get("ACCELERATE_USE_CPU", "").lower() == "true" and "MASTER_ADDR" in env and num_processes == 1:
        # accelerate's simple launcher sets MASTER_ADDR only when asked for >1 processes, yet starts one
        # (its multi-CPU mode needs mpirun).
        raise SystemExit(
            "pretrain: `accelerate launch --cpu --num_processes N` starts only one process without mpirun; "
            "use `accelerate launch --multi_gpu --num_processes N` (works on CPU, gloo) or torchrun."
        )


# --- helpers -----------------------------------------------------------------------------------


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v.to(device, non_blocking=True)
        elif isinstance(v, Mapping):
            out[k] = to_device(v, device)
        else:
            out[k] = v
    return out


class EMA:
    """Exponential moving average of the trainable weights, in fp32."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        self.params = {n: p for n, p in model.named_parameters() if p.requires_grad}
        self.shadow = {n: p.detach().float().clone() for n, p in self.params.items()}

    @torch.no_grad()
    def update(self) -> None:
        names = list(self.params)
        shadow = [self.shadow[n] for n in names]
        torch._foreach_mul_(shadow, self.decay)
        torch._foreach_add_(shadow, [self.params[n].detach().float() for n in names], alpha=1.0 - self.decay)

    @contextlib.contextmanager
    def swapped_in(self):
        """Temporarily put the EMA weights into the model (for export)."""
        saved = {n: p.detach().clone() for n, p in self.params.items()}
        with torch.no_grad():
            for n, p in self.params.items():
                p.copy_(self.shadow[n].to(p.dtype))
        try:
            yield
        finally:
            with torch.no_grad():
                for n, p in self.params.items():
                    p.copy_(saved[n])


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v if isinstance(v, int | float | str | bool) else str(v)
    return out


def _check_resume_config(run_dir: Path, cfg_dict: dict[str, Any], max_steps_dependent: bool) -> None:
    saved_path = run_dir / "config.json"
    if not saved_path.exists():
        return
    saved = json.loads(saved_path.read_text())
    diff = config_diff({k: saved.get(k) for k in ("model", "optim", "run")}, cfg_dict)
    bad = [k for k in diff if k not in RESUMABLE_CHANGES]
    if bad:
        raise ConfigError(
            f"{saved_path}: resuming with a different config ({', '.join(bad)}); use the same preset and "
            f"--set values, or a new --output"
        )
    if "run.max_steps" in diff and max_steps_dependent:
        warnings.warn(
            "run.max_steps changed on resume and a schedule follows max_steps (total_steps None): "
            "the learning rates of the remaining steps change",
            stacklevel=2,
        )


def _say(message: str) -> None:
    print(f"pretrain: {message}", file=sys.stderr, flush=True)


def _resolve_resume(acc: Any, resume: str | None, run_dir: Path) -> Path | None:
    """The main process picks and verifies the checkpoint (hashing its files once) and tells the others,
    so that every rank resumes from the same folder or every rank stops with the same error."""
    from accelerate.utils import broadcast_object_list

    answer: list[Any] = [None]
    failure: BaseException | None = None
    if acc.is_main_process:
        try:
            path = resolve_resume(resume, run_dir, log=_say)
            answer = [("ok", None if path is None else str(path))]
            if path is not None:
                _say(f"resuming from {path}")
        except CheckpointError as e:
            answer = [("bad", (str(e.path), e.problem))]
        except Exception as e:  # e.g. an unreadable folder: the other ranks must not wait forever
            failure, answer = e, [("failed", f"{type(e).__name__}: {e}")]
    broadcast_object_list(answer)
    kind, value = answer[0]
    if failure is not None:
        raise failure
    if kind == "bad":
        raise CheckpointError(*value)
    if kind == "failed":
        raise RuntimeError(f"the main process failed to resolve --resume {resume}: {value}")
    return None if value is None else Path(value)


# --- training ----------------------------------------------------------------------------------


def train(cfg: TrainConfig, *, preset: str, soup_path: str, run_dir: Path, resume: str | None) -> dict[str, Any]:
    """Run (or continue) one pretraining run; returns a summary (final step, last loss, paths)."""
    from accelerate.utils import set_seed
    from tqdm.auto import tqdm

    from flower_data.soup import load_soup
    from flower_data.streaming import make_loader
    from flower_train.model.flower import FlowerPolicy

    run_dir.mkdir(parents=True, exist_ok=True)
    acc = make_accelerator(cfg, run_dir)
    check_world_size(acc.num_processes)
    rank, world, main = acc.process_index, acc.num_processes, acc.is_main_process
    run, optim = cfg.run, cfg.optim
    max_steps = run.max_steps

    soup = load_soup(soup_path)
    if soup.chunk_length != cfg.model.chunk_length:
        # The soup fixes H; the exported model must sample chunks of the length it was trained on.
        if main:
            print(f"pretrain: model.chunk_length {cfg.model.chunk_length} -> {soup.chunk_length} (the soup's)")
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, chunk_length=soup.chunk_length))
    cfg_dict = to_dict(cfg)

    ckpt = _resolve_resume(acc, resume, run_dir)
    if resume is None and ((run_dir / "metrics.jsonl").exists() or list_checkpoints(run_dir)):
        raise ConfigError(f"{run_dir} already holds a run; continue it with --resume auto or pick a new --output")
    if ckpt is not None:
        _check_resume_config(
            run_dir, cfg_dict, optim.flow.schedule.total_steps is None or optim.vlm.schedule.total_steps is None
        )
    if main:
        record = {"preset": preset, "soup": soup_path, "world_size": world, **cfg_dict}
        write_json_atomic(run_dir / "config.json", record)

    dataset_names = [d.name for d in soup.datasets]
    space_names = [s.name for s in soup.action_spaces]

    set_seed(run.seed)  # identical initial weights on every rank
    model = FlowerPolicy(
        cfg.model,
        [s.to_dict() for s in soup.action_spaces],
        {d.name: d.statistics.to_dict() for d in soup.datasets},
        dataset_names=dataset_names,
    )
    skip = model.no_weight_decay_names()
    model.to(acc.device)
    opt_flow, opt_vlm = build_optimizers(
        model.named_flow_parameters(),
        model.named_vlm_parameters(),
        lambda n, p: n in skip,
        optim,
        max_steps,
        fused=acc.device.type == "cuda",
    )
    flow_params, vlm_params = model.flow_parameters(), model.vlm_parameters()
    model, opt_flow, opt_vlm = acc.prepare(model, opt_flow, opt_vlm)
    ema = EMA(acc.unwrap_model(model), optim.ema_decay) if optim.ema_decay is not None else None
    set_seed(run.seed, device_specific=True)  # distinct flow noise and dropout per rank

    dev = acc.device
    loader_kwargs: dict[str, Any] = {"batch_size": run.batch_size, "rank": rank, "world_size": world}
    loader_kwargs |= {"num_workers": run.num_workers, "seed": run.seed, "train": True, "cache_dir": run.cache_dir}
    loader_kwargs["pin_memory"] = dev.type == "cuda"
    if run.shuffle_buffer is not None:
        loader_kwargs["shuffle_buffer"] = run.shuffle_buffer
    loader = make_loader(soup, views=cfg.model.image_views, **loader_kwargs)

    step, rng_state = 0, None
    if ckpt is not None:
        try:
            meta, loader_state, rng_state = load_checkpoint(acc, ckpt, verify=False)  # verified above
        except RuntimeError as e:
            if "Error(s) in loading state_dict" not in str(e):
                raise
            raise ConfigError(
                f"{ckpt}: its weights do not fit the model built from {soup_path} (action spaces "
                f"{space_names}); resume with the soup the run was started with, or use a new --output\n"
                f"{str(e).splitlines()[0]}"
            ) from e
        loader.load_state_dict(loader_state)
        step = int(meta["step"])
        if ema is not None:
            saved = load_ema(ckpt)
            if saved is None:
                raise ValueError(f"{ckpt}: EMA is on but the checkpoint has no ema.safetensors")
            ema.shadow = {n: saved[n].to(acc.device) for n in ema.shadow}
    if resume is not None and main:  # drop what a killed run logged after its last checkpoint (all of it if none)
        truncate_metrics(run_dir, step)
    keys_file = None
    if run.debug_keys:
        (run_dir / "debug").mkdir(exist_ok=True)
        keys_path = run_dir / "debug" / f"keys_rank{rank}.jsonl"
        if keys_path.exists():
            kept = [ln for ln in keys_path.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
            keys_path.write_text("".join(ln + "\n" for ln in kept))
        keys_file = open(keys_path, "a")  # noqa: SIM115 (kept open for the whole run)

    if run.tensorboard:
        acc.init_trackers("tensorboard", config=_flat(cfg_dict))
    metrics = MetricsWriter(run_dir, enabled=main)
    batches = iter(loader)
    if rng_state is not None:
        # After iter(): a DataLoader draws its worker seed from the global RNG when its iterator starts.
        restore_rng(rng_state)

    model.train()
    n_ds, n_sp = len(dataset_names), len(space_names)
    clip_flow = optim.flow.grad_clip if optim.flow.grad_clip is not None else math.inf
    clip_vlm = optim.vlm.grad_clip if optim.vlm.grad_clip is not None else math.inf

    def fresh_window() -> dict[str, Any]:
        z = torch.zeros
        return {"loss": z((), dtype=torch.float64, device=dev), "micro": 0, "steps": 0, "skipped": 0,
                "ds_sum": z(n_ds, dtype=torch.float64, device=dev), "ds_cnt": z(n_ds, dtype=torch.float64, device=dev),
                "sp_sum": z(n_sp, dtype=torch.float64, device=dev), "sp_cnt": z(n_sp, dtype=torch.float64, device=dev),
                "gn_flow": 0.0, "gn_vlm": 0.0, "wait": 0.0, "time": 0.0}  # fmt: skip

    win = fresh_window()
    last_saved = step if ckpt is not None else -1
    last_loss = float("nan")
    bar = tqdm(total=max_steps, initial=step, disable=not main, desc="pretrain", dynamic_ncols=True)
    while step < max_steps:
        t0 = time.perf_counter()
        lr_f, lr_v = lr_at(step, optim.flow, max_steps), lr_at(step, optim.vlm, max_steps)
        set_lr(opt_flow, lr_f)
        set_lr(opt_vlm, lr_v)
        for micro in range(optim.grad_accum):
            tw = time.perf_counter()
            batch = next(batches)
            win["wait"] += time.perf_counter() - tw
            batch = to_device(batch, dev)
            sync = micro == optim.grad_accum - 1
            with contextlib.nullcontext() if sync else acc.no_sync(model):
                out = model(batch)
                acc.backward(out["loss"] / optim.grad_accum)
            per = out["loss_per_sample"].detach().double()
            if keys_file is not None:
                # Keys are "<dataset>/<episode>_<step>" (the loader's), unique across the soup.
                record = {"step": step + 1, "micro": micro, "loss": float(out["loss"].detach()), "keys": batch["key"]}
                keys_file.write(json.dumps(record) + "\n")
            win["loss"] += out["loss"].detach().double()
            win["micro"] += 1
            win["ds_sum"].index_add_(0, batch["dataset"], per)
            win["ds_cnt"].index_add_(0, batch["dataset"], torch.ones_like(per))
            win["sp_sum"].index_add_(0, batch["action_space"], per)
            win["sp_cnt"].index_add_(0, batch["action_space"], torch.ones_like(per))
        gn_f = float(acc.clip_grad_norm_(flow_params, clip_flow))
        gn_v = float(acc.clip_grad_norm_(vlm_params, clip_vlm))
        if math.isfinite(gn_f) and math.isfinite(gn_v):
            opt_flow.step()
            opt_vlm.step()
            if ema is not None:
                ema.update()
        else:
            win["skipped"] += 1
            warnings.warn(f"step {step + 1}: non-finite gradient norm (flow {gn_f}, vlm {gn_v}); update skipped",
                          stacklevel=1)  # fmt: skip
        opt_flow.zero_grad(set_to_none=True)
        opt_vlm.zero_grad(set_to_none=True)
        step += 1
        win["steps"] += 1
        win["gn_flow"] += gn_f
        win["gn_vlm"] += gn_v
        win["time"] += time.perf_counter() - t0
        bar.update(1)

        if step % run.log_every == 0 or step == max_steps:
            sums = torch.cat([win["loss"].reshape(1), torch.tensor([float(win["micro"])], dtype=torch.float64,
                              device=dev), win["ds_sum"], win["ds_cnt"], win["sp_sum"], win["sp_cnt"]])  # fmt: skip
            sums = acc.reduce(sums, reduction="sum")
            loss = float(sums[0] / sums[1])
            ds_sum, ds_cnt = sums[2 : 2 + n_ds], sums[2 + n_ds : 2 + 2 * n_ds]
            sp_sum, sp_cnt = sums[2 + 2 * n_ds : 2 + 2 * n_ds + n_sp], sums[2 + 2 * n_ds + n_sp :]
            record = {
                "step": step,
                "loss": loss,
                "loss_dataset": {n: float(ds_sum[i] / ds_cnt[i]) for i, n in enumerate(dataset_names) if ds_cnt[i]},
                "loss_action_space": {n: float(sp_sum[i] / sp_cnt[i]) for i, n in enumerate(space_names) if sp_cnt[i]},
                "lr_flow": lr_f,
                "lr_vlm": lr_v,
                "grad_norm_flow": win["gn_flow"] / win["steps"],
                "grad_norm_vlm": win["gn_vlm"] / win["steps"],
                "samples_per_s": win["steps"] * optim.grad_accum * run.batch_size * world / max(win["time"], 1e-9),
                "data_wait": win["wait"] / max(win["time"], 1e-9),
                "step_time": win["time"] / win["steps"],
                "skipped_steps": win["skipped"],
                "time": time.time(),
            }
            last_loss = loss
            metrics.write(record)
            if keys_file is not None:
                keys_file.flush()
            if run.tensorboard:
                acc.log({k: v for k, v in _flat(record).items() if isinstance(v, int | float)}, step=step)
            bar.set_postfix(loss=f"{loss:.4f}", lr_flow=f"{lr_f:.2e}", wait=f"{record['data_wait']:.0%}")
            win = fresh_window()

        if step % run.save_every == 0 or step == max_steps:
            save_checkpoint(acc, run_dir, step=step, loader_state=loader.state_dict(), keep_last=run.keep_last,
                            extra={"preset": preset, "soup": soup_path},
                            ema_state=ema.shadow if ema is not None else None)  # fmt: skip
            last_saved = step
    bar.close()
    if keys_file is not None:
        keys_file.close()
    if last_saved != step:  # resumed at max_steps: nothing ran, but leave a checkpoint for the final step
        save_checkpoint(acc, run_dir, step=step, loader_state=loader.state_dict(), keep_last=run.keep_last)

    final = run_dir / "final"
    if main:
        tmp = run_dir / ".tmp-final"
        shutil.rmtree(tmp, ignore_errors=True)
        policy = acc.unwrap_model(model)
        with ema.swapped_in() if ema is not None else contextlib.nullcontext():
            policy.save_pretrained(tmp)
        write_json_atomic(tmp / "training.json", {"step": step, "ema": ema is not None, "run": str(run_dir)})
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        metrics.close()
        if run.plot:
            records = read_metrics(run_dir)
            if records:
                plot_metrics(records, run_dir / PLOT, title=f"{preset} on {soup.name}")
    acc.wait_for_everyone()
    acc.end_training()
    return {"step": step, "loss": last_loss, "final": str(final), "metrics": str(run_dir / "metrics.jsonl")}


def main(argv: list[str] | None = None) -> int:
    from flower_data.soup import SoupFormatError

    args = parse_args(argv)
    try:
        cfg = resolve_config(args)
        summary = train(cfg, preset=args.preset, soup_path=args.soup, run_dir=Path(args.output), resume=args.resume)
    except ConfigError as e:
        print(f"pretrain: {e}", file=sys.stderr)
        return 2
    except SoupFormatError as e:  # a soup that is missing, unreachable or malformed: the user's to fix
        print(f"pretrain: error: {e}", file=sys.stderr)
        return 2
    except CheckpointError as e:  # --resume to a checkpoint that does not verify, or auto with none that does
        print(f"pretrain: error: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())

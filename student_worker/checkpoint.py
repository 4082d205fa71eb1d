"""Atomic training checkpoints: write everything into a temporary folder, then one rename.

A checkpoint folder `OUT/step_000120/` holds

    model/              the student in Hugging Face format (+ its processor), or the LoRA adapter
    optimizer.pt        AdamW state (full, unsharded, also under FSDP)
    scheduler.pt        the LR scheduler's state
    rng_rank{r}.pt      python / numpy / torch / cuda RNG states of rank r
    trainer_state.json  step, data position, world size, the objective's and the collapse guard's
                        state (the automatic tau, the guard's history), when it was saved (for people)
    config.yaml         the run's TrainConfig, the launch command in its header

and `OUT/latest` names the newest one. A folder without the final rename never looks like a
checkpoint (`.tmp-` prefix, no `trainer_state.json` at its final path), so a kill during a save
leaves the previous checkpoint intact. The folder must be on a file system every rank sees (all
ranks write their RNG state into it).

Every `*.pt` file holds only tensors and plain containers, and is read back with
`torch.load(weights_only=True)`: no pickle of arbitrary objects.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from student_worker import distributed as dist_utils

STATE_FILE = "trainer_state.json"
LATEST = "latest"


class CheckpointError(RuntimeError):
    pass


def step_dir(out: str | Path, step: int) -> Path:
    return Path(out) / f"step_{step:06d}"


# ---------------------------------------------------------------------------------------------
# RNG
# ---------------------------------------------------------------------------------------------


def rng_state() -> dict:
    """This process's RNG states as tensors and plain lists (weights_only-loadable)."""
    version, mt, gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    state = {
        "python": [version, list(mt), gauss],
        "numpy": [np_name, np_keys.tolist(), int(np_pos), int(np_has_gauss), float(np_gauss)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    version, mt, gauss = state["python"]
    random.setstate((version, tuple(mt), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------------------------
# Save
# ---------------------------------------------------------------------------------------------


def _full_state(model, optimizer, fsdp: bool):
    """(model state dict or None, optimizer state dict) gathered in full on rank 0.

    DDP and single process: every rank holds the full state; the model is saved with its own
    `save_pretrained`. FSDP: a collective gather (every rank must call this), offloaded to CPU.
    """
    if not fsdp:
        return None, optimizer.state_dict()
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    return get_model_state_dict(model, options=options), get_optimizer_state_dict(model, optimizer, options=options)


def save_checkpoint(
    out: str | Path,
    step: int,
    *,
    model,
    optimizer,
    scheduler,
    trainer_state: dict,
    config,
    processor=None,
    fsdp: bool = False,
    keep_last: int = 0,
    command: list[str] | None = None,
) -> Path:
    """Write checkpoint `step` atomically; call on every rank. Returns the final folder.

    model: the unwrapped model (HF or peft; under FSDP the fully_shard-ed module itself).
    """
    info = dist_utils.info()
    out = Path(out)
    final = step_dir(out, step)
    tmp = out / f".tmp-{final.name}"
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)  # left by a save that was killed
        tmp.mkdir()
    dist_utils.barrier()

    model_sd, optim_sd = _full_state(model, optimizer, fsdp)  # collective under FSDP
    torch.save(rng_state(), tmp / f"rng_rank{info.rank}.pt")
    if info.is_main:
        save_kwargs = {"state_dict": model_sd} if model_sd is not None else {}
        model.save_pretrained(tmp / "model", **save_kwargs)
        if processor is not None:
            processor.save_pretrained(tmp / "model")
        torch.save(optim_sd, tmp / "optimizer.pt")
        torch.save(scheduler.state_dict(), tmp / "scheduler.pt")
        config.save(tmp / "config.yaml", command)
        state = {**trainer_state, "step": step, "world_size": info.world_size, "saved_at": time.time()}
        (tmp / STATE_FILE).write_text(json.dumps(state, indent=2) + "\n")
    dist_utils.barrier()  # every rank's RNG file is in

    if info.is_main:
        if final.exists():  # the same step saved twice (e.g. SIGTERM right after a periodic save)
            old = out / f".old-{final.name}"
            shutil.rmtree(old, ignore_errors=True)
            final.rename(old)
            shutil.rmtree(old)
        tmp.rename(final)  # the commit point
        latest_tmp = out / f".{LATEST}.tmp"
        latest_tmp.write_text(final.name + "\n")
        os.replace(latest_tmp, out / LATEST)
        _prune(out, keep_last, keep=final)
    dist_utils.barrier()
    return final


def list_checkpoints(out: str | Path) -> list[Path]:
    """Committed checkpoints under `out`, oldest first."""
    out = Path(out)
    if not out.is_dir():
        return []
    return sorted(p for p in out.glob("step_*") if (p / STATE_FILE).is_file())


def _prune(out: Path, keep_last: int, keep: Path) -> None:
    if keep_last <= 0:
        return
    for old in list_checkpoints(out)[:-keep_last]:
        if old != keep:
            shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# Load
# ---------------------------------------------------------------------------------------------


def resolve(path: str | Path) -> Path:
    """A checkpoint folder, or an out folder (then its `latest`, else its newest checkpoint)."""
    path = Path(path)
    if (path / STATE_FILE).is_file():
        return path
    if (path / LATEST).is_file():
        named = path / (path / LATEST).read_text().strip()
        if (named / STATE_FILE).is_file():
            return named
    found = list_checkpoints(path)
    if found:
        return found[-1]
    raise CheckpointError(f"--resume {path}: no checkpoint there (expected {STATE_FILE}, or step_* folders with one)")


def read_trainer_state(ckpt: str | Path) -> dict:
    return json.loads((Path(ckpt) / STATE_FILE).read_text())


def load_training_state(ckpt: str | Path, *, model, optimizer, scheduler, fsdp: bool = False) -> dict:
    """Optimizer, scheduler and this rank's RNG from `ckpt` (the weights are loaded with the
    model, from `ckpt/model`). Returns the trainer state (step, data position, ...)."""
    ckpt = Path(ckpt)
    info = dist_utils.info()
    state = read_trainer_state(ckpt)
    optim_sd = torch.load(ckpt / "optimizer.pt", weights_only=True, map_location="cpu")
    if fsdp:
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        set_optimizer_state_dict(model, optimizer, optim_sd, options=StateDictOptions(full_state_dict=True, strict=False))
    else:
        optimizer.load_state_dict(optim_sd)
    scheduler.load_state_dict(torch.load(ckpt / "scheduler.pt", weights_only=True))
    rng_file = ckpt / f"rng_rank{info.rank}.pt"
    if state.get("world_size") != info.world_size or not rng_file.is_file():
        dist_utils.print0(f"note: {ckpt} was written by {state.get('world_size')} ranks, resuming on {info.world_size}: "
                          "RNG streams restart from the seed (rollouts stay reproducible, being seeded per prompt)")
    else:
        set_rng_state(torch.load(rng_file, weights_only=True))
    return state

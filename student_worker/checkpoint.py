"""Atomic training checkpoints: write everything into a temporary folder, then one rename.

A checkpoint folder `OUT/step_000120/` holds

    model/              the student in Hugging Face format (+ its processor), or the LoRA adapter
    optimizer.pt        AdamW state (full, unsharded, also under FSDP)
    scheduler.pt        the LR scheduler's state
    rng_rank{r}.pt      python / numpy / torch / cuda RNG states of rank r
    trainer_state.json  step, data position, world size, the objective's and the collapse guard's
                        state (the automatic tau, the guard's history), when it was saved (for people)
    config.yaml         the run's TrainConfig, the launch command in its header
    manifest.json       the sha256 and size of every other file, written last (temp file, rename)

and `OUT/latest` names the newest one. A folder without the final rename never looks like a
checkpoint (`.tmp-` prefix, no `trainer_state.json` at its final path), so a kill during a save
leaves the previous checkpoint intact. The folder must be on a file system every rank sees (all
ranks write their RNG state into it).

The manifest guards against what the rename cannot: a node lost mid-write to a network disk, a
file cut short or flipped later. `resolve` verifies it before a resume and, when `latest` fails,
falls back to the newest older checkpoint that passes, with a warning naming the bad file. A
checkpoint whose trainer state says it has a manifest but has none is partial, and skipped; one
written before manifests existed resumes unverified, with a note. Hashing reads every file once
more (about a second per GB), at each save and once per resume.

A save that fails with an OSError (disk full, a lost mount) removes its temp folder, leaves the
previous checkpoint and `latest` as they were, and raises `SaveError` on every rank, which says so.

Every `*.pt` file holds only tensors and plain containers, and is read back with
`torch.load(weights_only=True)`: no pickle of arbitrary objects.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from student_worker import distributed as dist_utils

STATE_FILE = "trainer_state.json"
MANIFEST = "manifest.json"
LATEST = "latest"
MERGED = "merged"  # a LoRA checkpoint's whole student, adapters merged (`_write_merged`)


class CheckpointError(RuntimeError):
    pass


class SaveError(CheckpointError):
    """A checkpoint could not be written; the message names the previous one, left intact."""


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
    previous = _latest_name(out)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)  # left by a save that was killed
        tmp.mkdir()
    dist_utils.barrier()

    model_sd, optim_sd = _full_state(model, optimizer, fsdp)  # collective under FSDP
    # 1. every rank's files into the temp folder; the ranks agree on success before the commit
    error = None
    try:
        _write_files(tmp, info, model, model_sd, optim_sd, scheduler, trainer_state, config, processor, command, step)
    except OSError as e:
        error = e
    failed = _any_rank(error is not None)  # also the barrier: every rank's RNG file is in
    if not failed:
        # 2. on the main rank: the manifest last, then the commit (the folder's rename, `latest`)
        try:
            if info.is_main:
                _commit(out, tmp, final)
        except OSError as e:
            error = e
        failed = _any_rank(error is not None)
    if failed:
        if info.is_main:
            shutil.rmtree(tmp, ignore_errors=True)  # frees the space the failed write took
        kept = f"the previous checkpoint {out / previous} is intact and `latest` still names it" if previous else "there is no earlier checkpoint"
        raise SaveError(f"saving the checkpoint of step {step} into {out} failed ({error or 'on another rank'}); {kept}")
    if info.is_main:
        _prune(out, keep_last, keep=final)
    dist_utils.barrier()
    return final


def _any_rank(flag: bool) -> bool:
    """Whether `flag` holds on any rank (a collective: every rank calls it)."""
    return dist_utils.all_reduce([1.0 if flag else 0.0], op="max")[0] > 0


def _write_files(tmp: Path, info, model, model_sd, optim_sd, scheduler, trainer_state, config, processor, command, step) -> None:
    torch.save(rng_state(), tmp / f"rng_rank{info.rank}.pt")
    if info.is_main:
        save_kwargs = {"state_dict": model_sd} if model_sd is not None else {}
        model.save_pretrained(tmp / "model", **save_kwargs)
        if processor is not None:
            processor.save_pretrained(tmp / "model")
        if hasattr(model, "peft_config") and model_sd is None:
            _write_merged(tmp / MERGED, model, processor)
        torch.save(optim_sd, tmp / "optimizer.pt")
        torch.save(scheduler.state_dict(), tmp / "scheduler.pt")
        config.save(tmp / "config.yaml", command)
        # "manifest" tells a resume that a missing manifest means a partial checkpoint, not an old one
        state = {**trainer_state, "step": step, "world_size": info.world_size, "saved_at": time.time(), "manifest": MANIFEST}
        (tmp / STATE_FILE).write_text(json.dumps(state, indent=2) + "\n")


def _write_merged(folder: Path, model, processor) -> None:
    """A LoRA checkpoint's `model/` holds the adapter only (what a resume reads), which neither
    `LLM(DIR)` nor `sopd student serve` loads; `merged/` is the whole student, each base weight
    plus its adapter's update, under the Hugging Face names: a model folder vLLM serves as it is."""
    from student_worker.student import hf_weights

    model.get_base_model().save_pretrained(folder, state_dict=dict(hf_weights(model)))
    if processor is not None:
        processor.save_pretrained(folder)


def _commit(out: Path, tmp: Path, final: Path) -> None:
    """Main rank, once every rank's files are in: the manifest, the rename, `latest`."""
    write_manifest(tmp)
    if final.exists():  # the same step saved twice (e.g. SIGTERM right after a periodic save)
        old = out / f".old-{final.name}"
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
        shutil.rmtree(old)
    tmp.rename(final)  # the commit point
    latest_tmp = out / f".{LATEST}.tmp"
    latest_tmp.write_text(final.name + "\n")
    os.replace(latest_tmp, out / LATEST)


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
# Manifest
# ---------------------------------------------------------------------------------------------


def _sha256(path: Path, sync: bool = False) -> str:
    """sync: also flush the file to disk (at save: the bytes hashed are the bytes committed)."""
    digest = hashlib.sha256()  # (hashlib.file_digest is Python 3.11+; the package supports 3.10)
    with path.open("rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
        if sync:
            os.fsync(fh.fileno())
    return digest.hexdigest()


def write_manifest(folder: Path) -> None:
    """`folder/manifest.json`: {"files": {relative path: {"sha256", "bytes"}}}, via a temp file."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith(MANIFEST))
    entries = {p.relative_to(folder).as_posix(): {"sha256": _sha256(p, sync=True), "bytes": p.stat().st_size} for p in files}
    tmp = folder / f"{MANIFEST}.tmp"
    with tmp.open("w") as fh:
        json.dump({"files": entries}, fh, indent=1)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, folder / MANIFEST)


_verified: dict[Path, tuple[int, int] | None] = {}
"""Checkpoints that passed `verify` in this process -> their manifest's (mtime_ns, size), None
for one without a manifest: the CLI resolves a checkpoint for its config, the recipe again for
its state, and hashing tens of GB once is enough."""


def verify(ckpt: str | Path) -> None:
    """Raise CheckpointError naming the first file that does not match `ckpt`'s manifest (or the
    missing manifest of a checkpoint that should have one). A checkpoint from before manifests
    passes with a note."""
    ckpt = Path(ckpt).resolve()
    path = ckpt / MANIFEST
    seen = (path.stat().st_mtime_ns, path.stat().st_size) if path.is_file() else None
    if ckpt in _verified and _verified[ckpt] == seen:
        return
    try:
        wants_manifest = read_trainer_state(ckpt).get("manifest") is not None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{ckpt / STATE_FILE} is unreadable ({e})") from None
    if seen is None:
        if wants_manifest:
            raise CheckpointError(f"{path} is missing: a partial checkpoint")
        dist_utils.print0(f"note: {ckpt} has no {MANIFEST} (written before checkpoints were verified): resuming it unverified")
    else:
        try:
            entries = json.loads(path.read_text())["files"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"{path} is unreadable ({e})") from None
        for name, want in entries.items():
            file = ckpt / name
            if not file.is_file():
                raise CheckpointError(f"{file} is missing")
            if file.stat().st_size != want["bytes"] or _sha256(file) != want["sha256"]:
                raise CheckpointError(f"{file} does not match its sha256 in {MANIFEST}")
    _verified[ckpt] = seen


# ---------------------------------------------------------------------------------------------
# Load
# ---------------------------------------------------------------------------------------------


def resolve(path: str | Path) -> Path:
    """The verified checkpoint to resume from. `path` is a checkpoint folder (used as is, or
    CheckpointError) or an out folder: its `latest`, or when that fails its manifest the newest
    older checkpoint that passes (a warning names each bad file); without `latest`, the newest
    checkpoint that passes."""
    path = Path(path)
    if (path / STATE_FILE).is_file():
        verify(path)
        return path
    found = list_checkpoints(path)
    if not found:
        raise CheckpointError(f"--resume {path}: no checkpoint there (expected {STATE_FILE}, or step_* folders with one)")
    latest = _latest_name(path)
    if latest is not None and (path / latest) in found:
        # newer folders than `latest` are from a run that went back to an earlier checkpoint
        found = found[: found.index(path / latest) + 1]
    for ckpt in reversed(found):
        try:
            verify(ckpt)
            return ckpt
        except CheckpointError as e:
            dist_utils.print0(f"warning: skipping checkpoint {ckpt}: {e}", file=sys.stderr)
    raise CheckpointError(f"--resume {path}: none of its {len(found)} checkpoint(s) passes its manifest check (see the warnings)")


def _latest_name(out: Path) -> str | None:
    """The folder name `out/latest` holds, or None."""
    try:
        return (Path(out) / LATEST).read_text().strip() or None
    except OSError:
        return None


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

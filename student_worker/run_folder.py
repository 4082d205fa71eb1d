"""What a run folder (`--out`) holds, and when a training run may start in one.

A run's own files: `metrics.jsonl`, `curves.png`, `eval_answers.json`, the `step_*` checkpoints,
`latest`, and what an interrupted save leaves (`.tmp-step_*`, `.old-step_*`, `.latest.tmp`).
Anything else in the folder (a README, the launch script, a data copy) is never touched.

The rule, so a typo cannot destroy a run and a restarted job needs no hand edit:

- a folder that holds a run (a `metrics.jsonl` or a `step_*` checkpoint) is continued only from
  one of its own checkpoints (`--resume OUT`, `--resume OUT/step_N`, `--resume auto`);
  anything else refuses (exit 2), naming `--resume` and `--overwrite`;
- `--overwrite` deletes the run's own files first and starts afresh (and may start from another
  run's checkpoint, never from one of the folder's own: it would delete it);
- `--resume auto` continues the run in `--out` when it has a checkpoint, and otherwise starts it
  (clearing what an attempt that never saved a checkpoint left). When none of its checkpoints
  passes its manifest, it refuses rather than start again silently.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from student_worker import checkpoint
from student_worker import distributed as dist_utils

AUTO = "auto"
RUN_FILES = ("metrics.jsonl", "curves.png", "eval_answers.json", checkpoint.LATEST, f".{checkpoint.LATEST}.tmp")
RUN_FOLDERS = ("step_*", ".tmp-step_*", ".old-step_*")


class RunFolderError(ValueError):
    """Training would mix with or destroy the run already in `--out`; the message says what to pass."""


def resume_point(resume: str | None, out: str | Path | None) -> Path | None:
    """The verified checkpoint a run resumes from (`checkpoint.resolve`), or None to start afresh.

    resume: None, `auto` (the run in `out`, if it has a checkpoint), or a run or checkpoint folder.
    """
    if not resume:
        return None
    if resume == AUTO:
        if not out:
            raise RunFolderError("--resume auto continues the run in --out: give --out")
        if not checkpoint.list_checkpoints(out):
            return None
        resume = out
    return checkpoint.resolve(resume)


def run_files(out: str | Path) -> list[Path]:
    """The run's own files and folders present in `out` (see the module docstring)."""
    out = Path(out)
    if not out.is_dir():
        return []
    found = [out / name for name in RUN_FILES if (out / name).exists()]
    return found + sorted(p for pattern in RUN_FOLDERS for p in out.glob(pattern) if p.is_dir())


def holds_run(out: str | Path) -> bool:
    out = Path(out)
    return (out / "metrics.jsonl").exists() or any(p.is_dir() for p in out.glob("step_*"))


def prepare(out: str | Path, *, resume: str | None, ckpt: Path | None, overwrite: bool) -> None:
    """Apply the rule before anything is written; every rank calls it, the main rank deletes.

    resume: the `--resume` value given (`auto` may have found no checkpoint: ckpt None).
    ckpt: the checkpoint this run resumes from, or None.
    """
    out = Path(out)
    own = ckpt is not None and ckpt.resolve().parent == out.resolve()
    if overwrite and resume == AUTO:
        raise RunFolderError("--overwrite and --resume auto contradict each other: pass one of them")
    if overwrite and own:
        raise RunFolderError(f"--overwrite would delete {ckpt}, the checkpoint --resume names: pass one of them")
    if own:
        return
    fresh_auto = resume == AUTO and ckpt is None
    if holds_run(out) and not (overwrite or fresh_auto):
        source = f" from {ckpt}" if ckpt is not None else ""
        raise RunFolderError(
            f"--out {out} already holds a run ({', '.join(p.name for p in run_files(out)[:4])}, ...); starting a run{source} "
            f"there would mix with it. Pass --resume {out} (or --resume auto) to continue it, or --overwrite to delete "
            "its metrics and checkpoints and start afresh, or choose another --out")
    stale = run_files(out)
    if (overwrite or fresh_auto) and stale and dist_utils.info().is_main:
        why = "--overwrite" if overwrite else "--resume auto found no checkpoint"
        dist_utils.print0(f"{why}: deleting {len(stale)} file(s) of the previous run in {out} ({', '.join(p.name for p in stale[:4])}"
                          f"{', ...' if len(stale) > 4 else ''}) and starting afresh")
        for path in stale:
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
    dist_utils.barrier()

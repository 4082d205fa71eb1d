"""Experiment trackers (`--report-to`): send each metrics.jsonl row to TensorBoard, W&B or trackio.

One job: the rows `MetricsLogger` writes go, unchanged in value, to the trackers named in
`report_to`, each figure under the stable name `TRACKER_NAMES` gives it (train rows under
`train/`, held-out rows under `eval/`). Only rank 0 reports (it alone has a `MetricsLogger`).
The trackers are optional packages: `require` imports them at start-up, before any model
loads, and a missing one is a ConfigError (exit 2) that says what to install.

- tensorboard: `torch.utils.tensorboard.SummaryWriter` into OUT/tensorboard/RUN_NAME. On resume
  it purges the events past the resumed step (a killed run may have logged steps after its last
  checkpoint), and a new run into the same folder purges them all, as metrics.jsonl is cut back,
  so every step appears once.
- wandb, trackio: `init(project, name, config)`, `log(figures, step=step)`, `finish()`; the project
  is $WANDB_PROJECT / $TRACKIO_PROJECT, else "sopd". A resumed run is a new run of the same name
  whose steps continue from the checkpoint's.
"""

from __future__ import annotations

import importlib
import math
import os
from pathlib import Path

from student_worker.config import ConfigError, TrainConfig

TRACKER_NAMES: dict[str, str] = {
    # train rows (`StepTotals.report` and the trainer's own figures)
    "loss": "train/loss",
    "sft_loss": "train/sft_loss",
    "selected_frac": "train/selected_frac",
    "n_selected": "train/n_selected",
    "n_tokens": "train/n_tokens",
    "tau": "train/tau",
    "teacher_entropy": "train/teacher_entropy",
    "student_nll": "train/student_nll",
    "skd_replaced_frac": "train/skd_replaced_frac",
    "skd_calls_per_answer": "train/skd_calls_per_answer",
    "answer_len": "train/answer_len",
    "sampled_frac": "train/sampled_frac",
    "repetition": "train/repetition",
    "truncated": "train/truncated",
    "teacher_ms": "train/teacher_ms",
    "teacher_wait_ms": "train/teacher_wait_ms",
    "rollout_ms": "train/rollout_ms",
    "rollout_logprob_gap": "train/rollout_logprob_gap",
    "sync_ms": "train/sync_ms",
    "teacher_live": "train/teacher_live",
    "teacher_stored": "train/teacher_stored",
    "step_ms": "train/step_ms",
    "cpu_ms": "train/cpu_ms",
    "tokens_per_s": "train/tokens_per_s",
    "lr": "train/lr",
    "grad_norm": "train/grad_norm",
    "epoch": "train/epoch",
    # held-out rows (`HeldOut.measure`, `task_eval.task_figures`)
    "eval_loss": "eval/loss",
    "task_accuracy": "eval/task_accuracy",
    "task_macro_f1": "eval/task_macro_f1",
    "task_per_cos": "eval/task_per_cos",
    "task_rea_cos": "eval/task_rea_cos",
    "task_unparseable": "eval/task_unparseable",
    "task_n": "eval/task_n",
}
"""metrics.jsonl row key -> the figure's name in every tracker; defined once, documented in README."""

NOT_TRACKED = frozenset({"kind", "step", "collapse", "collapsed", "stop"})
"""Row keys that are not figures: the row's identity, the collapse guard's reasons and flags."""

PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "trackio": "trackio"}
"""Tracker -> the pip package it needs (tensorboard is also the `sopd[tensorboard]` extra)."""


def require(trackers: list[str]) -> dict:
    """Import each tracker's module now; ConfigError naming the pip package for a missing one."""
    modules = {}
    for name in trackers:
        try:
            modules[name] = importlib.import_module("torch.utils.tensorboard" if name == "tensorboard" else name)
        except ImportError as e:
            raise ConfigError(f"report_to: {name} is not installed ({e}): pip install {PACKAGES[name]}, "
                              f"or leave {name} out of --report-to") from None
    return modules


def figures(row: dict) -> dict[str, float]:
    """A row's figures under their tracker names; None (not measured, or not finite) is left out."""
    out = {}
    for key, value in row.items():
        if key in TRACKER_NAMES and isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            out[TRACKER_NAMES[key]] = value
    return out


class Trackers:
    """The run's open trackers; `log(row)` sends one metrics.jsonl row to each."""

    def __init__(self, cfg: TrainConfig, out: str | Path, *, start_step: int = 0):
        self.runs = []
        for name, module in require(cfg.trackers).items():
            if name == "tensorboard":
                # purge_step: TensorBoard drops the earlier events from that step on: a killed run's
                # past the resumed step, all of them for a new run into the same folder (as metrics.jsonl)
                writer = module.SummaryWriter(str(Path(out) / "tensorboard" / cfg.effective_run_name),
                                              purge_step=start_step + 1 if start_step else 0)
                self.runs.append(_TensorBoard(writer))
            else:  # wandb and trackio share one API
                project = os.environ.get(f"{name.upper()}_PROJECT", "sopd")
                try:
                    module.init(project=project, name=cfg.effective_run_name, config=cfg.to_dict())
                except Exception as e:  # theirs to raise (no login, no network): one line, exit 2
                    raise ConfigError(f"report_to: {name}.init failed: {type(e).__name__}: {e}; fix its setup (wandb: "
                                      f"`wandb login`, or WANDB_MODE=offline) or leave {name} out of --report-to") from None
                self.runs.append(_RunAPI(module))

    def log(self, row: dict) -> None:
        scalars = figures(row)
        if scalars:
            for run in self.runs:
                run.log(scalars, int(row["step"]))

    def close(self) -> None:
        for run in self.runs:
            run.close()


class _TensorBoard:
    def __init__(self, writer):
        self.writer = writer

    def log(self, scalars: dict, step: int) -> None:
        for name, value in scalars.items():
            self.writer.add_scalar(name, value, step)
        self.writer.flush()  # a step's figures are on disk before the next step (a kill keeps them)

    def close(self) -> None:
        self.writer.close()


class _RunAPI:
    """wandb's and trackio's module-level API: log(dict, step=), finish()."""

    def __init__(self, module):
        self.module = module

    def log(self, scalars: dict, step: int) -> None:
        self.module.log(scalars, step=step)

    def close(self) -> None:
        self.module.finish()

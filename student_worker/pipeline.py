"""Rollouts one micro-batch ahead (`--pipeline`): while the trainer runs micro-batch i (its
forward, the teacher's join, its backward), a worker thread generates the rollouts of micro-batch
i+1 and sends their teacher requests.

Why this changes the step's time and nothing else:

- the same weights: the optimizer steps only after a step's last micro-batch, and the last one
  is never followed by the next step's rollouts (that would be one step off-policy);
- the same samples: rollouts are seeded per prompt with their own generators
  (`rollout.rollout_seed`, `models.sampling.RowSampler`), not from a global stream, and one worker
  calls `produce` in order, so the data order and every sample are those of the sequential path;
- the same numbers: generation runs under `torch.no_grad` and only reads the weights; the main
  thread's backward writes `.grad`, never a weight. (HF's Qwen-VL models cache `rope_deltas` on the
  module; generation and a training forward each recompute it before reading it, so the two
  threads do not read each other's: `tests/test_student_train.py` compares the two paths.)

When the rollouts may not run ahead (`blocker`), the step runs them in line, as before:

- FSDP: generation gathers the sharded weights (collectives), which must not interleave with the
  main thread's;
- dropout (LoRA's included): `generate` switches the whole module to eval mode, under the main
  thread's training forward;
- skd: its rollouts wait on the teacher themselves, draft by draft.

CPU threads: the worker thread gets torch's process default, the trainer's intra-op count, so
generation runs the very kernels it runs in line; on a small CPU give each process one thread
(OMP_NUM_THREADS=1, README "Threads") rather than two teams per core.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Generic, TypeVar

import torch

from student_worker.config import TrainConfig
from student_worker.rollout import has_dropout

T = TypeVar("T")


def blocker(cfg: TrainConfig, model: torch.nn.Module, *, fsdp: bool) -> str | None:
    """Why this run's rollouts cannot run ahead of the loss (see the module docstring); None: they can."""
    if fsdp:
        return "FSDP gathers the weights for generation, on the same process group as the backward"
    if cfg.method == "skd":
        return "skd's rollouts wait on the teacher draft by draft"
    if has_dropout(model):
        return "the student has dropout, and generation switches it to eval mode"
    return None


class RolloutAhead:
    """One worker thread, reused by every step; `micro_batches` is the only way in.

    enabled=False: `micro_batches` calls `produce` in line, on the caller's thread.
    """

    def __init__(self, enabled: bool):
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rollout") if enabled else None

    @classmethod
    def for_run(cls, cfg: TrainConfig, model: torch.nn.Module, *, fsdp: bool, say: Callable[[str], None]) -> "RolloutAhead":
        """`--pipeline` as the run allows it; `say` is told when it cannot be honoured, and why."""
        reason = blocker(cfg, model, fsdp=fsdp) if cfg.pipeline else None
        if reason:
            say(f"--pipeline: the rollouts run in line with the loss: {reason}")
        return cls(enabled=cfg.pipeline and reason is None)

    def micro_batches(self, produce: Callable[[], T], n: int) -> "MicroBatches[T]":
        """`produce()` n times, in order, each one started while the caller works on the one before."""
        return MicroBatches(produce, n, self.pool)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)


class MicroBatches(Generic[T]):
    """An iterator of n results of `produce`, to use as a context manager: leaving it (after an
    exception too) waits for the one produced ahead, so nothing touches the data position or the
    teacher after the step has ended (an aborted step rewinds both)."""

    def __init__(self, produce: Callable[[], T], n: int, pool: ThreadPoolExecutor | None):
        self.produce, self.n, self.pool = produce, n, pool
        self._ahead: Future | None = None

    def __iter__(self) -> Iterator[T]:
        if self.pool is None:
            for _ in range(self.n):
                yield self.produce()
            return
        self._ahead = self.pool.submit(self.produce)
        for i in range(self.n):
            item = self._ahead.result()  # the worker's exception (StepAborted, AttachError), raised here
            self._ahead = self.pool.submit(self.produce) if i + 1 < self.n else None
            yield item

    def __enter__(self) -> "MicroBatches[T]":
        return self

    def __exit__(self, *exc) -> None:
        if self._ahead is not None:  # the step ended early: a rollout still running is finished, unused
            wait([self._ahead])
            self._ahead = None

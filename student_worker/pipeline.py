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
  module: generation (models/decode.py) passes its own positions and never writes them, and a
  training forward recomputes them before reading: `tests/test_student_train.py` compares the
  two paths.)

When the rollouts may not run ahead (`blocker`), the step runs them in line, as before:

- FSDP: generation gathers the sharded weights (collectives), which must not interleave with the
  main thread's;
- dropout (LoRA's included): `generate` switches the whole module to eval mode, under the main
  thread's training forward;
- skd: its rollouts wait on the teacher themselves, draft by draft.

`--async-rollouts 1` (one step off-policy, as verl's one-step-off async mode): the worker also
generates the *next* step's rollouts during this step, with this step's weights, i.e. the
weights before this step's update. Step s >= 1 then trains on samples drawn by the weights of
step s-1; step 0 is the synchronous one. The data order and every per-prompt seed are unchanged,
so only the weights that sampled differ. The worker never runs across an optimizer step: a step
waits for the next step's rollouts before it updates the weights (the step costs about
max(rollouts, teacher + forward + backward) instead of their sum). A step followed by a checkpoint
makes no rollouts ahead, so the step after every checkpoint generates in line with the
checkpoint's weights, as a resumed run does: resuming reproduces the run. A checkpoint written out
of turn (a signal, a teacher outage) drops the rollouts made ahead and rewinds the data to where
they began.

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

S = TypeVar("S")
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
    """One worker thread, reused by every step; `step` is the only way in.

    pipeline: micro-batch i+1's rollouts on the worker while i trains (else in line, on the
    caller's thread). async_rollouts: the next step's rollouts on the worker during this step.
    """

    def __init__(self, pipeline: bool, async_rollouts: bool = False):
        self.pipeline, self.async_rollouts = pipeline, async_rollouts
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rollout") if pipeline or async_rollouts else None
        self.made_ahead: tuple[Future, dict] | None = None  # the next step's rollouts, and the data position they began at

    @classmethod
    def for_run(cls, cfg: TrainConfig, model: torch.nn.Module, *, fsdp: bool, say: Callable[[str], None]) -> "RolloutAhead":
        """`--pipeline` and `--async-rollouts` as the run allows them; `say` is told when it cannot
        honour them, and why."""
        wanted = [flag for flag, on in (("--pipeline", cfg.pipeline), ("--async-rollouts 1", cfg.async_rollouts)) if on]
        reason = blocker(cfg, model, fsdp=fsdp) if wanted else None
        if reason:
            say(f"{' and '.join(wanted)}: the rollouts run in line with the loss: {reason}")
        return cls(pipeline=cfg.pipeline and reason is None, async_rollouts=bool(cfg.async_rollouts) and reason is None)

    def position(self, batches) -> dict:
        """Where the coming step's data begins: before its rollouts, if they were made ahead."""
        return self.made_ahead[1] if self.made_ahead is not None else batches.state_dict()

    def step(self, produce: Callable[[S], T], n: int, new_totals: Callable[[], S], *, batches, ahead: bool) -> "Step[S, T]":
        """This step's n results of `produce(totals)`, in order (made during the last step if they
        were). ahead: with --async-rollouts, also make the next step's during this one."""
        return Step(self, produce, n, new_totals, batches, ahead and self.async_rollouts)

    def discard(self, batches) -> None:
        """Drop the rollouts made ahead and rewind `batches` to where they began: a checkpoint holds
        the state after the last completed step, and the next step will make its own."""
        if self.made_ahead is not None:
            future, position = self.made_ahead
            self.made_ahead = None
            wait([future])
            batches.load_state_dict(position)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)


class Step(Generic[S, T]):
    """One optimizer step's micro-batches, as a context manager: `totals` is the step's (its
    rollouts write their fields into it), iterating gives the n micro-batches. Leaving (after an
    exception too) waits for every rollout still running, so that none reads the weights across the
    optimizer step, and nothing touches the data position or the teacher after the step has ended
    (an aborted step rewinds both, and drops what was made ahead)."""

    def __init__(self, owner: RolloutAhead, produce: Callable[[S], T], n: int, new_totals: Callable[[], S], batches, ahead: bool):
        self.owner, self.produce, self.n, self.new_totals, self.batches, self.ahead = owner, produce, n, new_totals, batches, ahead
        self.items: list[T] | None = None
        self._pending: Future | None = None

    def __enter__(self) -> "Step[S, T]":
        made, self.owner.made_ahead = self.owner.made_ahead, None
        if made is not None:  # finished: the last step waited for it before its update
            self.items, self.totals = made[0].result()  # the worker's exception (AttachError), raised here
            self._make_next()
        else:
            self.totals = self.new_totals()
        return self

    def _make_next(self) -> None:
        """Start the next step's rollouts on the worker (idle now: this step's are all made)."""
        if self.ahead:
            position = self.batches.state_dict()
            self.owner.made_ahead = (self.owner.pool.submit(self._make_step), position)

    def _make_step(self) -> tuple[list[T], S]:
        totals = self.new_totals()
        return [self.produce(totals) for _ in range(self.n)], totals

    def __iter__(self) -> Iterator[T]:
        if self.items is not None:
            yield from self.items
            return
        pool = self.owner.pool if self.owner.pipeline else None
        for i in range(self.n):
            if pool is None:
                item = self.produce(self.totals)
            else:
                if self._pending is None:
                    self._pending = pool.submit(self.produce, self.totals)
                item = self._pending.result()  # the worker's exception (StepAborted, AttachError), raised here
                self._pending = pool.submit(self.produce, self.totals) if i + 1 < self.n else None
            if i + 1 == self.n:
                self._make_next()
            yield item

    def __exit__(self, exc_type, *exc) -> None:
        if self._pending is not None:  # the step ended early: a rollout still running is finished, unused
            wait([self._pending])
            self._pending = None
        if self.owner.made_ahead is not None:
            wait([self.owner.made_ahead[0]])  # before the optimizer step, which writes the weights it reads
            if exc_type is not None:  # the step failed: train() rewinds the data to its start
                self.owner.made_ahead = None

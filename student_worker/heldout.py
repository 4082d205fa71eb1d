"""Held-out evaluation during training: the training divergence on fixed held-out sequences, and
(`--answer-format navigation`) the task's figures on greedy answers: one `kind: eval` row of
metrics.jsonl per `HeldOut.measure`.

`HeldOut` owns what an evaluation keeps between calls (the fixed answers, the teacher's targets for
them, the Sentence-BERT encoder); it is given the student, a scorer (the teacher, or None for sft)
and the objective, whose `distill` and `count` (the one normaliser) make the value comparable to
the training loss.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from pathlib import Path

import torch

from student_worker import distributed as dist_utils
from student_worker.config import TrainConfig
from student_worker.data import Record
from student_worker.loss import Objective, TeacherTargets, sft_loss
from student_worker.rollout import (
    MicroBatch,
    SamplingConfig,
    answer_logits,
    build_answer_batch,
    generate,
    reference_answer,
    render_prompt,
    rollout_seed,
    tokenizer_of,
)
from student_worker.student import unsharded
from student_worker.task_eval import task_figures
from student_worker.teacher import TeacherScorer

EVAL_EPOCH = 2**31 - 1  # the rollout-seed "epoch" of held-out samples (training epochs never reach it)


class HeldOut:
    """The held-out evaluation of one run. Every rank builds one and calls `measure` in step.

    records: the held-out records (every rank's; each rank evaluates an equal share)
    hf / model: the unwrapped student (generation) and the wrapped one (DDP/FSDP forward)
    autocast: the context the training forward runs under, so the values compare
    resumed: a resumed run reuses the answers sampled by the run it continues (OUT/eval_answers.json)
    """

    def __init__(self, records: list[Record], *, cfg: TrainConfig, dist: dist_utils.DistInfo, hf, model, processor,
                 sampling: SamplingConfig, device: torch.device, fsdp: bool, autocast: Callable[[], contextlib.AbstractContextManager],
                 scorer: TeacherScorer | None, objective: Objective, out: Path, resumed: bool):
        self.records, self.cfg, self.dist = records, cfg, dist
        self.hf, self.model, self.processor, self.tokenizer = hf, model, processor, tokenizer_of(processor)
        self.sampling, self.device, self.fsdp, self.autocast = sampling, device, fsdp, autocast
        self.scorer, self.objective = scorer, objective
        self.answers_file, self.resumed = Path(out) / "eval_answers.json", resumed
        per_rank = len(records) // dist.world_size  # equal shares: FSDP needs every rank in every forward
        self.mine = list(range(dist.rank * per_rank, (dist.rank + 1) * per_rank))
        self._batches: list[tuple[MicroBatch, TeacherTargets | None]] | None = None  # built at the first call
        self._prompts: dict | None = None  # this rank's records rendered, at the first call (`_rendered`)
        self._encoder = None  # the Sentence-BERT encoder, loaded at the first task evaluation

    @torch.no_grad()
    def measure(self, step: int) -> dict:
        """The `kind: eval` row of `step`: the training divergence on fixed held-out sequences (see
        `eval_answers`), normalised as the training loss is, so values are comparable across steps;
        with `answer_format` navigation, the task figures too. Collective: every rank calls it."""
        loss_sum = weighted_count = n_tokens = 0.0
        self.hf.eval()
        for mb, targets in self._scored_batches():
            batch = build_answer_batch(mb.prompts, mb.answers, self.sampling.pad_id, self.device)
            with self.autocast():
                logits = answer_logits(self.model, batch)
            result = sft_loss(logits, batch.targets) if targets is None else self.objective.distill(logits, targets, train=False, lengths=batch.lengths)
            loss_sum += float(result.loss_sum)
            weighted_count += result.weighted_count
            n_tokens += result.n_tokens
        self.hf.train()
        loss_sum, weighted_count, n_tokens = dist_utils.all_reduce([loss_sum, weighted_count, n_tokens])
        row = {"kind": "eval", "step": step, "eval_loss": loss_sum / self.objective.count(weighted_count, n_tokens)}
        if self.cfg.answer_format == "navigation":
            row.update(self._task_figures())
        return row

    def _scored_batches(self) -> list[tuple[MicroBatch, TeacherTargets | None]]:
        """This rank's held-out micro-batches and the teacher's targets for them, scored once."""
        if self._batches is None:
            answers = self.eval_answers()
            self._batches, prompts = [], self._rendered()
            for start in range(0, len(self.mine), self.cfg.batch_size):
                chunk = self.mine[start : start + self.cfg.batch_size]
                mb = MicroBatch([prompts[i] for i in chunk], [answers[i] for i in chunk])
                targets = None
                if self.scorer is not None:
                    self.scorer.submit(mb, self.records)
                    targets = self.scorer.join(mb)
                self._batches.append((mb, targets))
        return self._batches

    def _rendered(self) -> dict:
        """This rank's held-out prompts by record index, rendered once: the sampled answers and
        the scored batches (which keep them for the run) share them."""
        if self._prompts is None:
            self._prompts = {i: render_prompt(self.records[i], self.processor) for i in self.mine}
        return self._prompts

    def _task_figures(self) -> dict:
        """Action accuracy, macro-F1, Per-cos, Rea-cos and unparseable answers of greedy answers to
        this rank's held-out share, summed over ranks (`sopd eval`'s own counting)."""
        from models.sentence import SentenceEncoder

        if self._encoder is None:
            self._encoder = SentenceEncoder()  # loaded once per run, at the first evaluation
        self.hf.eval()
        try:
            with unsharded(self.hf) if self.fsdp else contextlib.nullcontext():
                return task_figures(self.hf, self.processor, [self.records[i] for i in self.mine],
                                    max_new_tokens=self.cfg.max_new_tokens, batch_size=self.cfg.batch_size,
                                    encoder=self._encoder, suppress_ids=self.sampling.suppress_ids,
                                    all_reduce=dist_utils.all_reduce)
        finally:
            self.hf.train()

    def eval_answers(self) -> dict[int, list[list[int]]]:
        """The held-out answers of this rank's share: the references (sft, kd), or for on-policy
        methods n samples drawn once from the student as it is at the first evaluation. Samples
        are kept in OUT/eval_answers.json, so a resumed run scores the very same sequences."""
        cfg = self.cfg
        mode = cfg.eval_answers if cfg.eval_answers != "auto" else ("sampled" if cfg.on_policy else "reference")
        if mode == "reference":
            eos = self.sampling.eos_ids[0]
            return {i: [reference_answer(self.records[i], self.tokenizer, eos)] for i in self.mine}
        if self.resumed and self.answers_file.is_file():
            stored = json.loads(self.answers_file.read_text())
            if all(str(i) in stored for i in self.mine):
                return {i: stored[str(i)] for i in self.mine}
        mine, prompts = {}, self._rendered()
        with unsharded(self.hf) if self.fsdp else contextlib.nullcontext():
            for start in range(0, len(self.mine), cfg.batch_size):
                chunk = self.mine[start : start + cfg.batch_size]
                answers = generate(self.hf, [prompts[i] for i in chunk], self.sampling, [rollout_seed(cfg.seed, EVAL_EPOCH, i) for i in chunk])
                mine.update(zip(chunk, answers))
        everything = {str(i): a for part in dist_utils.all_gather_object(mine) for i, a in part.items()}
        if self.dist.is_main:
            tmp = self.answers_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(everything))
            tmp.replace(self.answers_file)
        return mine

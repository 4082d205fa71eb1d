"""Held-out evaluation during training: the training divergence on fixed held-out sequences, and
(`--answer-format navigation`) the task's figures on greedy answers, logged as `kind: eval` rows of metrics.jsonl.

The functions take the running `train.Recipe` (its model, teacher, objective and held-out records):
they are the recipe's evaluation step, kept apart so the training loop reads on its own.
"""

from __future__ import annotations

import contextlib
import json

import torch

from student_worker import distributed as dist_utils
from student_worker.divergences import sft_loss
from student_worker.rollout import MicroBatch, answer_logits, build_answer_batch, generate, reference_answer, rollout_seed
from student_worker.student import unsharded

EVAL_EPOCH = 2**31 - 1  # the rollout-seed "epoch" of held-out samples (training epochs never reach it)


@torch.no_grad()
def evaluate(recipe) -> float:
    """The training divergence on fixed held-out sequences (see `eval_answers`), so values are
    comparable across steps; with `answer_format` navigation, the task figures too. Sharded over ranks; the
    teacher's replies are cached. Every rank calls it."""
    cfg, world, rank = recipe.cfg, recipe.dist.world_size, recipe.dist.rank
    per_rank = len(recipe.eval_records) // world  # equal shares: FSDP needs every rank in every forward
    mine = list(range(rank * per_rank, (rank + 1) * per_rank))
    if recipe._eval_targets is None:
        answers = eval_answers(recipe, mine)
        recipe._eval_targets = []
        for start in range(0, len(mine), cfg.batch_size):
            chunk = mine[start : start + cfg.batch_size]
            mb = MicroBatch([recipe._prompt(i, recipe.eval_records) for i in chunk], [answers[i] for i in chunk])
            recipe._submit(mb, recipe.eval_records)
            recipe._eval_targets.append((mb, recipe._join(mb, None)))
    loss_sum = n_selected = n_tokens = 0.0
    recipe.hf.eval()
    for mb, targets in recipe._eval_targets:
        batch = build_answer_batch(mb.prompts, mb.answers, recipe.pad_id, recipe.device)
        with recipe._autocast():
            logits = answer_logits(recipe.model, batch)
        result = sft_loss(logits, batch.targets) if targets is None else recipe.objective.distill(logits, targets, train=False)
        loss_sum += float(result.loss_sum)
        n_selected += result.weighted_count
        n_tokens += result.n_tokens
    recipe.hf.train()
    loss_sum, n_selected, n_tokens = dist_utils.all_reduce([loss_sum, n_selected, n_tokens])
    value = loss_sum / recipe._count(n_selected, n_tokens)
    row = {"kind": "eval", "step": recipe.step, "eval_loss": value}
    if cfg.answer_format == "navigation":
        row.update(task_figures(recipe, [recipe.eval_records[i] for i in mine]))
    recipe.log.log(row)
    return value


def task_figures(recipe, records) -> dict:
    """Action accuracy, macro-F1, Per-cos, Rea-cos and unparseable answers of greedy answers to
    this rank's held-out share, summed over ranks (`sopd eval`'s own counting)."""
    from models.sentence import SentenceEncoder
    from student_worker import evaluate as task_eval

    if recipe._encoder is None:
        recipe._encoder = SentenceEncoder()  # loaded once per run, at the first evaluation
    recipe.hf.eval()
    try:
        with unsharded(recipe.hf) if recipe.fsdp else contextlib.nullcontext():
            return task_eval.task_figures(recipe.hf, recipe.processor, records, max_new_tokens=recipe.cfg.max_new_tokens,
                                          batch_size=recipe.cfg.batch_size, encoder=recipe._encoder,
                                          suppress_ids=recipe.sampling.suppress_ids, all_reduce=dist_utils.all_reduce)
    finally:
        recipe.hf.train()


def eval_answers(recipe, indices: list[int]) -> dict[int, list[list[int]]]:
    """The held-out answers: the references (sft, kd), or for on-policy methods n samples drawn
    once from the student as it is at the first evaluation. Samples are kept in
    OUT/eval_answers.json, so a resumed run scores the very same sequences."""
    cfg = recipe.cfg
    mode = cfg.eval_answers if cfg.eval_answers != "auto" else ("sampled" if cfg.on_policy else "reference")
    if mode == "reference":
        return {i: [reference_answer(recipe.eval_records[i], recipe.tokenizer, recipe.eos_ids[0])] for i in indices}
    path = recipe.out / "eval_answers.json"
    if recipe.ckpt is not None and path.is_file():
        stored = json.loads(path.read_text())
        if all(str(i) in stored for i in indices):
            return {i: stored[str(i)] for i in indices}
    mine = {}
    with unsharded(recipe.hf) if recipe.fsdp else contextlib.nullcontext():
        for start in range(0, len(indices), cfg.batch_size):
            chunk = indices[start : start + cfg.batch_size]
            prompts = [recipe._prompt(i, recipe.eval_records) for i in chunk]
            answers = generate(recipe.hf, prompts, recipe.sampling, [rollout_seed(cfg.seed, EVAL_EPOCH, i) for i in chunk])
            mine.update(zip(chunk, answers))
    everything = {str(i): a for part in dist_utils.all_gather_object(mine) for i, a in part.items()}
    if recipe.dist.is_main:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(everything))
        tmp.replace(path)
    return mine

"""OPSD (`--method opsd --teacher self`): the student is its own teacher, given the reference answer.

Checked on the xs student and the shared tiny dataset: the teacher side carries no gradient (the
loss's gradient is the one a frozen copy of the weights as teacher gives); without the privileged
context the teacher sees the student's very inputs and the loss is zero; with it the loss is not;
and one training step runs through the trainer with no teacher service.
"""

from __future__ import annotations

import copy

import pytest
import torch
from student_fixtures import data_dir, make_config, train_records  # noqa: F401 (fixtures)

from models.loading import load_model, load_processor
from student_worker.config import ConfigError, TrainConfig
from student_worker.data import load_records
from student_worker.loss import Objective
from student_worker.rollout import MicroBatch, SamplingConfig, answer_logits, build_answer_batch, generate, render_prompt
from student_worker.student import eos_and_pad
from student_worker.teacher import SelfScorer, privileged_record
from student_worker.train import train


@pytest.fixture(scope="module")
def setup(tiny_student, data_dir, tmp_path_factory):
    """The student, its processor, two records with two sampled answers each, and an opsd config."""
    model, processor = load_model(tiny_student).train(), load_processor(tiny_student)
    records = load_records(data_dir / "train.jsonl")
    eos, pad = eos_and_pad(model, processor.tokenizer)
    prompts = [render_prompt(r, processor) for r in records[:2]]
    sampling = SamplingConfig(n=2, temperature=1.0, max_new_tokens=8, eos_ids=eos, pad_id=pad)
    answers = generate(model, prompts, sampling, seeds=[1, 2])
    cfg = make_config(tiny_student, "self", data_dir, tmp_path_factory.mktemp("opsd"), method="opsd")
    return model, processor, records, prompts, answers, pad, cfg


def _loss(model, processor, records, prompts, answers, pad, cfg, *, teacher_model=None, privileged=True):
    """The OPSD objective's sum for these answers, the teacher being `teacher_model` (default the student)."""
    scorer = SelfScorer(teacher_model or model, processor, cfg, pad_id=pad, device=torch.device("cpu"), privileged=privileged)
    mb = MicroBatch(prompts, answers)
    scorer.submit(mb, records)
    batch = build_answer_batch(prompts, answers, pad, "cpu")
    logits = answer_logits(model, batch)
    targets = scorer.join(mb)
    return Objective(cfg).distill(logits, targets, lengths=batch.lengths), targets


def test_the_privileged_context_is_in_the_teachers_prompt_only(setup):
    _, processor, records, prompts, *_ = setup
    record = records[0]
    teacher = privileged_record(record)
    text = lambda r: "".join(p.get("text", "") for m in r.prompt for p in m["content"])  # noqa: E731
    assert record.reference in text(teacher) and record.reference not in text(record)
    assert render_prompt(teacher, processor).length > prompts[0].length


def test_without_the_privileged_context_the_loss_is_zero(setup):
    model, processor, records, prompts, answers, pad, cfg = setup
    plain, _ = _loss(model, processor, records, prompts, answers, pad, cfg, privileged=False)
    assert plain.n_tokens == sum(len(a) for per_prompt in answers for a in per_prompt)
    assert abs(float(plain.loss_sum.detach())) < 1e-5 * plain.n_tokens
    with_context, _ = _loss(model, processor, records, prompts, answers, pad, cfg)
    assert float(with_context.loss_sum.detach()) > 100 * max(abs(float(plain.loss_sum.detach())), 1e-7)


def test_the_teacher_side_has_no_gradient(setup):
    model, processor, records, prompts, answers, pad, cfg = setup
    model.zero_grad(set_to_none=True)
    result, targets = _loss(model, processor, records, prompts, answers, pad, cfg)
    assert not targets.logprobs.requires_grad
    result.loss_sum.backward()
    shared = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    # the same loss with a frozen copy of the very weights as the teacher: only the student's
    # forward can give a gradient there, so equal gradients mean none came through the teacher
    model.zero_grad(set_to_none=True)
    frozen = copy.deepcopy(model).requires_grad_(False)
    result, _ = _loss(model, processor, records, prompts, answers, pad, cfg, teacher_model=frozen)
    result.loss_sum.backward()
    assert shared and shared.keys() == {n for n, p in model.named_parameters() if p.grad is not None}
    for n, p in model.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(p.grad, shared[n], rtol=1e-5, atol=1e-7, msg=n)
    model.zero_grad(set_to_none=True)


def test_teacher_self_is_for_opsd_only(tiny_student, data_dir, tmp_path):
    with pytest.raises(ConfigError, match="teacher: self"):
        make_config(tiny_student, "self", data_dir, tmp_path, method="opd")
    with pytest.raises(ConfigError, match="FSDP"):
        TrainConfig(model=str(tiny_student), teacher="self", data=str(data_dir), out=str(tmp_path), method="opsd", parallel="fsdp").validate()


def test_one_opsd_step_trains_with_no_teacher_service(tiny_student, data_dir, tmp_path):
    cfg = make_config(tiny_student, "self", data_dir, tmp_path / "run", method="opsd", max_steps=1, samples_per_prompt=1)
    assert train(cfg) == 0
    (row,) = train_records(tmp_path / "run")
    assert row["loss"] > 0 and row["grad_norm"] > 0

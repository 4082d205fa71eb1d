"""Speculative KD rollouts (`student_worker.speculative`): the two limits that define it.

K = vocabulary size replaces nothing, so the answers are plain on-policy samples, token for token
those `generate` draws in one call; K = 1 replaces every token the teacher would not have chosen,
so each answer is the teacher's greedy answer. The teacher here is a real tiny Qwen3-VL scoring
prefix + draft with its own processor (what a served teacher does), not a stand-in.
"""

from __future__ import annotations

import pytest
import torch
from student_fixtures import data_dir, teacher  # noqa: F401 (fixtures)

from models.loading import load_model, load_processor
from student_worker.data import load_records
from student_worker.rollout import (SamplingConfig, answer_logits, build_answer_batch, generate, render_prompt,
                                    rollout_seed)
from student_worker.speculative import speculative_generate


@pytest.fixture(scope="module")
def pair(tiny_student, tiny_teacher, data_dir):
    student, s_proc = load_model(tiny_student), load_processor(tiny_student)
    teacher, t_proc = load_model(tiny_teacher), load_processor(tiny_teacher)
    records = load_records(data_dir / "train.jsonl")[:3]
    return student, s_proc, teacher, t_proc, records


def _vet(teacher, t_proc, records, calls):
    """The teacher's top-k at every answer position, as a score request returns it (temperature 1)."""
    def vet(prompt_ids, answers):
        calls.append(len(prompt_ids))
        out = []
        for p, prompt_answers in zip(prompt_ids, answers):
            prompt = render_prompt(records[p], t_proc)
            with torch.no_grad():
                z = answer_logits(teacher, build_answer_batch([prompt], [prompt_answers], 0, "cpu"))
            lp = torch.log_softmax(z.float(), -1)
            top = lp.topk(lp.shape[-1], dim=-1)
            rows, start = [], 0
            for a in prompt_answers:
                rows.append((top.indices[start : start + len(a)].numpy(), top.values[start : start + len(a)].numpy()))
                start += len(a)
            out.append(rows)
        return out
    return vet


def _sampling(processor, **kw):
    tok = processor.tokenizer
    return SamplingConfig(**{"n": 2, "temperature": 1.0, "max_new_tokens": 12, "eos_ids": (tok.eos_token_id,),
                             "pad_id": tok.pad_token_id, **kw})


def test_k_at_vocabulary_size_replaces_nothing(pair):
    student, s_proc, teacher, t_proc, records = pair
    prompts = [render_prompt(r, s_proc) for r in records]
    seeds = [rollout_seed(0, 0, p.index) for p in prompts]
    sampling = _sampling(s_proc)
    plain = generate(student, prompts, sampling, seeds)
    calls: list[int] = []
    vocab = teacher.get_output_embeddings().weight.shape[0]
    spec, stats = speculative_generate(student, prompts, sampling, seeds, _vet(teacher, t_proc, records, calls),
                                       k=vocab, draft=3)
    assert spec == plain
    assert stats.replaced == 0 and stats.drafted == sum(len(a) for pa in plain for a in pa)
    assert stats.teacher_calls == sum(calls) and len(calls) >= 4  # 12 tokens in drafts of 3: several rounds


def test_k_one_gives_the_teachers_greedy_answer(pair):
    student, s_proc, teacher, t_proc, records = pair
    prompts = [render_prompt(r, s_proc) for r in records]
    seeds = [rollout_seed(1, 0, p.index) for p in prompts]
    sampling = _sampling(s_proc, n=1)
    spec, stats = speculative_generate(student, prompts, sampling, seeds, _vet(teacher, t_proc, records, []), k=1, draft=4)
    t_prompts = [render_prompt(r, t_proc) for r in records]
    greedy = generate(teacher, t_prompts, _sampling(t_proc, n=1), None)
    assert spec == greedy
    assert stats.replaced > 0  # the random student and teacher disagree somewhere


def test_replacements_follow_the_teachers_top_k(pair):
    """With a small K every token of every answer is inside the teacher's top-K at its prefix."""
    student, s_proc, teacher, t_proc, records = pair
    prompts = [render_prompt(r, s_proc) for r in records]
    seeds = [rollout_seed(2, 0, p.index) for p in prompts]
    vet = _vet(teacher, t_proc, records, [])
    spec, _ = speculative_generate(student, prompts, _sampling(s_proc), seeds, vet, k=3, draft=5)
    for p, answers in enumerate(spec):
        for a, (ids, _) in zip(answers, vet([p], [answers])[0]):
            assert all(t in ids[i, :3] for i, t in enumerate(a))


def test_bad_arguments_are_refused(pair):
    student, s_proc, _, _, records = pair
    with pytest.raises(ValueError, match="k >= 1"):
        speculative_generate(student, [render_prompt(records[0], s_proc)], _sampling(s_proc), [0], lambda *a: [], k=0)


def test_skd_trains_against_the_served_teacher(tiny_student, teacher, data_dir, tmp_path):  # noqa: F811
    """`--method skd` end to end over HTTP: every answer is drafted in rounds the teacher vets (its
    calls per answer are logged), K = 1 replaces some drafted tokens, and the run trains (the
    forward-KL loss on the vetted answers is finite)."""
    from student_fixtures import make_config, train_records
    from student_worker.train import train

    cfg = make_config(tiny_student, teacher.url, data_dir, tmp_path / "skd", method="skd", skd_top_k=1, skd_draft=3,
                      max_steps=2, full_logprobs=False)
    assert train(cfg) == 0
    rows = train_records(tmp_path / "skd")
    assert len(rows) == 2
    for r in rows:
        assert r["skd_calls_per_answer"] >= 2  # answers of up to 10 tokens in drafts of 3
        assert 0 < r["skd_replaced_frac"] <= 1
        assert r["loss"] >= 0 and r["loss"] == r["loss"]

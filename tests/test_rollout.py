"""Batched rollouts (`student_worker.rollout.generate`): one `generate` call for a micro-batch,
left-padded with images, equal to the one-prompt path; the row sampler's distribution; and ids no
answer may hold are never sampled, even by a student whose weights want nothing else.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import pytest
import torch
from student_fixtures import data_dir, make_config, teacher, train_records  # noqa: F401 (fixtures)

from models.loading import load_model, load_processor
from models.special_tokens import forbidden_answer_ids
from student_worker.data import DataError, load_records
from student_worker.rollout import (
    PromptPrefetch,
    RowSampler,
    SamplingConfig,
    answer_logits,
    build_answer_batch,
    generate,
    render_prompt,
    rollout_seed,
)
from student_worker.train import train


def _sampling(processor, **kw) -> SamplingConfig:
    eos = (processor.tokenizer.eos_token_id,)
    return SamplingConfig(**{"n": 2, "temperature": 2.0, "max_new_tokens": 8, "eos_ids": eos,
                             "pad_id": processor.tokenizer.pad_token_id, **kw})


@pytest.mark.parametrize("role", ["student", "teacher"], ids=["qwen2.5-vl", "qwen3-vl"])
def test_batched_generation_equals_the_one_prompt_path(role, tiny_student, tiny_teacher, data_dir):
    """Three prompts whose images differ in size (so their lengths differ and two are left-padded)
    in one call: each prompt gets the answers it gets alone, and the logits that generated them
    equal the one-prompt forward's (M-RoPE positions are right under left padding)."""
    folder = tiny_student if role == "student" else tiny_teacher
    model, processor = load_model(folder).train(), load_processor(folder)
    prompts = [render_prompt(r, processor) for r in load_records(data_dir / "train.jsonl")[:3]]
    assert len({p.length for p in prompts}) == 3
    sampling = _sampling(processor)
    seeds = [rollout_seed(0, 0, p.index) for p in prompts]
    answers, logits = generate(model, prompts, sampling, seeds, return_logits=True)
    assert model.training  # restored after generating in eval mode
    for b, prompt in enumerate(prompts):
        alone, alone_logits = generate(model, [prompt], sampling, [seeds[b]], return_logits=True)
        assert alone[0] == answers[b]
        for j, ans in enumerate(answers[b]):
            assert 1 <= len(ans) <= 8
            one = build_answer_batch([prompt], [[ans]], pad_id=0, device="cpu")
            with torch.no_grad():
                teacher_forced = answer_logits(model.eval(), one)
            model.train()
            torch.testing.assert_close(logits[b][j], teacher_forced, atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(logits[b][j], alone_logits[0][j], atol=1e-4, rtol=1e-4)
    greedy = generate(model, prompts, sampling, None)
    assert all(len(g) == 1 for g in greedy)  # one greedy answer per prompt, whatever n is
    assert greedy == [generate(model, [p], sampling, None)[0] for p in prompts]
    with pytest.raises(ValueError, match="2 seeds for 3 prompts"):
        generate(model, prompts, sampling, seeds[:2])


def test_prefetched_prompts_are_the_prompts_rendered_in_line(tiny_student, data_dir, tmp_path, monkeypatch):
    """`PromptPrefetch` renders the next batch on its own thread: every prompt it hands out equals
    `render_prompt`'s in line (ids, image tensors, bytes), whether prefetched or not (the first
    batch, a batch after a rewind); a record that fails to render fails at `take`, with the
    in-line error."""
    import threading

    from student_worker import rollout

    processor = load_processor(tiny_student)
    records = load_records(data_dir / "train.jsonl")
    threads, real = [], rollout.render_prompt

    def recorded(record, proc, *a):
        threads.append(threading.current_thread().name.split("_")[0])
        return real(record, proc, *a)

    monkeypatch.setattr(rollout, "render_prompt", recorded)
    prefetch = PromptPrefetch(records, processor)
    try:
        for batch, then in (([0, 1], [2, 3]), ([2, 3], [4, 0]), ([1, 5], [])):  # the third: [1, 5] was not prefetched
            threads.clear()
            got = prefetch.take(batch, then=then)
            for prompt, i in zip(got, batch, strict=True):
                want = real(records[i], processor)
                assert prompt.index == want.index == records[i].index and prompt.image_bytes == want.image_bytes
                for name in ("input_ids", "mm_token_type_ids", "pixel_values", "image_grid_thw"):
                    assert torch.equal(getattr(prompt, name), getattr(want, name)), name
            prefetch.pool.submit(lambda: None).result()  # the renders of `then` have been run
            inline = [t for t in threads if t != "sopd-render"]
            assert len(inline) == (2 if batch != [2, 3] else 0) and threads.count("sopd-render") == len(then)
        (tmp_path / "junk.png").write_bytes(b"not an image")
        bad = [records[0], dataclasses.replace(records[1], images=(tmp_path / "junk.png",))]
        with pytest.raises(DataError, match=f"{re.escape(bad[1].source)}: .*junk.png is not an image") as in_line:
            real(bad[1], processor)
        failing = PromptPrefetch(bad, processor)
        try:
            failing.take([0], then=[1])
            with pytest.raises(DataError, match=re.escape(str(in_line.value))):
                failing.take([1])
        finally:
            failing.close()
    finally:
        prefetch.close()


def test_generation_runs_without_dropout(tiny_student, data_dir):
    """A student with attention dropout samples what it samples without: generation runs in eval
    mode (and the model is back in train mode after)."""
    model, processor = load_model(tiny_student).train(), load_processor(tiny_student)
    prompts = [render_prompt(r, processor) for r in load_records(data_dir / "train.jsonl")[:2]]
    sampling = _sampling(processor)
    plain = generate(model, prompts, sampling, [1, 2], return_logits=True)[1]
    attention = [m for m in model.modules() if hasattr(m, "attention_dropout")]
    assert attention
    for m in attention:
        m.attention_dropout = 0.5
    dropped = generate(model, prompts, sampling, [1, 2], return_logits=True)[1]
    assert model.training
    for a, b in zip(plain, dropped):
        for x, y in zip(a, b):
            torch.testing.assert_close(x, y)


def test_row_sampler_draws_the_tempered_nucleus():
    """argmax(processed scores) over 4,000 rows, each with its own generator, has the frequencies of
    softmax(z / T) on the top-p nucleus, renormalised; suppressed ids and the rest never appear."""
    z = torch.tensor([[3.0, 2.0, 1.0, 0.5, -1.0, 4.0]])
    rows = 4000
    generators = [torch.Generator().manual_seed(i) for i in range(rows)]
    sampler = RowSampler(suppress_ids=[5], temperature=2.0, top_p=0.8, generators=generators)
    picks = sampler(torch.zeros((rows, 1), dtype=torch.long), z.expand(rows, -1).clone()).argmax(-1)
    p = torch.softmax(z[0, :5] / 2.0, -1)  # id 5 suppressed
    order = p.argsort(descending=True)
    keep = order[: int((p[order].cumsum(0) < 0.8).sum()) + 1]  # smallest set holding >= 0.8
    expected = torch.zeros(6)
    expected[keep] = p[keep] / p[keep].sum()
    observed = torch.bincount(picks, minlength=6).float() / rows
    assert set(picks.tolist()) == set(keep.tolist())
    torch.testing.assert_close(observed, expected, atol=0.03, rtol=0)
    greedy = RowSampler(suppress_ids=[5])(None, z.clone())
    assert int(greedy.argmax()) == 0 and greedy[0, 5] == float("-inf")


def test_an_image_pad_loving_student_trains_and_never_samples_it(tiny_student, teacher, data_dir, tmp_path):  # noqa: F811
    """Every token carries a constant direction that the tied head reads as a vote for
    `<|image_pad|>`: unconstrained, the student samples nothing else (and one such answer crashes
    its own forward). The trainer suppresses the ids no answer may hold, so it trains, and its
    rollouts (the held-out samples it stores) never hold any of them."""
    folder = tmp_path / "student"
    shutil.copytree(tiny_student, folder)
    model, processor = load_model(folder), load_processor(folder)
    image_pad = processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    embeddings = model.get_input_embeddings().weight
    assert model.get_output_embeddings().weight.data_ptr() == embeddings.data_ptr()  # tied, as the 3B
    with torch.no_grad():
        embeddings[:, 0] = 1.0
        embeddings[image_pad, 0] = 8.0
    model.save_pretrained(folder)
    prompts = [render_prompt(r, processor) for r in load_records(data_dir / "train.jsonl")[:2]]
    free = generate(model, prompts, _sampling(processor), [1, 2])
    assert all(t == image_pad for answers in free for ans in answers for t in ans)

    out = tmp_path / "run"
    cfg = make_config(folder, teacher.url, data_dir, out, max_steps=3, eval_data=str(data_dir / "heldout.jsonl"))
    assert train(cfg) == 0
    assert [r["step"] for r in train_records(out)] == [1, 2, 3]
    stored = json.loads((out / "eval_answers.json").read_text())
    forbidden = set(forbidden_answer_ids(processor.tokenizer))
    assert image_pad in forbidden and len(stored) == 4
    assert all(not forbidden & set(ans) for answers in stored.values() for ans in answers)

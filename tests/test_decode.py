"""models/decode.py against HF `generate` on the same inputs and sampler: the same new tokens and
the same raw logits, bit for bit. Qwen2.5-VL and Qwen3-VL prompts with images (left-padded, of
different lengths, one without an image), a Qwen3-VL batch without any image, and a text-only
LM; greedy and seeded samples; rows that end at different steps (then padding) beside rows that
run to the limit."""

from __future__ import annotations

from collections.abc import Sequence

import pytest
import torch
from student_fixtures import data_dir  # noqa: F401 (fixture)
from teacher_fixtures import build_text_lm, png_bytes, sha, user
from transformers import GenerationConfig, LogitsProcessorList

from models.decode import decode
from models.loading import load_model, load_processor
from models.sampling import RowSampler, left_padded, row_generators
from protocol.schema import GenerateRequest, ImageBlob
from student_worker.data import load_records
from student_worker.rollout import render_prompt
from teacher_server.engine import EngineConfig, TeacherEngine

MAX_NEW = 12
IMG = png_bytes(40, 56, seed=1)


def generation_config(max_new_tokens: int, eos_ids: Sequence[int], pad_id: int, *, output_logits: bool = False) -> GenerationConfig:
    """HF `generate`'s settings for what `decode` does: greedy on `RowSampler`'s scores, every other
    knob neutral, so nothing is taken from the checkpoint's own generation config."""
    return GenerationConfig(
        do_sample=False, num_beams=1, max_new_tokens=max_new_tokens,
        eos_token_id=list(eos_ids), pad_token_id=pad_id,
        # explicit neutral values: what is not set is taken from the model's generation_config, and
        # real checkpoints set repetition_penalty (1.05), top_k, temperature there
        repetition_penalty=1.0, no_repeat_ngram_size=0, temperature=1.0, top_k=50, top_p=1.0,
        output_logits=output_logits, return_dict_in_generate=True,
    )


def _prompts(role: str, folder, data_dir):  # noqa: F811
    """(model, prompts, pad id) for one family: the student's renderings of three records, or a
    teacher engine's renderings of three requests (with and without an image)."""
    if role == "student":
        processor = load_processor(folder)
        return load_model(folder).eval(), [render_prompt(r, processor) for r in load_records(data_dir / "train.jsonl")[:3]], processor.tokenizer.pad_token_id
    engine = TeacherEngine(EngineConfig(model=str(folder)))
    vision = role == "teacher"  # "teacher-text": the same Qwen3-VL model, a batch without any image
    requests = [
        GenerateRequest(messages=[user("what is in the picture?", sha(IMG))], images=[ImageBlob.from_bytes(IMG)]) if vision
        else GenerateRequest(messages=[user("a much longer question than the others, isn't it?")]),
        GenerateRequest(messages=[user("hello")]),
        GenerateRequest(messages=[{"role": "system", "content": "be brief"}, user("go on then")]),
    ]
    return engine.model, [engine.prepare_generation(r) for r in requests], engine.pad_id


def _sampler(rows: int, temperature: float, suppress=()):
    generators = [g for seed in range(rows) for g in row_generators(100 + seed, 1, "cpu")] if temperature > 0 else None
    return RowSampler(suppress, temperature or 1.0, 1.0, generators)


@pytest.mark.parametrize("role", ["student", "teacher", "teacher-text", "text"], ids=["qwen2.5-vl", "qwen3-vl", "qwen3-vl-no-image", "text-lm"])
def test_decode_equals_hf_generate(role, tiny_student, tiny_teacher, data_dir, tmp_path):  # noqa: F811
    folder = {"student": tiny_student, "teacher": tiny_teacher, "teacher-text": tiny_teacher}.get(role) or build_text_lm(tmp_path / "lm")
    model, prompts, pad = _prompts(role, folder, data_dir)
    assert len({int(p.input_ids.shape[0]) for p in prompts}) == 3  # two of three rows left-padded
    rows = [p for p in prompts for _ in range(2)]
    vocab = model.get_output_embeddings().weight.shape[0]
    # EOS: one id in nine, so that rows end at different steps; sampled hot, most do within 12
    eos = tuple(i for i in range(3, vocab, 9) if i != pad)
    ended_early = set()
    for temperature, suppress in ((2.0, ()), (0.0, ()), (1.0, (5, 6, 7))):
        inputs = left_padded(rows, pad, "cpu")
        hf = model.generate(**inputs, generation_config=generation_config(MAX_NEW, eos, pad, output_logits=True),
                            logits_processor=LogitsProcessorList([_sampler(len(rows), temperature, suppress)]))
        want = hf.sequences[:, inputs["input_ids"].shape[1]:]
        got, logits = decode(model, left_padded(rows, pad, "cpu"), _sampler(len(rows), temperature, suppress),
                             max_new_tokens=MAX_NEW, eos_ids=eos, pad_id=pad, output_logits=True)
        assert torch.equal(got, want), (temperature, got, want)
        assert len(logits) == len(hf.logits) == want.shape[1]
        for step, (a, b) in enumerate(zip(logits, hf.logits)):
            assert torch.equal(a, b), (temperature, step)
        if suppress:
            assert not torch.isin(got, torch.tensor(suppress)).any()
        lengths = [next((t + 1 for t, x in enumerate(row) if x in eos), len(row)) for row in got.tolist()]
        ended_early |= {n for n in lengths if n < MAX_NEW}
        if temperature == 2.0:
            assert len(set(lengths)) > 1  # rows ended at different steps
            assert all(x == pad for row, n in zip(got.tolist(), lengths) for x in row[n:])  # padding after EOS
    assert ended_early


def test_decode_stops_when_every_row_has_ended(tiny_student, data_dir):  # noqa: F811
    """Every row's first token an EOS: one step, not MAX_NEW (the loop does not run on padding)."""
    model, prompts, pad = _prompts("student", tiny_student, data_dir)
    vocab = model.get_output_embeddings().weight.shape[0]
    eos = tuple(i for i in range(vocab) if i != pad)
    got, logits = decode(model, left_padded(prompts, pad, "cpu"), _sampler(len(prompts), 1.0), max_new_tokens=MAX_NEW,
                         eos_ids=eos, pad_id=pad)
    assert got.shape == (len(prompts), 1) and logits is None
    with pytest.raises(ValueError, match="max_new_tokens must be >= 1"):
        decode(model, left_padded(prompts, pad, "cpu"), _sampler(len(prompts), 1.0), max_new_tokens=0, eos_ids=eos, pad_id=pad)

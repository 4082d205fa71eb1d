"""The vLLM rollout engine driven directly (student_worker/rollout_engine.py, models/vllm_engine.py):
the prompt ids vLLM sees are the trainer's (no second expansion of image placeholders), and its
answers follow the trainer's sampling settings. Needs vLLM (`make test-vllm`)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from models.loading import load_model, load_processor
from models.sampling import processed_logprobs
from student_fixtures import write_dataset
from student_worker.data import load_records
from student_worker.rollout import SamplingConfig, answer_logits, build_answer_batch, render_prompt

pytestmark = pytest.mark.vllm


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("vllm-data")
    write_dataset(folder, n=8, seed=0)
    return folder


@pytest.fixture(scope="module")
def engine_setup(tiny_student_s, data):
    """One engine on the s student for the tests that drive it directly."""
    from models.vllm_engine import VllmSettings
    from student_worker.rollout_engine import VllmEngine

    hf = load_model(str(tiny_student_s)).eval()
    processor = load_processor(str(tiny_student_s))
    tok = processor.tokenizer
    eos = (tok.convert_tokens_to_ids("<|im_end|>"),)
    sampling = SamplingConfig(n=2, temperature=1.0, max_new_tokens=12, eos_ids=eos, pad_id=0,
                              suppress_ids=(tok.convert_tokens_to_ids("<|image_pad|>"), tok.convert_tokens_to_ids("<|im_start|>")))
    engine = VllmEngine(str(tiny_student_s), VllmSettings(gpu_memory_utilization=0.1, max_model_len=1024, dtype="float32"),
                        hf=hf, processor=processor, sampling=sampling, seed=0, device=torch.device("cpu"))
    records = load_records(str(data / "train.jsonl"))
    prompts = [render_prompt(r, processor) for r in records]
    yield engine, hf, processor, sampling, prompts
    engine.close()


def test_prompt_ids_are_the_trainers_and_placeholders_are_not_expanded_twice(engine_setup):
    """vLLM expands the images itself; the trainer's processor-expanded ids go in collapsed, and
    what vLLM saw (every image size of the data) is the trainer's prompt, token for token."""
    from models.vllm_engine import PromptMismatch, collapse_placeholders, generate, sampling_params, vllm_prompt
    from student_worker.rollout import load_image

    engine, hf, processor, sampling, prompts = engine_setup
    pad = processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert len({p.length for p in prompts}) > 1  # the images differ in size, so in placeholder count
    params = [sampling_params(seed=1, temperature=1.0, top_p=1.0, max_tokens=2, eos_ids=sampling.eos_ids, allowed_ids=None)]
    for p in prompts:
        ids = p.input_ids.tolist()
        assert ids.count(pad) > 1 and collapse_placeholders(ids, pad).count(pad) == 1
        [sample] = generate(engine.llm, [vllm_prompt(ids, [load_image(b) for b in p.image_bytes], pad)], params)
        assert sample.prompt_ids == ids
    # a prompt whose placeholders do not match its image (one dropped) is refused, not trained on
    ids = prompts[0].input_ids.tolist()
    bad = dataclasses.replace(prompts[0], input_ids=torch.tensor(ids[: ids.index(pad)] + ids[ids.index(pad) + 1 :]))
    with pytest.raises(PromptMismatch, match="record 0"):
        engine.generate(hf, [bad], sampling, [0])


def test_answers_follow_the_trainers_sampling_settings(engine_setup):
    """n answers per prompt; each answer ends at its first EOS, kept; suppressed ids never appear;
    a prompt's samples depend on its seed, not on which prompts share the call; log-probs are the
    trainer's own recomputation of the sampling distribution."""
    engine, hf, processor, sampling, prompts = engine_setup
    # suppress the ids the model likes most, so that an unsuppressed engine would sample them
    with torch.no_grad():
        batch = build_answer_batch(prompts[:2], [[[1, 2, 3]], [[1, 2, 3]]], 0, "cpu")
        top = answer_logits(hf, batch).topk(5, dim=-1).indices.flatten().unique().tolist()
    heavy = dataclasses.replace(sampling, suppress_ids=tuple(sorted(set(sampling.suppress_ids) | set(top))))
    engine.allowed = [i for i in range(hf.get_output_embeddings().weight.shape[0]) if i not in set(heavy.suppress_ids)]
    try:
        together = engine.generate(hf, prompts[:4], heavy, [11, 12, 13, 14])
        alone = engine.generate(hf, prompts[2:3], heavy, [13])
    finally:
        engine.allowed = [i for i in range(hf.get_output_embeddings().weight.shape[0]) if i not in set(sampling.suppress_ids)]
    assert [len(a) for a in together.answers] == [2, 2, 2, 2]
    assert together.answers[2] == alone.answers[0]
    assert together.answers[0][0] != together.answers[0][1] or together.answers[1][0] != together.answers[1][1]
    eos = set(sampling.eos_ids)
    for prompt_answers in together.answers:
        for a in prompt_answers:
            assert not set(a) & set(heavy.suppress_ids)
            assert 1 <= len(a) <= sampling.max_new_tokens
            assert all(t not in eos for t in a[:-1]) and (a[-1] in eos or len(a) == sampling.max_new_tokens)
    flat = [a for answers in together.answers for a in answers]
    batch = build_answer_batch(prompts[:4], together.answers, 0, "cpu")
    with torch.no_grad():
        mine = processed_logprobs(answer_logits(hf, batch), batch.targets, heavy.suppress_ids, heavy.temperature)
    theirs = torch.tensor([lp for lps in together.logprobs for lp in lps for lp in lp])
    assert theirs.shape[0] == sum(len(a) for a in flat)
    assert float((mine - theirs).abs().max()) < 1e-3  # images resized as the trainer's processor does (some are)


def test_a_batch_larger_than_one_steps_token_budget(engine_setup):
    """400 seeded samples of ~40-token prompts exceed a scheduler step's token budget. With chunked
    prefill vLLM rewinds the generator of a request prefilled in part, which a CPU generator
    cannot do ("CPU Generator does not use offset"); whole prompts only, every sample is drawn."""
    engine, hf, processor, sampling, prompts = engine_setup
    one = dataclasses.replace(sampling, n=1, max_new_tokens=1)
    out = engine.generate(hf, prompts * 50, one, list(range(400)))
    assert len(out.answers) == 400 and all(len(a) == 1 and len(a[0]) == 1 for a in out.answers)
    again = engine.generate(hf, prompts[:1], one, [8])  # request 8 was prompt 0 with seed 8
    assert again.answers[0] == out.answers[8]

"""The scoring engine in-process: replies equal the model's own log_softmax(z / T); batches equal
single requests; teacher (Qwen3-VL) and student (Qwen2.5-VL) prompts differ but answer positions
line up; a text-only causal LM teacher works the same way. Generations decoded together equal
each decoded alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from protocol.client import make_request
from protocol.errors import ErrorCode, SopdError
from protocol.schema import GenerateRequest, ImageBlob
from teacher_fixtures import Reference, assert_matches_reference, build_text_lm, png_bytes, sha, user
from teacher_server.engine import EngineConfig, TeacherEngine

IMG_A = png_bytes(40, 56, seed=1)
IMG_B = png_bytes(64, 30, seed=2)
IMAGES = {sha(IMG_A): IMG_A, sha(IMG_B): IMG_B}


def request(messages, answers, images=(), **kw):
    kw.setdefault("logprobs_dtype", "float32")
    req = make_request(messages, answers, **kw)
    return req.model_copy(update={"images": [ImageBlob.from_bytes(b) for b in images]})


@pytest.fixture(scope="module")
def engine(tiny_teacher):
    return TeacherEngine(EngineConfig(model=str(tiny_teacher), chunk_positions=3))  # small chunks: several per answer


@pytest.fixture(scope="module")
def reference(tiny_teacher):
    return Reference(tiny_teacher)


@pytest.fixture(scope="module")
def text_lm(tmp_path_factory):
    return build_text_lm(tmp_path_factory.mktemp("text-lm"))


def _answer(engine, text):
    ids = engine.tokenizer(text, add_special_tokens=False)["input_ids"]
    assert len(ids) >= 2
    return ids


# ---------------------------------------------------------------------------------------------
# 1. Reference equality
# ---------------------------------------------------------------------------------------------


CASES = {
    "text": ([{"role": "system", "content": "be brief"}, user("what colour is the sky?")], (), 1.0, 7),
    "image": ([user("what is in the picture?", sha(IMG_A))], (IMG_A,), 2.0, 5),
    "two-images-text-first": ([user("compare these", sha(IMG_B), sha(IMG_A), images_first=False)], (IMG_B, IMG_A), 0.7, 12),
}


@pytest.mark.parametrize("case", CASES)
def test_engine_equals_reference(engine, reference, case):
    messages, imgs, temperature, k = CASES[case]
    answers = [_answer(engine, "the red car is near the house"), _answer(engine, "blue")]
    reply = engine.score([engine.prepare(request(messages, answers, imgs, temperature=temperature, top_k=k))])[0]
    assert reply.lengths == [len(a) for a in answers]
    for i, ans in enumerate(answers):
        ref = reference.logprobs(messages, IMAGES, ans, temperature)
        assert_matches_reference(reply.answer(i), ref, ans, k)


def test_full_logprobs_and_float16_topk(engine, reference):
    messages = [user("describe", sha(IMG_A))]
    ans = _answer(engine, "a small red box")
    req = request(messages, [ans], [IMG_A], temperature=1.5, top_k=20, return_full_logprobs=True, logprobs_dtype="float16")
    reply = engine.score([engine.prepare(req)])[0]
    ref = reference.logprobs(messages, IMAGES, ans, 1.5)
    assert reply.topk_logprobs.dtype == np.float16 and reply.full_logprobs.dtype == np.float16
    assert reply.full_logprobs.shape == ref.shape
    np.testing.assert_allclose(reply.full_logprobs.astype(np.float64), ref, rtol=2e-3, atol=2e-3)
    assert_matches_reference(reply.answer(0), ref, ans, 20, topk_rtol=2e-3)


def test_top_k_zero_gives_entropy_and_sampled_only(engine, reference):
    messages = [user("hello")]
    ans = _answer(engine, "good morning to you")
    reply = engine.score([engine.prepare(request(messages, [ans], temperature=3.0, top_k=0))])[0]
    assert_matches_reference(reply.answer(0), reference.logprobs(messages, {}, ans, 3.0), ans, 0)


def test_text_only_causal_lm_teacher(text_lm):
    engine = TeacherEngine(EngineConfig(model=str(text_lm), chunk_positions=4))
    reference = Reference(text_lm)
    assert not engine.is_vision and not reference.is_vision
    assert engine.vocab_size == reference.vocab_size
    messages = [{"role": "system", "content": "sys"}, {"role": "user", "content": [{"type": "text", "text": "tell me "}, {"type": "text", "text": "a story"}]}]
    answers = [_answer(engine, "once upon a time there was a king"), _answer(engine, "no")]
    reply = engine.score([engine.prepare(request(messages, answers, temperature=2.0, top_k=6))])[0]
    for i, ans in enumerate(answers):
        assert_matches_reference(reply.answer(i), reference.logprobs(messages, {}, ans, 2.0), ans, 6)
    # A text-only teacher refuses images with a 4xx-class error naming the field.
    with pytest.raises(SopdError) as e:
        engine.prepare(request([user("what?", sha(IMG_A))], [[5]], [IMG_A]))
    assert e.value.code == ErrorCode.INVALID_REQUEST and e.value.param == "messages"


# ---------------------------------------------------------------------------------------------
# 2. A mixed batch equals the same requests one by one
# ---------------------------------------------------------------------------------------------


def mixed_requests(engine):
    tok = lambda s: _answer(engine, s)  # noqa: E731
    return [
        request([user("hello there")], [tok("hi how are you"), tok("the quick brown fox jumps over the lazy dog again and again")], temperature=1.0, top_k=5),
        request([{"role": "system", "content": "be brief"}, user("what is it?", sha(IMG_A))], [tok("a car")], [IMG_A], temperature=2.0, top_k=0),
        request([user("compare", sha(IMG_B), sha(IMG_A), images_first=False)], [tok("the left one is bigger than the right one"), tok("same")], [IMG_B, IMG_A], temperature=0.7, top_k=12, return_full_logprobs=True),
        request([{"role": "system", "content": "you count"}, user("count to three please")], [tok("one two three")], temperature=4.0, top_k=1),
    ]


FIELDS = ("topk_ids", "topk_logprobs", "tail_logprob", "entropy", "sampled_logprob")


def assert_same_scores(a, b, atol=1e-5):
    assert a.lengths == b.lengths and a.top_k == b.top_k and a.temperature == b.temperature
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        if f == "topk_ids":
            # ids may swap only between (near-)tied entries
            same = x == y
            if not same.all():
                np.testing.assert_allclose(a.topk_logprobs[~same], b.topk_logprobs[~same], atol=atol, rtol=1e-5)
        else:
            np.testing.assert_allclose(x.astype(np.float64), y.astype(np.float64), atol=atol, rtol=1e-5, err_msg=f)
    assert (a.full_logprobs is None) == (b.full_logprobs is None)
    if a.full_logprobs is not None:
        np.testing.assert_allclose(a.full_logprobs, b.full_logprobs, atol=atol, rtol=1e-5)


def test_mixed_batch_equals_one_by_one(engine):
    prepared = [engine.prepare(r) for r in mixed_requests(engine)]
    # the requests really are mixed: different prompt lengths and answer lengths
    assert len({len(p.prompt_ids) for p in prepared}) == len(prepared)
    assert len({len(a) for p in prepared for a in p.request.answers}) >= 5
    batched = engine.score(prepared)
    alone = [engine.score([p])[0] for p in prepared]
    assert [r.request_id for r in batched] == [p.request.request_id for p in prepared]
    for b, s in zip(batched, alone):
        assert_same_scores(b, s)
    # and in another order
    reordered = engine.score(prepared[::-1])[::-1]
    for b, s in zip(reordered, alone):
        assert_same_scores(b, s)


def test_n_answers_of_one_prompt_equal_each_answer_alone(engine):
    msgs = [user("name a colour", sha(IMG_A))]
    answers = [_answer(engine, "red"), _answer(engine, "a very dark shade of green"), _answer(engine, "blue sky")]
    together = engine.score([engine.prepare(request(msgs, answers, [IMG_A], temperature=2.0, top_k=8))])[0]
    for i, ans in enumerate(answers):
        alone = engine.score([engine.prepare(request(msgs, [ans], [IMG_A], temperature=2.0, top_k=8))])[0]
        part = together.answer(i)
        for f in FIELDS:
            np.testing.assert_allclose(np.asarray(getattr(part, f), np.float64), np.asarray(getattr(alone, f), np.float64), atol=1e-5, rtol=1e-5, err_msg=f)


# ---------------------------------------------------------------------------------------------
# 4. Teacher (Qwen3-VL) and student (Qwen2.5-VL) prompts differ; answer positions line up
# ---------------------------------------------------------------------------------------------


def test_teacher_and_student_prompts_differ_but_answer_positions_line_up(engine, reference, tiny_student):
    student = Reference(tiny_student)
    assert engine.model.config.model_type == "qwen3_vl" and student.model.config.model_type == "qwen2_5_vl"
    messages = [user("what is in the picture?", sha(IMG_A))]

    # The student's prompt, rendered by the student's own processor.
    s_enc = student.prompt(messages, IMAGES)
    s_ids = s_enc["input_ids"][0].tolist()
    s_image_tokens = s_ids.count(student.model.config.image_token_id)
    # The teacher's prompt, as the engine renders it, and as the teacher's processor renders it.
    answer = student.tokenizer("a red square on a black floor", add_special_tokens=False)["input_ids"]
    prepared = engine.prepare(request(messages, [answer], [IMG_A], temperature=2.0, top_k=5))
    t_ids = prepared.prompt_ids
    assert t_ids == reference.prompt(messages, IMAGES)["input_ids"][0].tolist()
    t_image_tokens = t_ids.count(engine.image_token_id)
    assert s_image_tokens > 0 and t_image_tokens > 0
    assert t_image_tokens != s_image_tokens, "patch 16 vs 14 should give different image-token counts"
    assert len(t_ids) != len(s_ids)

    # Student side: its own logits at the positions predicting each answer token.
    with torch.no_grad():
        s_full = torch.cat([s_enc["input_ids"], torch.tensor([answer])], 1)
        s_logits = student.model(input_ids=s_full, attention_mask=torch.ones_like(s_full), pixel_values=s_enc["pixel_values"], image_grid_thw=s_enc["image_grid_thw"]).logits[0]
    s_pos = s_logits[len(s_ids) - 1 : len(s_ids) - 1 + len(answer)]
    assert s_pos.shape[0] == len(answer)
    assert (s_full[0, len(s_ids) :] == torch.tensor(answer)).all()

    # Teacher side: one reply row per answer token, equal to the reference at exactly those positions.
    reply = engine.score([prepared])[0]
    assert reply.lengths == [len(answer)] and reply.sampled_logprob.shape == (len(answer),)
    t_ref = reference.logprobs(messages, IMAGES, answer, 2.0)
    np.testing.assert_allclose(reply.sampled_logprob, t_ref[np.arange(len(answer)), answer], atol=1e-4)
    # ... and not at positions shifted by one (the alignment is what is being checked).
    with torch.no_grad():
        enc = reference.prompt(messages, IMAGES)
        full = torch.cat([enc["input_ids"], torch.tensor([answer])], 1)
        mm = torch.cat([enc["mm_token_type_ids"], torch.zeros((1, len(answer)), dtype=enc["mm_token_type_ids"].dtype)], 1)
        logits = reference.model(input_ids=full, attention_mask=torch.ones_like(full), mm_token_type_ids=mm, pixel_values=enc["pixel_values"], image_grid_thw=enc["image_grid_thw"]).logits[0].double()
    pl, L = len(t_ids), len(answer)
    aligned = torch.log_softmax(logits[pl - 1 : pl - 1 + L] / 2.0, -1).numpy()[np.arange(L), answer]
    one_late = torch.log_softmax(logits[pl : pl + L] / 2.0, -1).numpy()[np.arange(L), answer]
    one_early = torch.log_softmax(logits[pl - 2 : pl - 2 + L] / 2.0, -1).numpy()[np.arange(L), answer]
    np.testing.assert_allclose(reply.sampled_logprob, aligned, atol=1e-4)
    assert not np.allclose(reply.sampled_logprob, one_late, atol=1e-2)
    assert not np.allclose(reply.sampled_logprob, one_early, atol=1e-2)
    # Both sides read the answer ids as the same tokens.
    assert student.tokenizer.decode(answer) == engine.tokenizer.decode(answer)
    assert s_pos.shape[-1] == student.vocab_size and reply.answer(0).topk_ids.max() < engine.vocab_size


# ---------------------------------------------------------------------------------------------
# Engine-side checks that need the model
# ---------------------------------------------------------------------------------------------


def test_prepare_rejects_what_needs_the_model(engine):
    v = engine.vocab_size
    with pytest.raises(SopdError) as e:
        engine.prepare(request([user("x")], [[1, 2, v]]))
    assert e.value.param == "answers[0][2]" and str(v) in e.value.message
    with pytest.raises(SopdError) as e:
        engine.prepare(request([user("x")], [[1, 2]], top_k=engine.config.max_top_k + 1))
    assert e.value.param == "top_k"
    unseen = png_bytes(8, 8, seed=99)
    with pytest.raises(SopdError) as e:
        engine.prepare(request([user("x", sha(unseen))], [[1, 2]]))
    assert e.value.code == ErrorCode.IMAGE_NOT_FOUND and e.value.param == "messages[0].content[0]"


def test_image_cached_by_hash_gives_identical_scores(engine):
    img = png_bytes(33, 47, seed=5)
    msgs = [user("and this?", sha(img))]
    ans = _answer(engine, "a striped cat")
    first = engine.score([engine.prepare(request(msgs, [ans], [img], temperature=2.0, top_k=5))])[0]
    assert sha(img) in engine.images
    second = engine.score([engine.prepare(request(msgs, [ans], (), temperature=2.0, top_k=5))])[0]
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(first, f), getattr(second, f), err_msg=f)


def test_images_over_the_cache_are_decoded_into_the_request(tiny_teacher, engine):
    """A cache that holds one image: a request with two is scored as with a big cache, and so is
    one that carries a new image next to one held by hash (the new one evicts the held one)."""
    small = TeacherEngine(EngineConfig(model=str(tiny_teacher), chunk_positions=3, image_cache_bytes=1))
    img_c = png_bytes(30, 30, seed=3)
    msgs = [user("compare", sha(IMG_A), sha(IMG_B))]
    ans = _answer(small, "the left one")
    kw = dict(temperature=2.0, top_k=5)
    got = small.score([small.prepare(request(msgs, [ans], (IMG_A, IMG_B), **kw))])[0]
    want = engine.score([engine.prepare(request(msgs, [ans], (IMG_A, IMG_B), **kw))])[0]
    assert len(small.images) == 1 and sha(IMG_B) in small.images
    mixed = [user("compare", sha(IMG_B), sha(img_c))]
    got_mixed = small.score([small.prepare(request(mixed, [ans], (img_c,), **kw))])[0]
    want_mixed = engine.score([engine.prepare(request(mixed, [ans], (IMG_B, img_c), **kw))])[0]
    for a, b in ((got, want), (got_mixed, want_mixed)):
        for f in ("topk_logprobs", "tail_logprob", "entropy", "sampled_logprob"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-5, rtol=0, err_msg=f)


def test_feature_cache_of_zero_recomputes_every_image_and_scores_alike(tiny_teacher, engine, monkeypatch):
    """`--feature-cache-entries 0`: the vision tower runs for the image on every request (as a
    co-located trainer's teacher does), and the scores are those of the caching engine."""
    uncached = TeacherEngine(EngineConfig(model=str(tiny_teacher), chunk_positions=3, feature_cache_entries=0))
    img = png_bytes(36, 44, seed=9)
    msgs = [user("what now?", sha(img))]
    kw = dict(temperature=2.0, top_k=5)
    for e, runs_wanted in ((uncached, 2), (engine, 1)):
        tower, runs = e.model.model.get_image_features, []
        monkeypatch.setattr(e.model.model, "get_image_features", lambda *a, _t=tower, **k: runs.append(1) or _t(*a, **k))
        ans = _answer(e, "straight ahead")
        got = [e.score([e.prepare(request(msgs, [ans], [img] if i == 0 else (), **kw))])[0] for i in range(2)]
        assert len(runs) == runs_wanted, e.config.feature_cache_entries
        if e is engine:
            for a, b in zip(got, want):
                for f in ("topk_logprobs", "tail_logprob", "entropy", "sampled_logprob"):
                    np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-5, rtol=0, err_msg=f)
        want = got


# ---------------------------------------------------------------------------------------------
# Generation: a batch decoded together equals each request decoded alone
# ---------------------------------------------------------------------------------------------


def _generate_request(messages, images=(), **kw) -> GenerateRequest:
    return GenerateRequest(messages=messages, images=[ImageBlob.from_bytes(b) for b in images], **kw)


def _assert_same_answers(got, want):
    assert [(a.token_ids, a.text, a.finish_reason) for a in got.answers] == [(a.token_ids, a.text, a.finish_reason) for a in want.answers]
    np.testing.assert_allclose([a.mean_logprob for a in got.answers], [a.mean_logprob for a in want.answers], atol=1e-4)


def test_generations_decoded_together_equal_each_decoded_alone(engine, text_lm):
    """Prompts of different lengths, with and without images, greedy and seeded samples at two
    temperatures and two max_new_tokens: one left-padded `generate` call per (max_new_tokens,
    temperature) group, and every request gets the answers it gets alone."""
    requests = [
        _generate_request([user("what colour is the sky?")], max_new_tokens=8),
        _generate_request([user("what is in the picture?", sha(IMG_A))], [IMG_A], max_new_tokens=8, n=2),
        _generate_request([user("compare these", sha(IMG_B), sha(IMG_A), images_first=False)], [IMG_B], max_new_tokens=8),
        _generate_request([user("describe it", sha(IMG_B))], max_new_tokens=8, temperature=1.5, seed=3, n=2),
        _generate_request([{"role": "system", "content": "be brief"}, user("go on")], max_new_tokens=8, temperature=1.5, seed=4, n=3),
        _generate_request([user("pick one", sha(IMG_A))], max_new_tokens=8, temperature=0.7, seed=5),
        _generate_request([user("short answer please")], max_new_tokens=5),
    ]
    prepared = [engine.prepare_generation(r) for r in requests]
    assert len({len(p.prompt_ids) for p in prepared}) >= 5  # rows of different lengths: most are left-padded
    calls: list[int] = []
    engine.on_generate = calls.append
    try:
        together = engine.generate(prepared)
        assert calls == [3, 5, 1, 1]  # rows per call: greedy 8 (one row each), T=1.5 (2 + 3 samples), T=0.7, greedy 5
        alone = [engine.generate([p])[0] for p in prepared]
    finally:
        engine.on_generate = None
    assert [r.request_id for r in together] == [r.request_id for r in requests]
    for got, want, req in zip(together, alone, requests):
        assert len(got.answers) == req.n
        _assert_same_answers(got, want)
    assert len({tuple(a.token_ids) for a in together[4].answers}) > 1  # samples, not one answer copied
    # the batcher's call: score and generate requests interleaved, each reply in its place
    score = engine.prepare(request([user("hi")], [_answer(engine, "hello there")]))
    mixed = engine.run([prepared[1], score, prepared[3]])
    _assert_same_answers(mixed[0], alone[1])
    _assert_same_answers(mixed[2], alone[3])
    assert_same_scores(mixed[1], engine.score([score])[0])

    lm = TeacherEngine(EngineConfig(model=str(text_lm)))  # a text-only teacher: no M-RoPE, no mm_token_type_ids
    texts = [_generate_request([user("hello")], max_new_tokens=6), _generate_request([user("a much longer question, isn't it?")], max_new_tokens=6)]
    lm_prepared = [lm.prepare_generation(r) for r in texts]
    for got, p in zip(lm.generate(lm_prepared), lm_prepared):
        _assert_same_answers(got, lm.generate([p])[0])

"""The shared-prompt path (each prompt once, its KV cache repeated for n answers) gives the same
numbers as one row per prompt+answer and as the model's own full forward."""

import pytest

from teacher_fixtures import Reference, assert_matches_reference, build_text_lm, sha, user
from teacher_server.engine import EngineConfig, TeacherEngine
from test_engine import IMG_A, IMG_B, _answer, assert_same_scores, mixed_requests, request


def engines(model_dir):
    return {mode: TeacherEngine(EngineConfig(model=str(model_dir), share_prompt=mode, chunk_positions=5)) for mode in ("always", "never")}


@pytest.fixture(scope="module")
def vl(tiny_teacher):
    return engines(tiny_teacher)


@pytest.mark.parametrize("role", ["teacher", "student"])  # Qwen3-VL and Qwen2.5-VL: both M-RoPE variants
def test_shared_equals_flat_on_a_mixed_batch(role, vl, tiny_student):
    e = vl if role == "teacher" else engines(tiny_student)
    reqs = mixed_requests(e["never"])
    flat = e["never"].score([e["never"].prepare(r) for r in reqs])
    shared = e["always"].score([e["always"].prepare(r) for r in reqs])
    for a, b in zip(shared, flat):
        assert_same_scores(a, b)


def test_shared_equals_reference_with_images(vl, tiny_teacher):
    ref = Reference(tiny_teacher)
    eng = vl["always"]
    msgs = [user("compare", sha(IMG_B), sha(IMG_A), images_first=False)]
    answers = [_answer(eng, "the left one"), _answer(eng, "a much longer answer about the right one"), _answer(eng, "ok")]
    reply = eng.score([eng.prepare(request(msgs, answers, [IMG_B, IMG_A], temperature=2.0, top_k=6))])[0]
    images = {sha(IMG_A): IMG_A, sha(IMG_B): IMG_B}
    for i, ans in enumerate(answers):
        assert_matches_reference(reply.answer(i), ref.logprobs(msgs, images, ans, 2.0), ans, 6)


def test_shared_equals_reference_on_a_text_only_lm(tmp_path_factory):
    path = build_text_lm(tmp_path_factory.mktemp("text-lm-shared"))
    eng = TeacherEngine(EngineConfig(model=str(path), share_prompt="always"))
    ref = Reference(path)
    msgs = [{"role": "system", "content": "be brief"}, user("what colour is the sky?")]
    answers = [_answer(eng, "blue"), _answer(eng, "it is blue during the day")]
    reply = eng.score([eng.prepare(request(msgs, answers, temperature=1.5, top_k=4))])[0]
    for i, ans in enumerate(answers):
        assert_matches_reference(reply.answer(i), ref.logprobs(msgs, {}, ans, 1.5), ans, 4)


def test_auto_shares_only_when_it_saves_tokens(vl):
    eng = TeacherEngine.__new__(TeacherEngine)  # the policy needs only the config
    eng.config = EngineConfig(model="unused", share_prompt="auto")
    base = vl["never"]
    long_prompt = base.prepare(request([user("word " * 80)], [_answer(base, "yes it is")] * 8))
    one_answer = base.prepare(request([user("hi")], [_answer(base, "a long answer that goes on and on for a while")]))
    assert eng._share_prompts([long_prompt])  # 8 answers after a long prompt: share
    assert not eng._share_prompts([one_answer])  # one answer: two passes would only cost more


def test_text_only_batch_after_an_image_batch(vl):
    """The model keeps M-RoPE offsets as state (`rope_deltas`); a later batch without images must
    not reuse the offsets of an earlier one (found by the HTTP concurrency test)."""
    shared, flat = vl["always"], vl["never"]
    with_image = request([user("what is it?", sha(IMG_A))], [_answer(shared, "a car"), _answer(shared, "a red car")], [IMG_A])
    text = request([user("hello there")], [_answer(shared, "hi how are you"), _answer(shared, "hi")], temperature=1.0, top_k=5)
    shared.score([shared.prepare(with_image)])
    assert_same_scores(shared.score([shared.prepare(text)])[0], flat.score([flat.prepare(text)])[0])

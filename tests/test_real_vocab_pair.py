"""The paper's pair on the real Qwen vocabularies: a Qwen3-VL teacher (which adds <think>, </think>
and more to Qwen2.5's tokens) and a Qwen2.5-VL student are compatible as a superset, not identical,
and the attach check accepts it by default with one warning, then keeps the student off the ids it
does not share."""

import pytest

from protocol.fingerprint import compare, tokenizer_vocab
from protocol.schema import Message
from models.loading import load_model, load_processor
from student_worker.teacher import AttachError, attach_check
from teacher_server.local import LocalTeacher

HELLO_WORLD = [9707, 1879]  # "Hello world" in the real Qwen vocabulary


@pytest.fixture(scope="module")
def pair(qwen_vocab_teacher, qwen_vocab_student):
    teacher = LocalTeacher(qwen_vocab_teacher)
    student_tok = load_processor(qwen_vocab_student).tokenizer
    rows = load_model(qwen_vocab_student).get_output_embeddings().weight.shape[0]
    yield teacher, student_tok, rows
    teacher.close()


def test_teacher_vocabulary_is_a_strict_superset(pair):
    teacher, student_tok, _ = pair
    vocab, special = tokenizer_vocab(student_tok)
    tv = teacher.vocab()
    report = compare(vocab, tv.vocab, special, tv.special_tokens)
    assert report.status == "superset"
    extra = {t for t in tv.vocab if t not in vocab}
    assert {"<think>", "</think>"} <= extra and report.extra_in_teacher == len(extra)


def test_attach_accepts_the_superset_with_a_warning_and_suppresses_teacher_only_ids(pair):
    teacher, student_tok, rows = pair
    info = teacher.info()
    kw = dict(student_rows=rows, full_logprobs=False, needs_images=True)
    with pytest.raises(AttachError, match="--strict-tokenizer refuses"):
        attach_check(info, teacher.vocab, student_tok, strict=True, **kw)
    attached = attach_check(info, teacher.vocab, student_tok, **kw)
    # one line naming the teacher-only ids, and saying they are never sampled
    assert "\n" not in attached.warning and "the student never samples them" in attached.warning
    assert "151667 <think>, 151668 </think>" in attached.warning
    suppress = set(attached.suppress)
    think = teacher.vocab().vocab["<think>"]
    assert think == 151667 and think in suppress  # the student must never sample it
    assert not suppress & set(student_tok.get_vocab().values())  # every shared token stays available
    assert max(suppress) == rows - 1  # and the padded embedding rows past the tokenizer


def test_student_ids_are_scored_by_the_teacher_as_the_same_tokens(pair):
    teacher, student_tok, _ = pair
    ids = student_tok("Hello world", add_special_tokens=False)["input_ids"]
    assert ids == HELLO_WORLD and teacher.tokenize("Hello world").ids == HELLO_WORLD
    reply = teacher.score([Message(role="user", content="Say hello")], [ids], temperature=2.0, top_k=4)
    assert reply.lengths == [2] and reply.topk_ids.shape == (2, 4)
    assert teacher.detokenize(ids).text == "Hello world"

"""`POST /v1/generate` over real HTTP (uvicorn on 127.0.0.1, a free port) and `sopd teacher label`.

The teacher's greedy answer equals the one the student path (`render_prompt` + `generate`)
computes on the same model folder, token for token, and its confidence is the mean log-prob of the
raw logits that path returns; a seeded sample is the student path's sample of the same seed; bad
requests get a 4xx naming the field and the server then answers; `LocalTeacher.generate` is the
server's; the label command writes a file the trainer loads, with the endpoint's answers as the
references (its concurrent requests decoded together), and its filters drop exactly the records
the endpoint's numbers say.
"""

from __future__ import annotations

import contextlib
import io
import json
import re

import httpx
import numpy as np
import pytest
import torch

from models.loading import load_model, load_processor
from models.special_tokens import forbidden_answer_ids
from protocol.client import TeacherClient
from protocol.errors import ErrorCode, SopdError
from sopd import cli
from student_fixtures import data_dir  # noqa: F401 (fixture)
from student_worker.data import load_records
from student_worker.rollout import SamplingConfig, generate, render_prompt, teacher_messages
from student_worker.student import eos_and_pad
from task.answer import parse_answer
from teacher_fixtures import png_bytes, sha, user
from teacher_server.engine import EngineConfig
from teacher_server.local import LocalTeacher
from teacher_server.serve import BackgroundServer, ServeConfig

MAX_NEW = 10
MAX_ANSWERS = 4


@pytest.fixture(scope="module")
def server(tiny_teacher):
    engine = EngineConfig(model=str(tiny_teacher), max_new_tokens=MAX_NEW, max_answers=MAX_ANSWERS)
    with BackgroundServer(ServeConfig(engine, port=0)) as s:
        yield s


@pytest.fixture(scope="module")
def client(server):
    with TeacherClient(server.url) as c:
        yield c


@pytest.fixture(scope="module")
def records(data_dir):  # noqa: F811
    return load_records(data_dir / "train.jsonl", limit=3)


@pytest.fixture(scope="module")
def student_path(tiny_teacher):
    """The teacher's folder loaded as the trainer loads a student: model, processor, sampling."""
    model = load_model(str(tiny_teacher), dtype="float32", device="cpu")
    processor = load_processor(str(tiny_teacher))
    tok = processor.tokenizer
    eos, pad = eos_and_pad(model, tok)
    return model, processor, dict(max_new_tokens=MAX_NEW, eos_ids=eos, pad_id=pad, suppress_ids=tuple(forbidden_answer_ids(tok)))


def test_greedy_answer_equals_the_student_paths_on_the_same_model(client, records, student_path):
    model, processor, sampling = student_path
    for record in records:
        messages, images = teacher_messages(record)
        reply = client.generate(messages, images=images, max_new_tokens=MAX_NEW)
        [[want]], [[logits]] = generate(model, [render_prompt(record, processor)], SamplingConfig(**sampling), seeds=None, return_logits=True)
        [got] = reply.answers
        assert got.token_ids == want
        stop = want[-1] in sampling["eos_ids"]
        assert got.finish_reason == ("stop" if stop else "length") and (stop or len(want) == MAX_NEW)
        confidence = torch.log_softmax(logits.double(), -1)[torch.arange(len(want)), want].mean().item()
        assert got.mean_logprob == pytest.approx(confidence, abs=1e-4)
        assert got.text == processor.tokenizer.decode(want[:-1] if stop else want)
        assert not set(want) & set(sampling["suppress_ids"])


def test_a_seeded_sample_is_the_student_paths_sample_of_that_seed(client, records, student_path):
    model, processor, sampling = student_path
    messages, images = teacher_messages(records[0])
    reply = client.generate(messages, images=images, max_new_tokens=MAX_NEW, temperature=1.5, seed=7, n=3)
    [want] = generate(model, [render_prompt(records[0], processor)], SamplingConfig(n=3, temperature=1.5, **sampling), seeds=[7])
    assert [a.token_ids for a in reply.answers] == want
    assert len({tuple(a) for a in want}) > 1  # three samples, not one answer three times
    again = client.generate(messages, images=images, max_new_tokens=MAX_NEW, temperature=1.5, seed=7, n=3)
    assert [a.token_ids for a in again.answers] == want


def test_bad_requests_are_4xx_naming_the_field_and_the_server_then_answers(server):
    img = png_bytes(30, 30, seed=9)
    ok = {"messages": [user("Where should the robot go?")], "max_new_tokens": 4}
    info = httpx.get(server.url + "/v1/info").json()
    assert info["limits"]["max_new_tokens"] == MAX_NEW
    bad = [
        ({**ok, "temperature": -0.5}, 400, "invalid_request", "temperature"),
        ({**ok, "max_new_tokens": MAX_NEW + 1}, 400, "invalid_request", "max_new_tokens"),
        ({**ok, "n": MAX_ANSWERS + 1}, 400, "invalid_request", "n"),
        ({**ok, "top_k": 5}, 400, "invalid_request", "top_k"),  # a score field: unknown here
        ({**ok, "messages": [user("look", sha(img))]}, 409, "image_not_found", "messages[0].content[0]"),
        ({**ok, "messages": [*ok["messages"], {"role": "assistant", "content": "hi"}]}, 400, "invalid_request", "messages[1]"),
    ]
    for body, status, code, param in bad:
        r = httpx.post(server.url + "/v1/generate", json=body)
        assert (r.status_code, r.json()["error"]["code"], r.json()["error"]["param"]) == (status, code, param), r.text
    r = httpx.post(server.url + "/v1/generate", content=b"hello", headers={"content-type": "text/plain"})
    assert r.status_code == 415
    r = httpx.post(server.url + "/v1/generate", json=ok)
    assert r.status_code == 200 and len(r.json()["answers"][0]["token_ids"]) <= 4
    metrics = httpx.get(server.url + "/metrics").text
    assert re.search(r'sopd_generate_requests_total\{code="image_not_found"\} 1\.0', metrics)


def test_the_client_raises_a_refusal_at_once_and_resends_images_it_was_told_are_missing(client, records):
    messages, images = teacher_messages(records[1])
    with pytest.raises(SopdError) as e:
        client.generate(messages, images=images, max_new_tokens=MAX_NEW + 1)
    assert e.value.is_refusal and e.value.code == ErrorCode.INVALID_REQUEST and e.value.param == "max_new_tokens"
    first = client.generate(messages, images=images, max_new_tokens=4)  # the bytes go once ...
    assert client.generate(messages, images=images, max_new_tokens=4).answers == first.answers  # ... then the hash alone


def test_local_teacher_generates_what_the_server_does(tiny_teacher, client, records):
    messages, images = teacher_messages(records[2])
    want = client.generate(messages, images=images, max_new_tokens=6, temperature=1.0, seed=3, n=2).answers
    with LocalTeacher(tiny_teacher, max_new_tokens=MAX_NEW) as local:
        got = local.generate(messages, images=images, max_new_tokens=6, temperature=1.0, seed=3, n=2).answers
        assert local.info().limits.max_new_tokens == MAX_NEW
    assert [a.token_ids for a in got] == [a.token_ids for a in want]
    np.testing.assert_allclose([a.mean_logprob for a in got], [a.mean_logprob for a in want], atol=1e-5)


def _generate_counts(server) -> tuple[float, float]:
    """(HF generate calls, generate requests answered) so far, from /metrics."""
    text = httpx.get(server.url + "/metrics").text
    calls = re.search(r"^sopd_generate_batch_rows_count (\S+)$", text, re.M)
    answered = re.search(r'^sopd_generate_requests_total\{code="ok"\} (\S+)$', text, re.M)
    return float(calls.group(1)), float(answered.group(1))


def _label(server, data, out, *flags) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main(["teacher", "label", "--teacher", server.url, "--data", str(data), "--out", str(out), "--max-new-tokens", "8", *flags])
    return code, buf.getvalue()


def test_label_writes_what_the_trainer_loads_and_its_filters_drop_by_the_endpoints_numbers(server, client, data_dir, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.setattr("sys.argv", ["sopd", "teacher", "label"])  # (cli registers by argv)
    data = data_dir / "train.jsonl"
    prompts = load_records(data)
    answers = []
    for r in prompts:
        messages, images = teacher_messages(r)
        answers.append(client.generate(messages, images=images, max_new_tokens=8).answers[0])
    kept = [a for a in answers if a.text.strip()]

    out = tmp_path / "elsewhere" / "labelled.jsonl"  # another folder: image paths must be rewritten
    calls_before, answered_before = _generate_counts(server)
    code, printed = _label(server, data, out)
    assert code == 0
    calls, answered = _generate_counts(server)
    assert answered - answered_before == len(prompts) and calls - calls_before < len(prompts)  # the label command's concurrent requests were decoded together
    labelled = load_records(out)
    assert [r.reference for r in labelled] == [a.text for a in kept]
    assert [r.prompt for r in labelled] == [p.prompt for p, a in zip(prompts, answers) if a.text.strip()]
    assert [r.images for r in labelled] == [p.images for p, a in zip(prompts, answers) if a.text.strip()]
    first = json.loads(out.read_text().splitlines()[0])
    assert first["teacher"]["mean_logprob"] == pytest.approx(kept[0].mean_logprob, abs=1e-4)  # decoded in another batch
    assert f"labelled {len(kept)} of {len(prompts)} records" in printed

    confidences = sorted(a.mean_logprob for a in kept)  # the threshold halfway between two: batch-mates move a value by ~1e-7
    threshold = (confidences[len(kept) // 2 - 1] + confidences[len(kept) // 2]) / 2
    code, printed = _label(server, data, out, "--min-confidence", str(threshold))
    low = sum(a.mean_logprob < threshold for a in kept)
    assert code == 0 and 0 < low < len(kept)
    assert len(load_records(out)) == len(kept) - low
    assert f"labelled {len(kept) - low} of {len(prompts)} records" in printed and f"{low} below --min-confidence" in printed

    code, printed = _label(server, data, out, "--require-parse", "navigation")
    unparseable = sum(parse_answer(a.text).action is None for a in kept)
    assert code == 0 and f"{unparseable} unparseable" in printed
    assert len(out.read_text().splitlines()) == len(kept) - unparseable


def test_label_exit_codes(server, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("sys.argv", ["sopd", "teacher", "label"])
    missing = cli.main(["teacher", "label", "--teacher", server.url, "--data", str(tmp_path / "none.jsonl"), "--out", str(tmp_path / "o.jsonl")])
    (tmp_path / "p.jsonl").write_text(json.dumps({"messages": [user("hi")]}) + "\n")
    refused = cli.main(["teacher", "label", "--teacher", server.url, "--data", str(tmp_path / "p.jsonl"), "--out", str(tmp_path / "o.jsonl"),
                        "--max-new-tokens", str(MAX_NEW + 1)])
    assert (missing, refused) == (2, 2)
    assert "max_new_tokens" in capsys.readouterr().err
    assert not (tmp_path / "o.jsonl").exists() and not (tmp_path / "o.jsonl.tmp").exists()
    unreachable = cli.main(["teacher", "label", "--teacher", "http://127.0.0.1:9", "--data", str(tmp_path / "p.jsonl"),
                            "--out", str(tmp_path / "o.jsonl"), "--timeout", "1"])
    assert unreachable == 3

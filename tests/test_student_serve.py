"""`sopd student serve`: one live server per module on a tiny student taught to answer one image.

The student (size xs) is first trained, for a few seconds, to write one fixed five-part answer for
one picture, so a valid request has an action to parse: image in -> the student's own greedy
answer -> the action, through the real server on a real socket.
"""

from __future__ import annotations

import base64
import io
import shutil
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import torch
from PIL import Image

from sopd.student_serve import StudentServeConfig, background_server
from student_worker.policy import PolicyConfig, StudentPolicy
from student_worker.rollout import answer_logits, build_answer_batch
from task.answer import Answer, format_answer
from task.render import png_bytes
from task.synth import scene_at

TOKEN = "student-secret"
ANSWER = Answer("ahead", "stays", "closed", "Turn Left", "turn")  # short: the tiny tokenizer spells it in ~50 tokens
IMAGE = png_bytes(scene_at(0, "Stop", seed=0), 112)
MAX_IMAGE_BYTES = 200_000


@pytest.fixture(scope="module")
def taught_student(tiny_student, tmp_path_factory) -> Path:
    """A copy of the xs student whose greedy answer to IMAGE is format_answer(ANSWER) (~4 s)."""
    out = tmp_path_factory.mktemp("taught-student") / "model"
    shutil.copytree(tiny_student, out)
    torch.manual_seed(0)
    policy = StudentPolicy(PolicyConfig(str(out), max_new_tokens=64))
    text = format_answer(ANSWER)
    ids = policy.tokenizer(text, add_special_tokens=False)["input_ids"] + [policy.eos_ids[0]]
    prompt = policy.prepare(IMAGE)
    batch = build_answer_batch([prompt], [[ids]], policy.pad_id, "cpu")
    model = policy.model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for step in range(1, 151):
        loss = torch.nn.functional.cross_entropy(answer_logits(model, batch), batch.targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step >= 50 and step % 10 == 0 and loss.item() < 0.1:
            model.eval()
            if policy.run([prompt])[0].text == text:
                break
            model.train()
    else:
        pytest.fail("the tiny student did not learn the fixed answer in 150 steps")
    model.save_pretrained(out)
    return out


@pytest.fixture(scope="module")
def server(taught_student):
    # A long window so concurrent requests surely meet in one batch; requests alone pay it once.
    config = StudentServeConfig(PolicyConfig(str(taught_student), max_new_tokens=64), port=0, token=TOKEN, max_batch=4,
                                max_wait_ms=200, max_image_bytes=MAX_IMAGE_BYTES, max_image_pixels=512 * 512)
    with background_server(config) as s:
        yield s


@pytest.fixture(scope="module")
def http(server):
    """One client for the module (a new httpx client builds an SSL context: ~0.1 s a request)."""
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


def act(http, body=None, *, token: str | None = TOKEN, headers: dict | None = None, **kw) -> httpx.Response:
    headers = {**({"Authorization": f"Bearer {token}"} if token else {}), **(headers or {})}
    return http.post("/v1/act", json=body, headers=headers, **kw)


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def test_a_valid_request_gets_the_answer_and_its_parsed_action(http):
    r = act(http, {"image": b64(IMAGE), "request_id": "frame-1"})
    assert r.status_code == 200, r.text
    reply = r.json()
    assert reply["request_id"] == "frame-1"
    assert reply["text"] == format_answer(ANSWER)
    assert reply["action"] == ANSWER.action and reply["problems"] == []
    assert reply["parts"]["perception"].startswith(ANSWER.perception)
    assert reply["answer_tokens"] > 0 and reply["batch_size"] == 1


def _png(w: int, h: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (10, 20, 30)).save(buf, "PNG")
    return buf.getvalue()


@pytest.mark.parametrize("body,status,param", [
    ({"text": "what now?"}, 400, "image"),  # missing field
    ({"image": b64(b"this is not an image")}, 400, "image"),
    ({"image": b64(b"\0" * (MAX_IMAGE_BYTES + 1))}, 413, "image"),  # too large a file
    ({"image": b64(_png(1024, 1024))}, 400, "image"),  # too many pixels
    ({"image": b64(IMAGE), "text": ""}, 400, "text"),
    ({"image": b64(IMAGE), "steering": 0.3}, 400, "steering"),  # a field the request does not have
], ids=["missing", "not-an-image", "too-large", "too-many-pixels", "empty-text", "unknown-field"])
def test_bad_input_is_a_4xx_naming_the_field(http, body, status, param):
    r = act(http, body)
    assert r.status_code == status, r.text
    assert r.json()["error"]["param"] == param


def test_the_server_answers_after_bad_input(http):
    assert act(http, content=b"{not json", headers={"Content-Type": "application/json"}).status_code == 400
    assert act(http, content=b"x", headers={"Content-Type": "text/plain"}).status_code == 415
    r = act(http, {"image": b64(IMAGE)})
    assert r.status_code == 200 and r.json()["action"] == ANSWER.action


def test_a_token_is_required_but_not_for_health(http):
    r = act(http, {"image": b64(IMAGE)}, token=None)
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
    assert act(http, {"image": b64(IMAGE)}, token="wrong").status_code == 401
    assert http.get("/healthz").status_code == 200


def test_concurrent_requests_share_one_generate_call(server, http):
    replies, start = [], threading.Barrier(4)

    def one():
        with httpx.Client(base_url=server.url, timeout=60) as own:  # a client per thread, all sent at once
            start.wait()
            replies.append(act(own, {"image": b64(IMAGE)}))

    threads = [threading.Thread(target=one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [r.status_code for r in replies] == [200] * 4
    sizes = [r.json()["batch_size"] for r in replies]
    assert max(sizes) >= 2, sizes
    # batched or not, each request gets the answer it gets alone (greedy, same weights)
    assert all(r.json()["action"] == ANSWER.action for r in replies)
    metrics = http.get("/metrics", headers={"Authorization": f"Bearer {TOKEN}"}).text
    count = next(float(line.split()[-1]) for line in metrics.splitlines() if line.startswith("sopd_student_batch_requests_count"))
    ok = next(float(line.split()[-1]) for line in metrics.splitlines() if line.startswith('sopd_student_requests_total{code="ok"}'))
    assert count < ok  # fewer generate calls than answered requests


def test_the_fps_benchmark_runs_at_its_smallest_size(server):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import student_fps

    load = student_fps.measure(server.url, TOKEN, IMAGE, requests=2, concurrency=2)
    assert load.frames == 2 and load.fps > 0 and len(load.latencies) == 2
    assert all(a == ANSWER.action for a in load.actions)


def test_a_model_that_fails_to_load_answers_503_and_says_why(tmp_path):
    from fastapi.testclient import TestClient

    from sopd.student_serve import StudentService, create_app

    def boom(config):
        raise OSError(f"no model at {config.model}")

    failed = []
    service = StudentService(StudentServeConfig(PolicyConfig(str(tmp_path / "missing"))), policy_factory=boom, on_load_error=failed.append)
    with TestClient(create_app(service)) as client:
        for _ in range(100):  # the load runs on a thread: wait for its outcome
            if client.get("/readyz").json()["status"] != "loading":
                break
            threading.Event().wait(0.02)
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["status"] == "failed" and "no model at" in ready.json()["error"]
        r = client.post("/v1/act", json={"image": b64(IMAGE)})
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready" and "no model at" in r.json()["error"]["message"]
    assert len(failed) == 1 and "no model at" in failed[0]


def test_serve_refuses_an_unreadable_token_file_with_exit_2(tmp_path, monkeypatch, caplog):
    from sopd.cli import main

    monkeypatch.setattr(sys, "argv", ["sopd"])  # main() rewrites it
    code = main(["student", "serve", "--model", str(tmp_path), "--student-token-file", str(tmp_path / "no-such-token")])
    assert code == 2 and "no-such-token" in caplog.text


def test_past_max_queue_a_request_is_refused_at_the_door_with_retry_after(taught_student):
    config = StudentServeConfig(PolicyConfig(str(taught_student), max_new_tokens=64), port=0, max_queue=1, max_wait_ms=0)
    with background_server(config) as s, httpx.Client(base_url=s.url, timeout=60) as own:
        service = s.app.state.service
        held = threading.Event()
        service.batcher.executor.submit(held.wait, 60)  # the generating thread is busy until set
        first = []
        inside = threading.Thread(target=lambda: first.append(act(own, {"image": b64(IMAGE)}, token=None)))
        inside.start()
        try:
            deadline = time.monotonic() + 30
            while service.batcher.depth < 1:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            refused = act(own, token=None, content=b"not even JSON", headers={"content-type": "application/json"})
            health = own.get("/healthz")
        finally:
            held.set()
            inside.join(timeout=60)
    assert refused.status_code == 503 and int(refused.headers["retry-after"]) >= 1  # refused before its body was read (else a 400)
    err = refused.json()["error"]
    assert err["code"] == "overloaded" and err["retry_after_s"] > 0 and "queue is full" in err["message"]
    assert health.status_code == 200 and first[0].status_code == 200  # health is never held back; what was inside is answered

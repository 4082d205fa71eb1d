"""`sopd student serve --engine vllm`: the same `/v1/act` as the hf engine, answered by vLLM's async
engine with continuous batching (marked vllm: `make test-vllm`). The student is the `s` preset
(vLLM's CPU attention refuses the `xs` one's head_dim of 16).
"""

from __future__ import annotations

import base64
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from protocol.act import ActReply
from sopd.student_serve import StudentServeConfig, background_server
from student_worker.policy import PolicyConfig, StudentPolicy
from task.render import png_bytes
from task.synth import scene_at

pytestmark = pytest.mark.vllm

MAX_NEW = 12
# frames of other sizes, so the student's processor resizes them (vLLM gets them resized the same way)
FRAMES = [png_bytes(scene_at(i, action, seed=i), size) for i, (action, size) in enumerate(
    [("Stop", 112), ("Turn Left", 100), ("Move Forward", 150), ("Turn Right", 64), ("Stop", 90), ("Turn Left", 128)])]


@pytest.fixture(scope="module")
def server(tiny_student_s):
    from models.vllm_engine import VllmSettings

    config = StudentServeConfig(PolicyConfig(str(tiny_student_s), max_new_tokens=MAX_NEW), port=0, engine="vllm",
                                vllm=VllmSettings(gpu_memory_utilization=0.1, max_model_len=1024, dtype="float32"))
    with background_server(config, ready_timeout=300) as s:
        yield s


def _act(url: str, frame: bytes, text: str | None = None) -> ActReply:
    body = {"image": base64.b64encode(frame).decode(), **({"text": text} if text else {})}
    r = httpx.post(f"{url}/v1/act", json=body, timeout=120)
    assert r.status_code == 200, r.text
    return ActReply.model_validate(r.json())


def test_concurrent_frames_get_the_hf_engines_answers_in_one_running_batch(server, tiny_student_s):
    hf = StudentPolicy(PolicyConfig(str(tiny_student_s), max_new_tokens=MAX_NEW))
    expected = [hf.run([hf.prepare(frame)])[0] for frame in FRAMES]
    with ThreadPoolExecutor(len(FRAMES)) as pool:
        replies = list(pool.map(lambda frame: _act(server.url, frame), FRAMES))
    assert [r.text for r in replies] == [d.text for d in expected]
    assert [(r.answer_tokens, r.action, r.parts) for r in replies] == [(d.answer_tokens, d.parsed.action, dict(d.parsed.parts)) for d in expected]
    assert max(r.batch_size for r in replies) > 1  # the frames decoded together
    # a question of the caller's, alone
    asked = _act(server.url, FRAMES[0], "Is the corridor clear?")
    assert asked.text == hf.run([hf.prepare(FRAMES[0], "Is the corridor clear?")])[0].text and asked.batch_size == 1


def test_bad_requests_are_4xx_and_the_server_then_answers(server):
    r = httpx.post(f"{server.url}/v1/act", json={"image": base64.b64encode(b"not an image").decode()}, timeout=30)
    assert r.status_code == 400 and r.json()["error"]["param"] == "image", r.text
    r = httpx.post(f"{server.url}/v1/act", json={"text": "no image"}, timeout=30)
    assert r.status_code == 400, r.text
    assert _act(server.url, FRAMES[1]).answer_tokens >= 1

"""Backpressure against a live tiny teacher (uvicorn on loopback): a full queue answers 503 +
Retry-After at once instead of a growing latency, a request past its deadline or whose client
has gone is dropped before it is computed (and counted in /metrics), the client backs off by
Retry-After and prefers a free replica, and a trainer facing a busy teacher still finishes.

The device is held with a gate: a task on the batcher's one device thread that waits on an event,
so "the teacher is busy" is a state the test sets, not a race it hopes to win.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import httpx
import pytest
from student_fixtures import data_dir, make_config, train_records  # noqa: F401 (fixtures)

from protocol import codec
from protocol.client import RetryPolicy, TeacherClient, TeacherUnavailable
from protocol.errors import ErrorCode
from protocol.load import parse_metrics
from teacher_fixtures import frame_parts, raw_frame, user
from teacher_server.engine import EngineConfig
from teacher_server.serve import BackgroundServer, ServeConfig

MAX_QUEUE = 3
BIN = {"content-type": codec.BINARY}
MESSAGES = [{"role": "user", "content": "Where should the robot go?"}]


def serve(model, **kw) -> BackgroundServer:
    return BackgroundServer(ServeConfig(EngineConfig(model=str(model), max_seq_len=128), port=0, **kw))


@pytest.fixture(scope="module")
def server(tiny_teacher):
    with serve(tiny_teacher, max_queue=MAX_QUEUE, max_wait_ms=0) as s:
        yield s


@contextmanager
def device_held(srv: BackgroundServer):
    """The teacher's device thread is busy until the block ends."""
    gate = threading.Event()
    srv.service.batcher.executor.submit(gate.wait, 120)
    try:
        yield
    finally:
        gate.set()


def wait_for(cond, timeout=60.0):  # generous: the machine may be loaded
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.01)


def shed(url: str) -> dict[str, float]:
    return {labels["reason"]: v for name, labels, v in parse_metrics(httpx.get(url + "/metrics").text) if name == "sopd_shed_requests_total"}


def batched(url: str) -> float:
    """Requests the device has computed (the batch-size histogram's sum)."""
    return next(v for name, _, v in parse_metrics(httpx.get(url + "/metrics").text) if name == "sopd_batch_requests_sum")


def frame(i: int) -> bytes:
    return raw_frame(*frame_parts([[5 + i, 6, 7]], [user("busy?")]))


def post(url, body, timeout=60.0, headers=None):
    return httpx.post(url + "/v1/score", content=body, headers={**BIN, **(headers or {})}, timeout=timeout)


def test_a_full_queue_answers_503_with_retry_after_at_once(server):
    info = httpx.get(server.url + "/v1/info").json()
    assert info["limits"]["max_queue"] == MAX_QUEUE and info["limits"]["max_queue_tokens"] is None
    before = shed(server.url).get("admission", 0)
    with ThreadPoolExecutor(MAX_QUEUE) as pool, device_held(server):
        queued = [pool.submit(post, server.url, frame(i)) for i in range(MAX_QUEUE)]
        wait_for(lambda: server.service.batcher.depth == MAX_QUEUE)
        refused = [post(server.url, frame(9)) for _ in range(4)]  # answered while the device is still held: not queued
        refused.append(post(server.url, b"not a frame"))  # refused at the door: its body is never read (else a 400)
        assert not any(q.done() for q in queued)
    for r in refused:
        assert r.status_code == 503, r.text
        assert int(r.headers["retry-after"]) >= 1
        err = r.json()["error"]
        assert err["code"] == "overloaded" and "queue is full" in err["message"] and err["retry_after_s"] > 0
    assert [q.result().status_code for q in queued] == [200] * MAX_QUEUE  # what was queued is answered
    assert shed(server.url)["admission"] - before == 5


def test_a_request_past_its_deadline_is_dropped_uncomputed(server):
    before_shed, before_batched = shed(server.url).get("deadline", 0), batched(server.url)
    with ThreadPoolExecutor(2) as pool:
        with device_held(server):
            late = pool.submit(post, server.url, frame(1), headers={codec.TIMEOUT_HEADER: "0.05"})
            wait_for(lambda: server.service.batcher.depth == 1)
            time.sleep(0.1)  # its deadline passes while the device is busy
        r = late.result()
    assert r.status_code == 503 and "deadline" in r.json()["error"]["message"], r.text
    assert shed(server.url)["deadline"] - before_shed == 1
    assert batched(server.url) == before_batched  # never reached the device
    bad = post(server.url, frame(1), headers={codec.TIMEOUT_HEADER: "soon"})
    assert bad.status_code == 400 and bad.json()["error"]["param"] == "timeout"


def test_a_request_whose_client_has_gone_is_dropped_uncomputed(server):
    before_shed, before_batched = shed(server.url).get("client_gone", 0), batched(server.url)
    with device_held(server):
        with pytest.raises(httpx.ReadTimeout):
            post(server.url, frame(2), timeout=0.3)  # the client gives up and closes its connection
        time.sleep(0.1)  # (the server sees the disconnect)
    wait_for(lambda: shed(server.url).get("client_gone", 0) - before_shed == 1)
    assert batched(server.url) == before_batched
    assert post(server.url, frame(3)).status_code == 200  # and it still serves


def test_a_token_bound_refuses_what_would_overflow_it(server, tiny_teacher):
    cost = server.service.engine.prepare(codec.decode_request(frame(0))).n_tokens  # prompt + answer tokens
    bound = cost * 3 // 2  # room for one request, not two
    with serve(tiny_teacher, max_queue_tokens=bound, max_wait_ms=0) as srv:
        assert httpx.get(srv.url + "/v1/info").json()["limits"]["max_queue_tokens"] == bound
        with ThreadPoolExecutor(1) as pool, device_held(srv):
            first = pool.submit(post, srv.url, frame(0))  # an empty queue takes any size
            wait_for(lambda: srv.service.batcher.depth == 1)
            r = post(srv.url, frame(1))
        assert first.result().status_code == 200
        assert r.status_code == 503 and "tokens" in r.json()["error"]["message"], r.text
        assert shed(srv.url) == {"queue_tokens": 1.0}


def test_the_client_prefers_a_free_replica_and_waits_out_a_busy_one(tiny_teacher):
    with serve(tiny_teacher, max_queue=1, max_wait_ms=0) as busy, serve(tiny_teacher, max_queue=1, max_wait_ms=0) as free:
        with ThreadPoolExecutor(1) as pool:
            with device_held(busy):
                blocker = pool.submit(post, busy.url, frame(0))
                wait_for(lambda: busy.service.batcher.depth == 1)
                with TeacherClient([busy.url, free.url], retry=RetryPolicy(deadline_s=60)) as c:
                    for _ in range(4):  # round robin sends half to the busy one first: it answers 503, the try moves on
                        assert c.score(MESSAGES, [[5, 6, 7]], top_k=4).lengths == [3]
                    served = {r["address"]: r["served"] for r in c.replicas()}
            assert blocker.result().status_code == 200
        assert served == {busy.url: 0, free.url: 4}
        assert shed(busy.url)["admission"] >= 1

        # One replica, busy for ~1 s: the client backs off by Retry-After and gets its answer.
        with ThreadPoolExecutor(2) as pool, TeacherClient(busy.url, retry=RetryPolicy(deadline_s=60)) as c:
            with device_held(busy):
                pool.submit(post, busy.url, frame(0))
                wait_for(lambda: busy.service.batcher.depth == 1)
                reply = pool.submit(c.score, MESSAGES, [[5, 6, 7]], top_k=4)
                time.sleep(1.0)
                assert not reply.done()
            assert reply.result(timeout=60).lengths == [3]
        # ... and gives up as unavailable (not refused) once its deadline passes.
        with ThreadPoolExecutor(1) as pool, device_held(busy):  # (the gate opens before the pool waits for its post)
            pool.submit(post, busy.url, frame(0))
            wait_for(lambda: busy.service.batcher.depth == 1)
            with TeacherClient(busy.url, retry=RetryPolicy(deadline_s=0.5)) as c, pytest.raises(TeacherUnavailable) as e:
                c.score(MESSAGES, [[5, 6, 7]], top_k=4)
        assert e.value.last_error.code == ErrorCode.OVERLOADED and not e.value.is_refusal


def test_a_trainer_facing_a_busy_teacher_finishes(tiny_teacher, tiny_student, data_dir, tmp_path):  # noqa: F811
    """A queue of one request and two requests per micro-batch, the device held until the trainer
    has been refused busy once: it backs off by Retry-After and completes every step."""
    from student_worker.train import train

    with serve(tiny_teacher, max_queue=1, max_wait_ms=0) as srv:
        with device_held(srv):
            trainer = ThreadPoolExecutor(1).submit(train, make_config(tiny_student, srv.url, data_dir, tmp_path / "run", max_steps=2))
            wait_for(lambda: shed(srv.url).get("admission", 0) >= 1, timeout=180)
        assert trainer.result(timeout=240) == 0
    assert [r["step"] for r in train_records(tmp_path / "run")] == [1, 2]


def test_a_busy_replica_is_retried_no_sooner_than_it_asked_backing_off_until_the_budget_is_spent(tiny_teacher):
    tries: list[tuple[str, float, float]] = []  # (outcome, when it ended, took)
    on_try = lambda address, path, outcome, took: tries.append((outcome, time.monotonic(), took)) if path == "/v1/score" else None  # noqa: E731
    with serve(tiny_teacher, max_queue=1, max_wait_ms=0) as srv:
        with ThreadPoolExecutor(1) as pool, device_held(srv):
            pool.submit(post, srv.url, frame(0))
            wait_for(lambda: srv.service.batcher.depth == 1)
            policy = RetryPolicy(deadline_s=60, max_retries=4, max_backoff_s=0.8)
            with TeacherClient(srv.url, retry=policy, on_try=on_try) as c, pytest.raises(TeacherUnavailable, match="retry budget") as e:
                c.score(MESSAGES, [[5, 6, 7]], top_k=4)
            told = e.value.last_error.retry_after
    assert [o for o, _, _ in tries] == ["503"] * 5  # the first try and its 4 retries, each refused with Retry-After
    assert told == 1.0  # (no batch has run yet: the replica's default guess)
    gaps = [b[1] - b[2] - a[1] for a, b in zip(tries, tries[1:])]  # from one try's reply to the next try's start
    assert all(g >= told for g in gaps), gaps  # never sooner than the replica said, though the back-off caps at 0.8 s
    assert all(g <= told * 1.5 + 0.5 for g in gaps), gaps  # at most half again as jitter (+ slack for a loaded machine)
    assert all(took < 0.5 for _, _, took in tries), tries  # refused at the door, at once


def test_busy_waits_double_from_retry_after_up_to_the_cap_and_jitter_upwards():
    policy = RetryPolicy(max_backoff_s=2.0)
    for attempt, base in ((0, 0.3), (1, 0.6), (2, 1.2), (3, 2.0), (6, 2.0)):
        waits = [policy.busy_wait(attempt, 0.3) for _ in range(200)]
        assert base <= min(waits) and max(waits) <= base * 1.5 and max(waits) - min(waits) > base * 0.2, (attempt, min(waits), max(waits))
    assert min(policy.busy_wait(5, 3.0) for _ in range(50)) >= 3.0  # a replica's own wait beats the cap

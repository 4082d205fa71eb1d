"""`sopd teacher serve --deterministic`: a reply does not depend on which requests shared its batch.

The engine's reply to a request computed alone equals, bit for bit, its reply computed among
batch-mates of other shapes (without the flag they differ in the last bits on this CPU: ~1e-5 in
the log-probs); and two identical training runs against one deterministic teacher that unrelated
clients load at the same time log identical losses at every step (without the flag, the same two
runs parted at step 2 when this test was written: 4.150564612 against 4.150564923).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from student_fixtures import data_dir, make_config, train_records  # noqa: F401 (fixtures)

from protocol.client import TeacherClient, make_request
from teacher_server.engine import EngineConfig, TeacherEngine
from teacher_server.serve import BackgroundServer, ServeConfig

FIELDS = ("topk_ids", "topk_logprobs", "tail_logprob", "entropy", "sampled_logprob")


def request(i: int, n: int = 2, length: int = 6, prompt: str = "Where should the robot go?"):
    answers = [[(7 * i + 3 * t + a) % 200 + 5 for t in range(length + a)] for a in range(n)]
    return make_request([{"role": "user", "content": f"{prompt} {i}"}], answers, top_k=8, logprobs_dtype="float32")


def test_a_deterministic_reply_is_the_same_alone_and_among_batch_mates_of_other_shapes(tiny_teacher):
    engine = TeacherEngine(EngineConfig(model=str(tiny_teacher), deterministic=True))
    mine = engine.prepare(request(0))
    others = [engine.prepare(request(i, n=3, length=10 + i, prompt="a much longer prompt " * i)) for i in range(1, 8)]
    alone = engine.run([mine])[0]
    among = engine.run(others[:3] + [mine] + others[3:])[3]
    for name in FIELDS:
        assert np.array_equal(getattr(alone, name), getattr(among, name)), name


def _load(url: str, stop: threading.Event) -> None:
    """An unrelated client: requests of varying shapes, one after another, until `stop`."""
    with TeacherClient(url) as c:
        i = 0
        while not stop.is_set():
            # prompts longer than the trainer's: batched with them, its rows would be padded to these
            c.score_request(request(100 + i % 7, n=1 + i % 3, length=4 + 3 * (i % 5), prompt="a long unrelated prompt " * (20 + i % 9)))
            i += 1


@pytest.mark.slow
def test_two_runs_against_a_deterministic_teacher_under_unrelated_load_log_the_same_losses(tiny_teacher, tiny_student, data_dir, tmp_path):  # noqa: F811
    from student_worker.train import train

    config = ServeConfig(EngineConfig(model=str(tiny_teacher), deterministic=True), port=0, max_wait_ms=5)
    losses = []
    with BackgroundServer(config) as srv:
        for run in ("a", "b"):
            stop = threading.Event()
            loaders = [threading.Thread(target=_load, args=(srv.url, stop), daemon=True) for _ in range(2)]
            for t in loaders:
                t.start()
            try:
                assert train(make_config(tiny_student, srv.url, data_dir, tmp_path / run, max_steps=5, batch_size=4)) == 0
            finally:
                stop.set()
                for t in loaders:
                    t.join(timeout=60)
            losses.append([r["loss"] for r in train_records(tmp_path / run)])
        batched = sum(v for (name, _, v) in _samples(srv.url) if name == "sopd_batch_requests_count")
    assert len(losses[0]) == 5 and losses[0] == losses[1], losses
    assert batched > 10  # the teacher did serve the unrelated clients beside the runs


def _samples(url: str):
    import httpx

    from protocol.load import parse_metrics

    return parse_metrics(httpx.get(url + "/metrics").text)

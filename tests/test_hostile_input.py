"""Hostile input at scale against a live tiny teacher: a few hundred generated binary frames and
JSON bodies (benchmarks/hostile_input.py at its smallest size, seeded, so a failure names its
index) over HTTP and over zenoh get only 4xx, or 200 where a mutation stays valid: never a 5xx
or a dropped connection, and the server answers a valid request the same way afterwards. Plus the
two parser faults found by the first such run (a header nested past Python's recursion limit,
unsigned and overflowing answer lengths), each named in its 400, and HTTP framing that lies.
"""

from __future__ import annotations

import json
import logging
import socket
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import codec
from protocol.errors import ErrorCode, SopdError
from teacher_fixtures import FRAME_PREFIX, frame_parts, raw_frame, user
from teacher_server.serve import BackgroundServer

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import hostile_input  # noqa: E402 (benchmarks/ is not a package)

PER_KIND_HTTP = 20  # x 13 kinds = 260 inputs
PER_KIND_ZENOH = 8  # 104


@pytest.fixture(scope="module")
def server(tiny_teacher):
    with BackgroundServer(hostile_input.server_config(tiny_teacher)) as s:
        yield s


def valid_reply(url: str):
    body = hostile_input.hostile_inputs(1)[0].body  # input 0 is a valid frame
    import httpx

    r = httpx.post(url + "/v1/score", content=body, headers={"content-type": codec.BINARY}, timeout=30)
    assert r.status_code == 200, r.text
    return codec.decode_reply(r.content, r.headers["content-type"])


def assert_same(a, b):
    assert a.lengths == b.lengths
    np.testing.assert_array_equal(a.topk_ids, b.topk_ids)
    np.testing.assert_allclose(a.topk_logprobs, b.topk_logprobs, atol=1e-5, rtol=0)
    np.testing.assert_allclose(a.entropy, b.entropy, atol=1e-5, rtol=0)


def test_hundreds_of_hostile_inputs_over_http_get_only_4xx_or_200(server):
    before = valid_reply(server.url)
    inputs = hostile_input.hostile_inputs(PER_KIND_HTTP * len(hostile_input.KINDS))
    results = hostile_input.send_http(server.url, inputs, workers=4)
    assert hostile_input.bad(results) == []
    statuses = {s for _, s in results}
    assert statuses <= {"200", "400", "409", "413", "415", "422"}, statuses
    hist = hostile_input.histogram(results)
    assert hist["valid"] == {"200": PER_KIND_HTTP}  # the generator's valid frames are valid
    assert all(c.get("400", 0) == PER_KIND_HTTP for kind, c in hist.items() if kind in ("nested_header", "bad_answer_lengths", "truncated"))
    assert_same(valid_reply(server.url), before)


def test_the_same_frames_over_zenoh_get_the_same_statuses(server):
    inputs = hostile_input.hostile_inputs(PER_KIND_ZENOH * len(hostile_input.KINDS))
    over_http = dict((h.index, s) for h, s in hostile_input.send_http(server.url, inputs))
    with hostile_input.zenoh_beside(server) as (pool, prefix):
        results = hostile_input.send_zenoh(pool, prefix, inputs)
    assert hostile_input.bad(results) == []
    assert {h.index: s for h, s in results} == over_http  # one parser under both transports


@pytest.mark.parametrize("depth", [1_000, 100_000])
def test_a_deeply_nested_header_is_invalid_frame_not_a_crash(depth):
    header, tensors = frame_parts([[5, 6]], [user("x")])
    head = b"[" * depth + b"]" * depth
    body = FRAME_PREFIX.pack(b"SOPD", 1, 1, 0, len(head)) + head + raw_frame(header, tensors)[FRAME_PREFIX.size + len(json.dumps(header)):]
    with pytest.raises(SopdError) as e:
        codec.decode_request(body)
    assert e.value.code == ErrorCode.INVALID_FRAME and "nested too deeply" in e.value.message


@pytest.mark.parametrize("lengths", [np.array([2**64 - 1], np.uint64), np.array([2**63 - 1, 2**63 - 1, 2], np.int64),
                                     np.array([3, 2**63], np.uint64), np.array([-1, 3], np.int32)],
                         ids=["uint64-max", "int64-sum-wraps-to-the-count", "uint64-over-int64", "negative"])
def test_answer_lengths_that_overflow_are_invalid_frame_naming_them(lengths):
    header, tensors = frame_parts([[5, 6]], [user("x")])
    tensors["answer_lengths"] = lengths
    with pytest.raises(SopdError) as e:
        codec.decode_request(raw_frame(header, tensors))
    assert e.value.code == ErrorCode.INVALID_FRAME and e.value.param == "answers"
    assert "answer_lengths" in e.value.message and "outside 0..2" in e.value.message


def _raw_http(port: int, data: bytes, half_close: bool = False) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(data)
        if half_close:
            s.shutdown(socket.SHUT_WR)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
        return out


def test_http_framing_that_lies_is_a_400_and_a_client_gone_mid_body_is_no_server_error(server, caplog):
    header, tensors = frame_parts([[5, 6, 7]], [user("x")])
    body = raw_frame(header, tensors)

    def head(content_length) -> bytes:
        return (b"POST /v1/score HTTP/1.1\r\nhost: x\r\nconnection: close\r\ncontent-type: application/vnd.sopd.frame\r\n"
                + content_length + b"\r\n\r\n")

    for request in (head(b"content-length: %d" % (len(body) - 5)) + body, head(b"content-length: -5") + body,
                    head(b"content-length: %d" % 10**30) + body, head(b"transfer-encoding: chunked") + b"zz\r\n" + body,
                    b"\x00\x01 GARBAGE\r\n\r\n"):
        assert _raw_http(server.port, request).startswith(b"HTTP/1.1 400"), request[:80]
    with caplog.at_level(logging.ERROR):
        # the body promised is longer than what comes, then the client closes: uvicorn answers
        # nothing to a half-closed socket, and the service must not count it a server error
        _raw_http(server.port, head(b"content-length: %d" % (len(body) + 10)) + body, half_close=True)
        assert_same(valid_reply(server.url), valid_reply(server.url))
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], [r.getMessage() for r in caplog.records]

"""The wire: schema validation, the binary frame, the JSON view, the tokenizer fingerprint."""

import json
import socket
import struct
import subprocess
import sys

import httpx
import numpy as np
import pytest

from protocol import codec
from protocol.client import RetryPolicy, TeacherClient, TeacherUnavailable
from protocol.errors import ErrorCode, SopdError
from protocol.fingerprint import compare, fingerprint
from protocol.schema import PROTOCOL_VERSION, ImageBlob, ScoreReply, ScoreRequest, sha256_hex


def _request(**kw) -> ScoreRequest:
    img = ImageBlob.from_bytes(b"\x89PNG not really")
    base = dict(
        messages=[
            {"role": "system", "content": "be brief"},
            {"role": "user", "content": [{"type": "image", "sha256": img.sha256}, {"type": "text", "text": "where to go?"}]},
        ],
        images=[img],
        answers=[[5, 6, 7], [8]],
        temperature=2.0,
        top_k=4,
    )
    base.update(kw)
    return ScoreRequest(**base)


def _reply(n_answers=(3, 1), k=4, full_v=None, dtype=np.float16) -> ScoreReply:
    rng = np.random.default_rng(0)
    n = sum(n_answers)
    return ScoreReply(
        request_id="r1",
        model="m",
        temperature=2.0,
        top_k=k,
        lengths=list(n_answers),
        topk_ids=rng.integers(0, 1000, (n, k)).astype(np.int32),
        topk_logprobs=(-rng.random((n, k)) * 5).astype(dtype),
        tail_logprob=-rng.random(n).astype(np.float32),
        entropy=rng.random(n).astype(np.float32) * 3,
        sampled_logprob=-rng.random(n).astype(np.float32),
        full_logprobs=None if full_v is None else rng.standard_normal((n, full_v)).astype(dtype),
    )


@pytest.mark.parametrize("content_type", [codec.BINARY, codec.JSON])
def test_request_round_trip(content_type):
    req = _request()
    back = codec.decode_request(codec.encode_request(req, content_type), content_type)
    assert back == req
    assert back.images[0].data == req.images[0].data


@pytest.mark.parametrize("content_type", [codec.BINARY, codec.JSON])
@pytest.mark.parametrize("k,full_v", [(4, None), (0, None), (3, 17)])
def test_reply_round_trip(content_type, k, full_v):
    rep = _reply(k=k, full_v=full_v)
    back = codec.decode_reply(codec.encode_reply(rep, content_type), content_type)
    for name in ("topk_ids", "tail_logprob", "entropy", "sampled_logprob"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rep, name))
    np.testing.assert_array_equal(back.topk_logprobs.astype(np.float32), rep.topk_logprobs.astype(np.float32))
    assert back.topk_ids.shape == (4, k)
    if full_v:
        np.testing.assert_array_equal(back.full_logprobs.astype(np.float32), rep.full_logprobs.astype(np.float32))
    else:
        assert back.full_logprobs is None
    a1 = back.answer(1)
    assert a1.entropy.shape == (1,) and a1.entropy[0] == rep.entropy[3]


def test_binary_reply_keeps_fp16_and_is_compact():
    rep = _reply(n_answers=(256,), k=64)
    frame = codec.encode_reply(rep)
    back = codec.decode_reply(frame)
    assert back.topk_logprobs.dtype == np.float16 and back.topk_ids.dtype == np.int32
    per_entry = (len(frame) - len(codec.encode_reply(_reply(n_answers=(256,), k=0)))) / (256 * 64)
    assert per_entry <= 6.2


def _err(fn, *a) -> SopdError:
    with pytest.raises(SopdError) as ei:
        fn(*a)
    return ei.value


def test_truncated_frame_is_an_invalid_frame():
    frame = codec.encode_request(_request())
    for cut in (3, 11, 40, len(frame) - 5):
        e = _err(codec.decode_request, frame[:cut])
        assert e.code == ErrorCode.INVALID_FRAME, (cut, e)


def test_garbage_and_wrong_kind_frames():
    assert _err(codec.decode_request, b"GET / HTTP/1.1\r\n\r\n").code == ErrorCode.INVALID_FRAME
    reply_frame = codec.encode_reply(_reply())
    assert "kind" in _err(codec.decode_request, reply_frame).message


def test_unknown_frame_version():
    frame = bytearray(codec.encode_request(_request()))
    struct.pack_into("<H", frame, 4, PROTOCOL_VERSION + 1)
    e = _err(codec.decode_request, bytes(frame))
    assert e.code == ErrorCode.UNSUPPORTED_VERSION and e.param == "version"


def test_unknown_json_version():
    body = json.loads(codec.encode_request(_request(), codec.JSON))
    body["version"] = 99
    e = _err(codec.decode_request, json.dumps(body).encode(), codec.JSON)
    assert e.code == ErrorCode.UNSUPPORTED_VERSION and e.param == "version"


@pytest.mark.parametrize(
    "change,param",
    [
        ({"answers": [[1, 2], [3, -4]]}, "answers[1][1]"),
        ({"answers": [[1], []]}, "answers[1]"),
        ({"answers": []}, "answers"),
        ({"temperature": 0.0}, "temperature"),
        ({"temperature": float("nan")}, "temperature"),
        ({"temperature": float("inf")}, "temperature"),
        ({"top_k": -1}, "top_k"),
        ({"messages": []}, "messages"),
    ],
)
def test_field_errors_name_the_field(change, param):
    body = json.loads(codec.encode_request(_request(), codec.JSON))
    body.update(change)
    raw = json.dumps(body).encode()  # json.dumps writes NaN/Infinity; pydantic reads them
    e = _err(codec.decode_request, raw, codec.JSON)
    assert e.code == ErrorCode.INVALID_REQUEST
    assert e.param == param, e


def test_image_hash_must_match_bytes():
    body = json.loads(codec.encode_request(_request(), codec.JSON))
    body["images"][0]["sha256"] = "0" * 64
    body["messages"][1]["content"][0]["sha256"] = "0" * 64
    e = _err(codec.decode_request, json.dumps(body).encode(), codec.JSON)
    assert e.param == "images[0]" and "sha256" in e.message


def test_fingerprint_identical_superset_mismatch():
    vocab = {"a": 0, "b": 1, "<|im_end|>": 2}
    special = {"eos_token": 2}
    assert fingerprint(vocab, special) == fingerprint(dict(reversed(list(vocab.items()))), special)
    assert fingerprint(vocab, special).sha256 != fingerprint({**vocab, "c": 3}, special).sha256
    assert compare(vocab, vocab, special, special).status == "identical"
    sup = compare(vocab, {**vocab, "<think>": 3}, special, special)
    assert sup.status == "superset" and sup.extra_in_teacher == 1
    bad = compare(vocab, {"a": 0, "b": 2, "<|im_end|>": 1}, special, {"eos_token": 1})
    assert bad.status == "mismatch"
    msg = bad.message()
    assert "'b': student 1 vs teacher 2" in msg and "eos_token" in msg
    missing = compare({**vocab, "zz": 3}, vocab)
    assert missing.status == "mismatch" and missing.missing == ["zz"]


def test_protocol_imports_without_torch():
    code = "import sys, protocol.client, protocol.codec, protocol.fingerprint; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_sha256_hex_is_of_file_bytes():
    assert sha256_hex(b"abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def test_an_unreachable_teacher_is_unavailable_not_a_refusal():
    """After the deadline the client raises TeacherUnavailable (the trainer's "resume once the
    teacher is back"), never a refusal, with the last try's error kept."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there once closed
    with TeacherClient(f"http://127.0.0.1:{port}", retry=RetryPolicy(deadline_s=0.3, initial_backoff_s=0.05)) as c:
        with pytest.raises(TeacherUnavailable) as e:
            c.info()
    assert not e.value.is_refusal and e.value.status == 503 and e.value.code == ErrorCode.OVERLOADED
    assert isinstance(e.value.last_error, httpx.TransportError) and f"127.0.0.1:{port}" in e.value.message


def test_a_group_travels_only_to_a_teacher_that_batches_groups():
    """`group` is a versioned addition: without one, the frame and the JSON carry no `group` key
    (a teacher from before groups forbids unknown fields); with one, both carry it; the client
    leaves it out for a replica whose info has no `max_group_wait_ms`, and keeps a group's
    requests on the replica its first went to."""
    from protocol.client import _Balancer
    from protocol.schema import ScoreGroup

    plain, grouped = _request(), _request(group=ScoreGroup(id="mb-1", size=4))
    assert b'"group"' not in codec.encode_request(plain, codec.BINARY) and '"group"' not in codec.encode_request(plain, codec.JSON).decode()
    for content_type in (codec.BINARY, codec.JSON):
        assert codec.decode_request(codec.encode_request(grouped, content_type), content_type).group == grouped.group
    b = _Balancer(["http://a:1", "http://b:1"], None, "binary")
    old, new = b.endpoints
    new.groups = True
    assert b'"group"' not in b.build(old, grouped, {h.sha256: h.data for h in grouped.images}, False)[0]
    assert b'"mb-1"' in b.build(new, grouped, {h.sha256: h.data for h in grouped.images}, False)[0]
    first = b.pick(group="mb-1")
    assert all(b.pick(group="mb-1") is first for _ in range(3))  # though it has the most outstanding
    assert first.outstanding == 4 and b.pick() is not first  # an ungrouped request still goes to the least loaded

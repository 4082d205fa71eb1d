"""The teacher service over real HTTP (uvicorn on 127.0.0.1, a free port): replies equal the
in-process reference in both encodings, concurrent requests are batched and equal one-by-one,
images by bytes then by hash, every bad input gets a 4xx naming the field while the server keeps
serving, the service endpoints, and the real `sopd teacher serve` process shutting down on SIGTERM."""

from __future__ import annotations

import asyncio
import inspect
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from transformers import AutoTokenizer

from protocol import codec
from protocol.client import AsyncTeacherClient, RetryPolicy, TeacherClient, TeacherUnavailable, make_request
from protocol.errors import HTTP_STATUS, ErrorCode, SopdError
from protocol.fingerprint import fingerprint, tokenizer_vocab
from teacher_fixtures import (
    FRAME_PREFIX,
    Reference,
    assert_matches_reference,
    bomb_png,
    build_text_lm,
    frame_parts,
    json_body,
    png_bytes,
    raw_frame,
    sha,
    solid_png,
    user,
)
from teacher_server.engine import EngineConfig
from teacher_server.http import BEARER_DOC
from teacher_server.serve import BackgroundServer, ServeConfig

MAX_SEQ = 192
MAX_TOP_K = 16
MAX_IMAGES = 2
MAX_PIXELS = 1_000_000
MAX_BODY = 96 * 1024

IMG_A = png_bytes(40, 56, seed=1)
IMG_B = png_bytes(64, 30, seed=2)
IMG_C = png_bytes(30, 30, seed=3)
IMAGES = {sha(b): b for b in (IMG_A, IMG_B, IMG_C)}
BIN = {"content-type": codec.BINARY}
JSN = {"content-type": codec.JSON}


@pytest.fixture(scope="module")
def server(tiny_teacher):
    engine = EngineConfig(model=str(tiny_teacher), max_seq_len=MAX_SEQ, max_top_k=MAX_TOP_K, max_images=MAX_IMAGES, max_image_pixels=MAX_PIXELS)
    with BackgroundServer(ServeConfig(engine, port=0, max_body_bytes=MAX_BODY, max_wait_ms=30)) as s:
        yield s


@pytest.fixture(scope="module")
def reference(tiny_teacher):
    return Reference(tiny_teacher)


@pytest.fixture(scope="module")
def tok(tiny_teacher):
    return AutoTokenizer.from_pretrained(str(tiny_teacher))


def ids(tok, text):
    return tok(text, add_special_tokens=False)["input_ids"]


def metrics(url) -> dict:
    r = httpx.get(url + "/metrics")
    assert r.status_code == 200
    out = {}
    for fam in text_string_to_metric_families(r.text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def assert_still_serving(url):
    header, tensors = frame_parts([[5, 6, 7]], [user("still there?")])
    r = httpx.post(url + "/v1/score", content=raw_frame(header, tensors), headers=BIN)
    assert r.status_code == 200, r.text
    reply = codec.decode_reply(r.content, r.headers["content-type"])
    assert reply.lengths == [3] and np.isfinite(reply.entropy).all()


def assert_error(resp, status, code, field=None, words=()):
    assert resp.status_code == status, (resp.status_code, resp.text)
    err = resp.json()["error"]
    assert err["code"] == code, err
    if field is not None:
        assert err["param"] == field, err
        assert field in err["message"], err
    for w in words:
        assert w.lower() in err["message"].lower(), err


def post(url, body, headers):
    return httpx.post(url + "/v1/score", content=body, headers=headers, timeout=30)


def send(url, encoding, answers, messages, images=(), **fields):
    """A raw request in either encoding, bypassing client-side validation."""
    if encoding == "binary":
        return post(url, raw_frame(*frame_parts(answers, messages, images, **fields)), BIN)
    return post(url, json.dumps(json_body(answers, messages, images, **fields)).encode(), JSN)


# ---------------------------------------------------------------------------------------------
# Service endpoints
# ---------------------------------------------------------------------------------------------


def test_health_ready_info(server, tiny_teacher, tiny_student):
    assert httpx.get(server.url + "/healthz").json() == {"status": "ok"}
    ready = httpx.get(server.url + "/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    info = httpx.get(server.url + "/v1/info").json()
    cfg = json.loads((Path(tiny_teacher) / "config.json").read_text())
    assert info["vocab_size"] == cfg["text_config"]["vocab_size"]
    assert info["model_type"] == "qwen3_vl" and info["is_vision"] is True and info["image_patch_size"] == 16
    assert info["dtype"] == "float32" and info["device"] == "cpu"
    t = AutoTokenizer.from_pretrained(str(tiny_teacher))
    assert info["tokenizer"]["n_tokens"] == len(t.get_vocab())
    assert info["tokenizer"]["special_tokens"]["eos_token"] == t.convert_tokens_to_ids("<|im_end|>")
    assert info["tokenizer"]["sha256"] == fingerprint(*tokenizer_vocab(t)).sha256
    # the tiny vocabulary is shared by both roles: the student's tokenizer has the same fingerprint
    s = AutoTokenizer.from_pretrained(str(tiny_student))
    assert info["tokenizer"]["sha256"] == fingerprint(*tokenizer_vocab(s)).sha256
    lim = info["limits"]
    assert (lim["max_seq_len"], lim["max_top_k"], lim["max_images"], lim["max_image_pixels"], lim["max_body_bytes"]) == (MAX_SEQ, MAX_TOP_K, MAX_IMAGES, MAX_PIXELS, MAX_BODY)


def test_openapi_documents_score(server):
    spec = httpx.get(server.url + "/openapi.json").json()
    assert "post" in spec["paths"]["/v1/score"]
    content = spec["paths"]["/v1/score"]["post"]["requestBody"]["content"]
    assert codec.BINARY in content and codec.JSON in content
    schemas = spec.get("components", {}).get("schemas", {})
    assert "/v1/info" in spec["paths"] and "TeacherInfo" in schemas
    # every $ref in the document resolves (the JSON request/reply bodies of /v1/score included)
    refs = set()

    def walk(node):
        if isinstance(node, dict):
            if isinstance(node.get("$ref"), str):
                refs.add(node["$ref"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(spec)
    assert "#/components/schemas/ScoreRequest" in refs
    dangling = sorted(r for r in refs if r.removeprefix("#/components/schemas/") not in schemas)
    assert not dangling, f"OpenAPI $refs with no schema: {dangling}"
    assert "temperature" in schemas["ScoreRequest"]["properties"]
    assert httpx.get(server.url + "/docs").status_code == 200
    # the bearer scheme is declared (generated clients know how to send a token); this server has none, so no operation requires it
    assert spec["components"]["securitySchemes"]["bearer"] == {"type": "http", "scheme": "bearer", "description": BEARER_DOC}
    assert not [p for p, ops in spec["paths"].items() for op in ops.values() if op.get("security")]


def test_tokenize_detokenize_use_the_teachers_tokenizer(server, tok):
    text = "the red car is near the house"
    r = httpx.post(server.url + "/v1/tokenize", json={"text": text}).json()
    assert r["ids"] == ids(tok, text)
    assert r["tokens"] == [tok.decode([i]) for i in r["ids"]]
    d = httpx.post(server.url + "/v1/detokenize", json={"ids": r["ids"]}).json()
    assert d["text"] == text
    bad = httpx.post(server.url + "/v1/detokenize", json={"ids": [1, -1]})
    assert_error(bad, 400, "invalid_request", "ids")


def test_metrics_count_requests_tokens_batches(server):
    before = metrics(server.url)
    ok = ("sopd_requests_total", (("code", "ok"),))
    bad = ("sopd_requests_total", (("code", "invalid_request"),))
    with TeacherClient(server.url) as c:
        for n in (3, 5):
            c.score([user("count")], [list(range(10, 10 + n))], top_k=2)
    send(server.url, "json", [[1, -5]], [user("x")])
    after = metrics(server.url)
    assert after[ok] - before.get(ok, 0) == 2
    assert after[bad] - before.get(bad, 0) == 1
    tokens = ("sopd_answer_tokens_total", ())
    assert after[tokens] - before.get(tokens, 0) == 8
    count = ("sopd_batch_requests_count", ())
    assert after[count] - before.get(count, 0) == 2
    assert ("sopd_queue_depth", ()) in after and after[("sopd_request_seconds_count", ())] >= 2
    assert ("sopd_image_cache_bytes", ()) in after
    cpu = ("process_cpu_seconds_total", ())  # the standard process metrics (Linux), which benchmarks read
    assert after[cpu] >= before[cpu] > 0 and after[("process_resident_memory_bytes", ())] > 1e6
    assert "sopd_requests_total" in httpx.get(server.url + "/metrics").text


def test_latency_buckets_reach_the_clients_longest_wait_and_the_model_is_a_metric(server):
    """A request as slow as a client waits for (the trainer's --teacher-timeout, TeacherClient's
    timeout) lands in a finite bucket; sopd_model_info names what /v1/info names."""
    from student_worker.config import TrainConfig

    longest_wait = max(TrainConfig().teacher_timeout, inspect.signature(TeacherClient).parameters["timeout"].default)
    families = {f.name: f for f in text_string_to_metric_families(httpx.get(server.url + "/metrics").text)}
    for name in ("sopd_request_seconds", "sopd_batch_seconds"):
        finite = [float(s.labels["le"]) for s in families[name].samples if s.name.endswith("_bucket") and s.labels["le"] != "+Inf"]
        assert max(finite) >= longest_wait and min(finite) <= 0.01, (name, finite)
    info = httpx.get(server.url + "/v1/info").json()
    (sample,) = [s for f in families.values() for s in f.samples if s.name == "sopd_model_info"]
    assert sample.value == 1
    assert sample.labels["model"] == info["model"] and sample.labels["tokenizer"] == info["tokenizer"]["sha256"]
    assert sample.labels["vocab_size"] == str(info["vocab_size"]) and sample.labels["model_type"] == info["model_type"]


def test_two_checkpoints_of_one_teacher_are_kept_apart_by_their_served_names(server, tiny_teacher, tok):
    """Same weights, tokenizer and vocabulary: only --served-model-name tells the pool they differ;
    the replica serving another name is refused, never mixed in."""
    engine = EngineConfig(model=str(tiny_teacher), served_model_name="teacher-ckpt-b", max_seq_len=MAX_SEQ)
    with BackgroundServer(ServeConfig(engine, port=0)) as other:
        info = httpx.get(other.url + "/v1/info").json()
        assert info["model"] == "teacher-ckpt-b" and httpx.get(other.url + "/readyz").json()["model"] == "teacher-ckpt-b"
        assert info["tokenizer"] == httpx.get(server.url + "/v1/info").json()["tokenizer"]
        with TeacherClient([server.url, other.url]) as c:
            for _ in range(4):
                c.score([user("which one?")], [ids(tok, "good day")], top_k=2)
            rows = {r["address"]: r for r in c.replicas()}
    assert rows[server.url]["refused"] is None and rows[server.url]["served"] == 4, rows
    assert "teacher-ckpt-b" in rows[other.url]["refused"] and rows[other.url]["served"] == 0, rows


# ---------------------------------------------------------------------------------------------
# 1. Replies over the wire equal the in-process reference
# ---------------------------------------------------------------------------------------------


CASES = {
    "text": ([{"role": "system", "content": "be brief"}, user("what colour is the sky?")], 1.0, 7),
    "image": ([user("what is in the picture?", sha(IMG_A))], 2.0, 5),
    "two-images": ([user("compare", sha(IMG_B), sha(IMG_C), images_first=False)], 0.7, 16),
}


@pytest.mark.parametrize("encoding", ["binary", "json"])
@pytest.mark.parametrize("case", CASES)
def test_reply_equals_reference(server, reference, tok, encoding, case):
    messages, temperature, k = CASES[case]
    answers = [ids(tok, "the red car is near the house"), ids(tok, "blue")]
    with TeacherClient(server.url, encoding=encoding) as c:
        reply = c.score(messages, answers, images=IMAGES, temperature=temperature, top_k=k, logprobs_dtype="float32")
    assert reply.lengths == [len(a) for a in answers] and reply.temperature == temperature and reply.top_k == k
    for i, ans in enumerate(answers):
        assert_matches_reference(reply.answer(i), reference.logprobs(messages, IMAGES, ans, temperature), ans, k)


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_reply_float16_and_full_logprobs_equal_reference(server, reference, tok, encoding):
    messages = [user("describe", sha(IMG_A))]
    ans = ids(tok, "a small red box")
    with TeacherClient(server.url, encoding=encoding) as c:
        reply = c.score(messages, [ans], images=IMAGES, temperature=1.5, top_k=10, return_full_logprobs=True)
    ref = reference.logprobs(messages, IMAGES, ans, 1.5)
    assert reply.full_logprobs.shape == ref.shape
    np.testing.assert_allclose(np.asarray(reply.full_logprobs, np.float64), ref, rtol=2e-3, atol=2e-3)
    assert_matches_reference(reply.answer(0), ref, ans, 10, topk_rtol=2e-3)


def test_raw_json_reply_is_plain_json(server, reference, tok):
    """A `curl`-style JSON request: the reply is ordinary JSON (lists of numbers) that equals the reference."""
    messages = [user("what is in the picture?", sha(IMG_A))]
    ans = ids(tok, "a dog")
    r = send(server.url, "json", [ans], messages, [IMG_A], temperature=2.0, top_k=3)
    assert r.status_code == 200 and r.headers["content-type"].startswith(codec.JSON)
    body = r.json()
    ref = reference.logprobs(messages, IMAGES, ans, 2.0)
    np.testing.assert_allclose(body["sampled_logprob"], ref[np.arange(len(ans)), ans], atol=1e-4)
    np.testing.assert_allclose(body["entropy"], -(np.exp(ref) * ref).sum(-1), atol=1e-4)
    assert np.asarray(body["topk_ids"]).shape == (len(ans), 3)
    # Accept overrides the request's encoding
    r2 = post(server.url, json.dumps(json_body([ans], messages, [IMG_A], temperature=2.0, top_k=3)).encode(), {**JSN, "accept": codec.BINARY})
    assert r2.headers["content-type"] == codec.BINARY
    np.testing.assert_array_equal(codec.decode_reply(r2.content).sampled_logprob, np.asarray(body["sampled_logprob"], np.float32))


def test_text_only_causal_lm_teacher_over_http(tmp_path_factory):
    lm = build_text_lm(tmp_path_factory.mktemp("http-text-lm"))
    reference = Reference(lm)
    tok = AutoTokenizer.from_pretrained(str(lm))
    messages = [{"role": "system", "content": "sys"}, user("tell me a story")]
    ans = ids(tok, "once upon a time there was a king")
    with BackgroundServer(ServeConfig(EngineConfig(model=str(lm)), port=0)) as srv:
        info = httpx.get(srv.url + "/v1/info").json()
        assert info["is_vision"] is False and info["model_type"] == "qwen2" and info["vocab_size"] == reference.vocab_size
        ref = reference.logprobs(messages, {}, ans, 2.0)
        for encoding in ("binary", "json"):
            with TeacherClient(srv.url, encoding=encoding) as c:
                reply = c.score(messages, [ans], temperature=2.0, top_k=6, logprobs_dtype="float32")
            assert_matches_reference(reply.answer(0), ref, ans, 6)
        r = send(srv.url, "binary", [[5, 6]], [user("x", sha(IMG_A))], [IMG_A])
        assert_error(r, 400, "invalid_request", "messages", words=["text-only"])
        assert_still_serving(srv.url)


# ---------------------------------------------------------------------------------------------
# 2. Concurrent requests are batched and give the same numbers as one by one
# ---------------------------------------------------------------------------------------------


def test_concurrent_requests_are_batched_and_equal_one_by_one(server, tok):
    reqs = [
        make_request([user("hello there")], [ids(tok, "hi how are you"), ids(tok, "the quick brown fox jumps over the lazy dog")], temperature=1.0, top_k=5, logprobs_dtype="float32"),
        make_request([user("what is it?", sha(IMG_A))], [ids(tok, "a car")], temperature=2.0, top_k=0, logprobs_dtype="float32"),
        make_request([user("compare", sha(IMG_B), sha(IMG_C))], [ids(tok, "the left one is bigger"), ids(tok, "same")], temperature=0.7, top_k=12, logprobs_dtype="float32"),
        make_request([{"role": "system", "content": "count"}, user("to three")], [ids(tok, "one two three")], temperature=4.0, top_k=1, logprobs_dtype="float32"),
        make_request([user("name it", sha(IMG_C))], [ids(tok, "a very small square")], temperature=1.3, top_k=16, logprobs_dtype="float32"),
        make_request([user("say yes")], [ids(tok, "yes")], temperature=0.5, top_k=3, logprobs_dtype="float32"),
    ]
    with TeacherClient(server.url) as c:
        alone = [c.score_request(r, IMAGES) for r in reqs]
    before = metrics(server.url)

    async def together():
        async with AsyncTeacherClient(server.url) as ac:
            return await asyncio.gather(*(ac.score_request(r, IMAGES) for r in reqs))

    batched = asyncio.run(together())
    after = metrics(server.url)
    n_batches = after[("sopd_batch_requests_count", ())] - before[("sopd_batch_requests_count", ())]
    n_items = after[("sopd_batch_requests_sum", ())] - before[("sopd_batch_requests_sum", ())]
    single = after[("sopd_batch_requests_bucket", (("le", "1.0"),))] - before[("sopd_batch_requests_bucket", (("le", "1.0"),))]
    assert n_items == len(reqs)
    assert n_batches < len(reqs) and single < n_batches, "some device batch should have held more than one request"
    for b, s, r in zip(batched, alone, reqs):
        assert b.request_id == r.request_id and b.lengths == s.lengths
        for f in ("tail_logprob", "entropy", "sampled_logprob", "topk_logprobs"):
            np.testing.assert_allclose(getattr(b, f), getattr(s, f), atol=1e-5, rtol=1e-5, err_msg=f)
        diff = b.topk_ids != s.topk_ids  # ids may swap only between tied entries
        np.testing.assert_allclose(b.topk_logprobs[diff], s.topk_logprobs[diff], atol=1e-5)


# ---------------------------------------------------------------------------------------------
# 3. Images: bytes once, then by hash; a hash the server does not hold
# ---------------------------------------------------------------------------------------------


def test_image_by_bytes_then_by_hash_gives_identical_results(server, tok):
    img = png_bytes(36, 52, seed=11)
    msgs = [user("what is this?", sha(img))]
    ans = [ids(tok, "a blue cat on a mat")]
    first_body = raw_frame(*frame_parts(ans, msgs, [img], temperature=2.0, top_k=8))
    second_body = raw_frame(*frame_parts(ans, msgs, [], temperature=2.0, top_k=8))
    assert img in first_body and img not in second_body and len(second_body) < len(img)
    r1, r2 = post(server.url, first_body, BIN), post(server.url, second_body, BIN)
    assert r1.status_code == 200 and r2.status_code == 200, r2.text
    a, b = codec.decode_reply(r1.content), codec.decode_reply(r2.content)
    for f in ("topk_ids", "topk_logprobs", "tail_logprob", "entropy", "sampled_logprob"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_client_sends_image_bytes_only_once(server, tok):
    img = png_bytes(44, 44, seed=12)
    bodies = []
    with TeacherClient(server.url) as c:
        # score requests only: the client's first call to a replica is preceded by a GET of its info
        c._http.event_hooks["request"].append(lambda req: req.method == "POST" and bodies.append(req.content))
        r1 = c.score([user("and this?", sha(img))], [ids(tok, "a red box")], images={sha(img): img}, top_k=4)
        r2 = c.score([user("and this?", sha(img))], [ids(tok, "a red box")], images={sha(img): img}, top_k=4)
    assert len(bodies) == 2 and img in bodies[0] and img not in bodies[1]
    np.testing.assert_array_equal(r1.sampled_logprob, r2.sampled_logprob)
    np.testing.assert_array_equal(r1.topk_ids, r2.topk_ids)


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_unknown_image_hash_is_409_image_not_found(server, encoding):
    unseen = png_bytes(20, 20, seed=404)
    r = send(server.url, encoding, [[5, 6]], [user("what?", sha(unseen))])
    assert_error(r, 409, "image_not_found", "messages[0].content[0]", words=[sha(unseen)])
    assert_still_serving(server.url)


def test_client_recovers_from_image_not_found(tiny_teacher, tok):
    """An image cache that holds one image: the client's second image evicts the first, the client
    still believes the server holds it, gets 409 and re-sends the bytes on its own."""
    cfg = ServeConfig(EngineConfig(model=str(tiny_teacher), image_cache_bytes=1), port=0)
    a, b = png_bytes(40, 40, seed=21), png_bytes(40, 40, seed=22)
    imgs = {sha(a): a, sha(b): b}
    ans = [ids(tok, "a cat")]
    with BackgroundServer(cfg) as srv, TeacherClient(srv.url) as c:
        bodies = []
        c._http.event_hooks["request"].append(lambda req: bodies.append(req.content))
        first = c.score([user("x", sha(a))], ans, images=imgs, top_k=4, logprobs_dtype="float32")
        c.score([user("x", sha(b))], ans, images=imgs, top_k=4)  # evicts a
        n = len(bodies)
        again = c.score([user("x", sha(a))], ans, images=imgs, top_k=4, logprobs_dtype="float32")
        m = metrics(srv.url)
    assert m[("sopd_requests_total", (("code", "image_not_found"),))] == 1
    assert len(bodies) == n + 2 and a not in bodies[n] and a in bodies[n + 1]
    np.testing.assert_array_equal(first.sampled_logprob, again.sampled_logprob)
    np.testing.assert_array_equal(first.topk_logprobs, again.topk_logprobs)


def test_request_whose_images_exceed_the_cache_is_scored(tiny_teacher, reference, tok):
    """A cache that holds one image and a request with two: both are decoded into the request and
    scored (the second one evicted the first from the cache, which used to fail the request with
    409 however often the client re-sent the bytes)."""
    cfg = ServeConfig(EngineConfig(model=str(tiny_teacher), image_cache_bytes=1), port=0)
    a, b = png_bytes(40, 40, seed=31), png_bytes(36, 44, seed=32)
    imgs = {sha(a): a, sha(b): b}
    messages = [user("compare", sha(a), sha(b))]
    ans = ids(tok, "the left one")
    with BackgroundServer(cfg) as srv, TeacherClient(srv.url) as c:
        first = c.score(messages, [ans], images=imgs, temperature=2.0, top_k=4, logprobs_dtype="float32")
        assert len(srv.service.engine.images) == 1
        again = c.score(messages, [ans], images=imgs, temperature=2.0, top_k=4, logprobs_dtype="float32")  # by hash: 409, then the bytes
        assert_still_serving(srv.url)
    ref = reference.logprobs(messages, imgs, ans, 2.0)
    assert_matches_reference(first.answer(0), ref, ans, 4)
    np.testing.assert_array_equal(first.sampled_logprob, again.sampled_logprob)


# ---------------------------------------------------------------------------------------------
# 5. Bad input: a 4xx naming the field, and the server keeps serving. One test per case.
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["garbage", "bad-magic", "header-not-json", "header-not-object", "reply-kind", "tensors-garbage"])
def test_malformed_frame(server, variant):
    header, tensors = frame_parts([[5, 6]], [user("x")])
    good = raw_frame(header, tensors)
    head_end = FRAME_PREFIX.size + len(json.dumps(header).encode())
    body = {
        "garbage": b"\x00\x01 this is not a frame at all",
        "bad-magic": b"PDOS" + good[4:],
        "header-not-json": FRAME_PREFIX.pack(b"SOPD", 1, 1, 0, 9) + b"{not json",
        "header-not-object": FRAME_PREFIX.pack(b"SOPD", 1, 1, 0, 2) + b"[]",
        "reply-kind": raw_frame(header, tensors, kind=2),
        "tensors-garbage": good[:head_end] + b"\xff" * 40,
    }[variant]
    r = post(server.url, body, BIN)
    assert_error(r, 400, "invalid_frame")
    assert "frame" in r.json()["error"]["message"] or "tensor" in r.json()["error"]["message"]
    assert_still_serving(server.url)


def test_malformed_json_body(server):
    r = post(server.url, b'{"messages": [{"role": "user", "content": "x"}], "answers": [[1, 2]', JSN)
    assert_error(r, 400, "invalid_request", words=["json"])
    assert_still_serving(server.url)


@pytest.mark.parametrize("cut", ["prefix", "header", "tensors"])
def test_truncated_frame(server, cut):
    header, tensors = frame_parts([[5, 6, 7, 8]], [user("a fairly long prompt to cut")])
    good = raw_frame(header, tensors)
    head_end = 12 + len(json.dumps(header).encode())
    body = {"prefix": good[:7], "header": good[: head_end - 10], "tensors": good[: head_end + (len(good) - head_end) // 2]}[cut]
    r = post(server.url, body, BIN)
    assert_error(r, 400, "invalid_frame", words=["truncated" if cut != "prefix" else "shorter"])
    assert_still_serving(server.url)


@pytest.mark.parametrize("where", ["frame-prefix", "frame-header", "json"])
def test_unknown_protocol_version(server, where):
    header, tensors = frame_parts([[5, 6]], [user("x")])
    if where == "frame-prefix":
        r = post(server.url, raw_frame(header, tensors, version=2), BIN)
    elif where == "frame-header":
        r = post(server.url, raw_frame({**header, "version": 2}, tensors), BIN)
    else:
        r = send(server.url, "json", [[5, 6]], [user("x")], version=2)
    assert_error(r, 400, "unsupported_version", "version", words=["2"])
    assert_still_serving(server.url)


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_token_id_at_or_above_vocab(server, encoding):
    v = httpx.get(server.url + "/v1/info").json()["vocab_size"]
    r = send(server.url, encoding, [[5, 6], [7, 8, v]], [user("x")])
    assert_error(r, 400, "invalid_request", "answers[1][2]", words=[str(v)])
    assert send(server.url, encoding, [[5, v - 1]], [user("x")]).status_code == 200  # the last valid id
    assert_still_serving(server.url)


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_token_id_negative(server, encoding):
    r = send(server.url, encoding, [[5, -3, 6]], [user("x")])
    assert_error(r, 400, "invalid_request", "answers[0][1]", words=["-3"])
    assert_still_serving(server.url)


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_empty_answer(server, encoding):
    r = send(server.url, encoding, [[5, 6], []], [user("x")])
    assert_error(r, 400, "invalid_request", "answers[1]")
    assert_still_serving(server.url)


def test_prompt_plus_answer_over_max_length(server):
    fits = MAX_SEQ - 40
    assert send(server.url, "binary", [[5] * fits], [user("x")]).status_code == 200
    r = send(server.url, "binary", [[5, 6], [5] * MAX_SEQ], [user("x")])
    assert_error(r, 400, "too_long", "answers[1]", words=[str(MAX_SEQ)])
    assert_still_serving(server.url)


@pytest.mark.parametrize("encoding", ["binary", "json"])
@pytest.mark.parametrize("temperature", [0.0, -1.5])
def test_temperature_not_positive(server, encoding, temperature):
    r = send(server.url, encoding, [[5, 6]], [user("x")], temperature=temperature)
    assert_error(r, 400, "invalid_request", "temperature")
    assert_still_serving(server.url)


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_temperature_nan(server, encoding):
    r = send(server.url, encoding, [[5, 6]], [user("x")], temperature=float("nan"))
    assert_error(r, 400, "invalid_request", "temperature", words=["nan"])
    assert_still_serving(server.url)


@pytest.mark.parametrize("encoding", ["binary", "json"])
@pytest.mark.parametrize("sign", [1, -1])
def test_temperature_inf(server, encoding, sign):
    r = send(server.url, encoding, [[5, 6]], [user("x")], temperature=sign * float("inf"))
    assert_error(r, 400, "invalid_request", "temperature", words=["inf"])
    assert_still_serving(server.url)


def test_top_k_above_server_limit(server):
    assert send(server.url, "binary", [[5, 6]], [user("x")], top_k=MAX_TOP_K).status_code == 200
    r = send(server.url, "binary", [[5, 6]], [user("x")], top_k=MAX_TOP_K + 1)
    assert_error(r, 400, "invalid_request", "top_k", words=[str(MAX_TOP_K)])
    assert_still_serving(server.url)


@pytest.mark.parametrize("kind", ["not-an-image", "truncated-png"])
def test_corrupt_image(server, kind):
    data = b"definitely not an image file" if kind == "not-an-image" else png_bytes(50, 50, seed=7)[:300]
    r = send(server.url, "binary", [[5, 6]], [user("x", sha(data))], [data])
    assert_error(r, 400, "invalid_image", "images[0]")
    assert_still_serving(server.url)


@pytest.mark.parametrize("kind", ["header-declares-1e10-pixels", "real-image-over-max-pixels"])
def test_decompression_bomb(server, kind):
    data = bomb_png() if kind.startswith("header") else solid_png(1000, 1100)
    assert len(data) < MAX_BODY // 4  # small on the wire
    r = send(server.url, "binary", [[5, 6]], [user("x", sha(data))], [data])
    assert_error(r, 400, "invalid_image", "images[0]")
    assert_still_serving(server.url)


def test_extreme_aspect_ratio_image_is_a_4xx(server):
    """A valid 1x250 PNG: the image processor refuses aspect ratios over 200. That is bad input
    (4xx invalid_image), not a server error the client would retry for minutes."""
    data = png_bytes(1, 250, seed=8)
    r = send(server.url, "binary", [[5, 6]], [user("x", sha(data))], [data])
    # One more round trip before asserting: a 500 makes the server thread log a traceback after
    # replying, and CPython 3.11's traceback formatting (ast.parse) is not safe to race with
    # pytest's own failure rendering in this thread (SystemError: AST constructor recursion depth).
    assert_still_serving(server.url)
    assert_error(r, 400, "invalid_image", "images[0]")


def test_every_error_code_has_a_status():
    assert set(HTTP_STATUS) == set(ErrorCode)
    assert all(400 <= HTTP_STATUS[c] < 500 for c in ErrorCode if not c.retryable)


def test_answer_with_a_forbidden_token_is_422_naming_it(server, tok):
    """Vision placeholders and <|im_start|> may not stand in an answer. Next to an image, an
    <|image_pad|> in a lone answer used to fail the forward (500; beside a second answer the
    shared-prompt pass scored it as text); now it is refused before it reaches the batch."""
    messages = [user("what is in the picture?", sha(IMG_A))]
    good = ids(tok, "a red car")
    for encoding in ("binary", "json"):
        for token in ("<|image_pad|>", "<|video_pad|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>", "<|im_start|>"):
            bad = good[:2] + [tok.convert_tokens_to_ids(token)] + good[2:]
            for answers, field in (([bad], "answers[0][2]"), ([good, bad], "answers[1][2]")):
                r = send(server.url, encoding, answers, messages, [IMG_A])
                assert_error(r, 422, "invalid_answer_token", field, words=[token])
    with TeacherClient(server.url) as c, pytest.raises(SopdError) as e:
        c.score(messages, [good + [tok.convert_tokens_to_ids("<|image_pad|>")]], images=IMAGES, top_k=4)
    assert e.value.status == 422 and e.value.code == ErrorCode.INVALID_ANSWER_TOKEN and e.value.param == f"answers[0][{len(good)}]"
    # EOS ends every answer; grounding and tool-call tokens are text an assistant may write.
    legal = [tok.convert_tokens_to_ids(t) for t in ("<|im_end|>", "<|endoftext|>", "<|box_start|>", "<tool_call>", "<think>")]
    r = send(server.url, "binary", [good + legal], messages, [IMG_A])
    assert r.status_code == 200, r.text
    assert codec.decode_reply(r.content).lengths == [len(good) + len(legal)]
    assert_still_serving(server.url)


def test_too_many_images(server):
    three = [IMG_A, IMG_B, IMG_C]
    r = send(server.url, "binary", [[5, 6]], [user("x", *(sha(b) for b in three))], three)
    assert_error(r, 400, "invalid_request", "messages", words=[str(MAX_IMAGES)])
    assert_still_serving(server.url)


@pytest.mark.parametrize("upload", ["content-length", "chunked"])
def test_body_over_size_limit(server, upload):
    big = png_bytes(200, 200, seed=9)
    assert len(big) > MAX_BODY
    body = raw_frame(*frame_parts([[5, 6]], [user("x", sha(big))], [big]))
    if upload == "content-length":
        r = post(server.url, body, BIN)
    else:
        r = post(server.url, (body[i : i + 8192] for i in range(0, len(body), 8192)), BIN)
    assert_error(r, 413, "payload_too_large", words=[str(MAX_BODY)])
    assert_still_serving(server.url)


def test_unsupported_content_type(server):
    r = post(server.url, b"answers=1,2", {"content-type": "text/plain"})
    assert_error(r, 415, "unsupported_media_type", words=["content-type", codec.BINARY])
    assert_still_serving(server.url)


def test_client_raises_4xx_at_once(server):
    """The client does not retry bad input: it raises SopdError with the status and field."""
    with TeacherClient(server.url, retry=RetryPolicy(deadline_s=30)) as c:
        t0 = time.monotonic()
        with pytest.raises(SopdError) as e:
            c.score([user("x")], [[5, 6]], top_k=MAX_TOP_K + 1)
    assert time.monotonic() - t0 < 5
    assert e.value.status == 400 and e.value.code == ErrorCode.INVALID_REQUEST and e.value.param == "top_k"
    assert e.value.is_refusal and not isinstance(e.value, TeacherUnavailable)


# ---------------------------------------------------------------------------------------------
# 6. The real `sopd teacher serve` process
# ---------------------------------------------------------------------------------------------


def test_serve_cli_subprocess_scores_and_exits_on_sigterm(tiny_teacher, tmp_path, tok):
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sopd.cli", "teacher", "serve", "--model", str(tiny_teacher), "--port", "0", "--port-file", str(port_file), "--log-level", "warning",
         "--served-model-name", "cli-named"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        deadline = time.monotonic() + 90
        while not port_file.exists():
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline, "no port file"
            time.sleep(0.1)
        url = f"http://127.0.0.1:{int(port_file.read_text())}"
        while True:
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < deadline, "not ready"
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        assert httpx.get(url + "/healthz").status_code == 200
        with TeacherClient(url) as c:
            assert c.info().model == "cli-named"  # --served-model-name reaches the engine
            reply = c.score([user("hello")], [ids(tok, "good day")], top_k=3)
        assert reply.lengths == [len(ids(tok, "good day"))] and np.isfinite(reply.sampled_logprob).all()
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        rc = proc.wait(timeout=30)
        assert time.monotonic() - t0 < 30
        assert rc == 0, f"exit status {rc} after SIGTERM; output:\n{proc.stdout.read().decode()[-2000:]}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

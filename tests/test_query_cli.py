"""`sopd teacher query`, run as the real console command against a real server."""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from transformers import AutoTokenizer

from protocol.client import TeacherClient
from protocol.schema import ImagePart, Message, TextPart
from sopd.query import add_cli
from teacher_fixtures import Reference, png_bytes, sha
from teacher_server.engine import EngineConfig
from teacher_server.serve import BackgroundServer, ServeConfig

PROMPT = "what is in the picture?"
ANSWER = "a red car near the house"


@pytest.fixture(scope="module")
def server(tiny_teacher):
    with BackgroundServer(ServeConfig(EngineConfig(model=str(tiny_teacher)), port=0)) as s:
        yield s


@pytest.fixture(scope="module")
def tok(tiny_teacher):
    return AutoTokenizer.from_pretrained(str(tiny_teacher))


@pytest.fixture(scope="module")
def image_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("query") / "picture.png"
    path.write_bytes(png_bytes(48, 40, seed=31))
    return path


def sopd(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "sopd.cli", "teacher", "query", *args], capture_output=True, text=True, timeout=timeout)


def query_json(url, *extra):
    r = sopd("--teacher", url, "--prompt", PROMPT, "--answer", ANSWER, "--json", *extra)
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected exactly one JSON object, got:\n{r.stdout}"
    return json.loads(lines[0])


def direct(url, ids, *, image: bytes | None, temperature: float, top_k: int):
    content = ([ImagePart(sha256=sha(image))] if image else []) + [TextPart(text=PROMPT)]
    with TeacherClient(url) as c:
        return c.score([Message(role="user", content=content)], [ids], images={sha(image): image} if image else {}, temperature=temperature, top_k=top_k, logprobs_dtype="float32")


def check_schema(out: dict, top_k: int) -> None:
    assert set(out) == {"model", "temperature", "tokens"}
    assert isinstance(out["model"], str) and isinstance(out["temperature"], float)
    assert isinstance(out["tokens"], list) and out["tokens"]
    for t in out["tokens"]:
        assert set(t) == {"id", "text", "logprob", "entropy", "tail_logprob", "top"}
        assert isinstance(t["id"], int) and isinstance(t["text"], str)
        for key in ("logprob", "entropy", "tail_logprob"):
            assert isinstance(t[key], float), key
        assert len(t["top"]) == top_k
        for e in t["top"]:
            assert set(e) == {"id", "logprob"} and isinstance(e["id"], int) and isinstance(e["logprob"], float)


def check_values(out: dict, reply, ids: list[int], tok) -> None:
    assert [t["id"] for t in out["tokens"]] == ids
    assert [t["text"] for t in out["tokens"]] == [tok.decode([i]) for i in ids]
    np.testing.assert_allclose([t["logprob"] for t in out["tokens"]], reply.sampled_logprob, atol=1e-6)
    np.testing.assert_allclose([t["entropy"] for t in out["tokens"]], reply.entropy, atol=1e-6)
    np.testing.assert_allclose([t["tail_logprob"] for t in out["tokens"]], reply.tail_logprob, atol=1e-6)
    assert [[e["id"] for e in t["top"]] for t in out["tokens"]] == reply.topk_ids.tolist()
    np.testing.assert_allclose([[e["logprob"] for e in t["top"]] for t in out["tokens"]], reply.topk_logprobs, atol=1e-6)


def test_query_json_schema_and_values(server, tok, tiny_teacher):
    out = query_json(server.url, "--top-k", "4", "--temperature", "1.5")
    check_schema(out, 4)
    assert out["temperature"] == 1.5 and out["model"] == tiny_teacher.name
    ids = tok(ANSWER, add_special_tokens=False)["input_ids"]  # tokenised by the teacher's tokenizer
    reply = direct(server.url, ids, image=None, temperature=1.5, top_k=4)
    check_values(out, reply, ids, tok)
    # and the numbers are the model's own tempered log-probs
    ref = Reference(tiny_teacher).logprobs([{"role": "user", "content": [{"type": "text", "text": PROMPT}]}], {}, ids, 1.5)
    np.testing.assert_allclose([t["logprob"] for t in out["tokens"]], ref[np.arange(len(ids)), ids], atol=1e-4)
    np.testing.assert_allclose([t["entropy"] for t in out["tokens"]], -(np.exp(ref) * ref).sum(-1), atol=1e-4)


def test_query_defaults_top5_temperature2(server):
    out = query_json(server.url)
    check_schema(out, 5)
    assert out["temperature"] == 2.0


def test_query_with_image(server, tok, image_file):
    out = query_json(server.url, "--image", str(image_file), "--top-k", "3")
    check_schema(out, 3)
    ids = tok(ANSWER, add_special_tokens=False)["input_ids"]
    with_image = direct(server.url, ids, image=image_file.read_bytes(), temperature=2.0, top_k=3)
    check_values(out, with_image, ids, tok)
    without = direct(server.url, ids, image=None, temperature=2.0, top_k=3)
    assert not np.allclose(with_image.sampled_logprob, without.sampled_logprob, atol=1e-4), "the image should change the scores"


def test_query_table_shows_every_token(server, tok, tiny_teacher):
    r = sopd("--teacher", server.url, "--prompt", PROMPT, "--answer", ANSWER, "--top-k", "2")
    assert r.returncode == 0, r.stderr
    ids = tok(ANSWER, add_special_tokens=False)["input_ids"]
    rows = [line for line in r.stdout.splitlines()[3:] if line.strip()]
    assert len(rows) == len(ids)
    for row, i in zip(rows, ids):
        assert repr(tok.decode([i])) in row
    assert tiny_teacher.name in r.stdout.splitlines()[0]
    with pytest.raises(json.JSONDecodeError):
        json.loads(r.stdout)


def test_query_unreachable_teacher_fails_clearly(tmp_path):
    """It gives up at --timeout (1 s here, so the test does not wait out the default's retries),
    and the default itself gives up well within the 40 s this test allows."""
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    r = sopd("--teacher", url, "--prompt", "x", "--answer", "y", "--json", "--timeout", "1", timeout=90)
    elapsed = time.monotonic() - t0
    assert r.returncode != 0
    assert r.stdout.strip() == ""
    assert "error" in r.stderr.lower() and url in r.stderr
    assert "Traceback" not in r.stderr
    assert elapsed < 40, f"took {elapsed:.1f}s to give up"
    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    assert parser.parse_args(["query", "--teacher", url, "--prompt", "x", "--answer", "y"]).timeout <= 30


def test_query_url_without_scheme_fails_clearly():
    """A URL without http:// is a usage error: one clear line and exit 2, not a traceback."""
    r = sopd("--teacher", "127.0.0.1:1", "--prompt", "x", "--answer", "y", timeout=30)
    assert r.returncode != 0 and r.stdout.strip() == ""
    assert "http://" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_query_empty_answer_fails_clearly(server):
    r = sopd("--teacher", server.url, "--prompt", "x", "--answer", "")
    assert r.returncode != 0 and r.stdout.strip() == ""
    assert "answer" in r.stderr and "Traceback" not in r.stderr, r.stderr



def test_teacher_info_wait_for_waits_for_a_late_teacher_and_gives_up_on_none(tiny_teacher, capsys):
    """`sopd teacher info --wait-for 1` (what the README runs after `sopd teacher serve ... &`):
    a teacher that starts listening a second later is waited for and listed (exit 0); with none,
    exit 1 once --ready-timeout has passed."""
    import threading

    from sopd import cli

    with socket.socket() as s:  # a port nobody listens on yet
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    assert cli.main(["teacher", "info", "--teacher", url, "--wait-for", "1", "--ready-timeout", "1.5", "--timeout", "1"]) == 1
    assert time.monotonic() - t0 >= 1.5 and "no answer" in capsys.readouterr().out
    late = ServeConfig(EngineConfig(model=str(tiny_teacher)), port=port)
    started = []
    timer = threading.Timer(1.0, lambda: started.append(BackgroundServer(late)))
    timer.start()
    try:
        assert cli.main(["teacher", "info", "--teacher", url, "--wait-for", "1", "--ready-timeout", "120", "--json"]) == 0
        (row,) = json.loads(capsys.readouterr().out)
        assert row["answers"] and row["address"] == url and row["model"]
    finally:
        timer.join()
        for server in started:
            server.stop()

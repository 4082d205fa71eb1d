"""`teacher_server.local.LocalTeacher` and the trainer's `--teacher local:DIR`.

- the in-process teacher answers as the HTTP server does (same model, same request): replies,
  info, vocab, tokenize; images sent once and then by hash; concurrent calls are safe;
- `sopd student train --teacher local:DIR` runs and logs losses;
- the same 2-step run with the teacher over HTTP and in-process gives the same losses (same seed):
  both paths feed the divergence identical targets.

xs presets throughout (~0.3M parameters); ~10 s in all on 2 CPU cores.
"""

from __future__ import annotations

import hashlib
import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from student_fixtures import data_dir, make_config, teacher, train_records  # noqa: F401 (fixtures)

from protocol.client import TeacherClient
from protocol.errors import ErrorCode, SopdError
from protocol.schema import ImagePart, Message, TextPart
from sopd import cli
from student_worker.config import ConfigError
from student_worker.teacher import parse_teacher_address
from student_worker.train import EXIT_OK, EXIT_USAGE, train
from teacher_server.local import LocalTeacher

FIELDS = ("topk_logprobs", "tail_logprob", "entropy", "sampled_logprob", "full_logprobs")


@pytest.fixture(scope="module")
def local(tiny_teacher):
    with LocalTeacher(tiny_teacher) as t:
        yield t


@pytest.fixture(scope="module")
def client(teacher):
    with TeacherClient(teacher.url) as c:
        yield c


def _request(data_dir):
    png = (data_dir / "images" / "train_0.png").read_bytes()
    digest = hashlib.sha256(png).hexdigest()
    messages = [Message(role="user", content=[ImagePart(sha256=digest), TextPart(text="Where should the robot go?")])]
    answers = [[5, 17, 42, 3, 99], [7, 7, 1]]
    return messages, answers, {digest: png}, digest


def _assert_same(a, b, atol=1e-6):
    """Equal replies. One request is one forward on both paths, so the values are bit-identical
    on this machine; the tolerance (fp32: 1e-6; fp16: one unit in the last place) only leaves
    room for BLAS kernels that vary with thread timing."""
    assert a.lengths == b.lengths and a.top_k == b.top_k and a.model == b.model and a.temperature == b.temperature
    np.testing.assert_array_equal(a.topk_ids, b.topk_ids)
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype, name
        rtol = 2.0**-10 if x.dtype == np.float16 else 0.0
        np.testing.assert_allclose(x.astype(np.float64), y.astype(np.float64), atol=atol, rtol=rtol, err_msg=name)


@pytest.mark.parametrize("kw", [
    dict(temperature=2.0, top_k=5, return_full_logprobs=True, logprobs_dtype="float32"),
    dict(temperature=1.0, top_k=20),  # the defaults on the wire: fp16 log-probs
])
def test_replies_equal_the_servers(local, client, data_dir, kw):
    messages, answers, images, _ = _request(data_dir)
    over_http = client.score(messages, answers, images=images, **kw)
    in_process = local.score(messages, answers, images=images, **kw)
    _assert_same(in_process, over_http)


def test_info_vocab_tokenize_equal_the_servers(local, client):
    a, b = local.info(), client.info()
    assert a.limits.max_body_bytes is None  # no transport, no body limit
    a.limits.max_body_bytes = b.limits.max_body_bytes
    assert a == b
    assert local.vocab() == client.vocab()
    assert local.tokenize("Move left.") == client.tokenize("Move left.")
    assert local.detokenize([5, 17]) == client.detokenize([5, 17])
    assert local.endpoints == [f"local:{local.engine.config.model}"]


def test_images_by_hash_and_errors(tiny_teacher, data_dir):
    messages, answers, images, digest = _request(data_dir)
    with LocalTeacher(tiny_teacher) as t:
        with pytest.raises(SopdError) as e:  # neither bytes nor held: the client's own error
            t.score(messages, answers)
        assert e.value.code == ErrorCode.INVALID_REQUEST
        first = t.score(messages, answers, images=images, top_k=5)
        assert digest in t.engine.images
        again = t.score(messages, answers, top_k=5)  # held now: by hash alone, as over HTTP
        _assert_same(again, first, atol=0)
        with pytest.raises(SopdError) as e:  # the engine's own checks still run
            t.score(messages, [[10**6]], images=images)
        assert e.value.code == ErrorCode.INVALID_REQUEST
    with pytest.raises(SopdError) as e:
        t.info()
    assert e.value.code == ErrorCode.NOT_READY


def test_answer_with_a_vision_placeholder_is_refused_as_over_http(local, data_dir):
    messages, answers, images, _ = _request(data_dir)
    pad = local.engine.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    with pytest.raises(SopdError) as e:
        local.score(messages, [answers[0], [7, 7, pad]], images=images)
    assert e.value.code == ErrorCode.INVALID_ANSWER_TOKEN and e.value.param == "answers[1][2]"
    assert "<|image_pad|>" in e.value.message
    assert local.score(messages, answers, images=images).lengths == [len(a) for a in answers]  # still scoring


def test_concurrent_scores_equal_serial(local, data_dir):
    messages, answers, images, _ = _request(data_dir)
    kw = dict(temperature=2.0, top_k=5, logprobs_dtype="float32")
    serial = local.score(messages, answers, images=images, **kw)
    with ThreadPoolExecutor(4) as pool:
        replies = list(pool.map(lambda _: local.score(messages, answers, images=images, **kw), range(8)))
    for r in replies:
        _assert_same(r, serial, atol=0)


def test_concurrent_requests_share_a_forward_and_fail_alone(tiny_teacher, data_dir):
    """Requests sent at once (as the trainer sends a micro-batch's) go to the engine together; a
    bad one among them fails alone, and the others get the replies they get one at a time."""
    messages, answers, images, _ = _request(data_dir)
    kw = dict(temperature=2.0, top_k=5, logprobs_dtype="float32")
    with LocalTeacher(tiny_teacher, threads=1, max_wait_ms=50) as t:
        serial = t.score(messages, answers, images=images, **kw)
        registry = t.service.metrics.registry  # the server's sopd_batch_requests histogram: one sample a batch
        before = [registry.get_sample_value(f"sopd_batch_requests_{s}") for s in ("count", "sum")]
        bad = [[10**6]]
        with ThreadPoolExecutor(4) as pool:
            futures = [pool.submit(t.score, messages, bad if i == 2 else answers, images=images, **kw) for i in range(4)]
        with pytest.raises(SopdError) as e:
            futures[2].result()
        assert e.value.code == ErrorCode.INVALID_REQUEST
        for i in (0, 1, 3):
            _assert_same(futures[i].result(), serial, atol=1e-5)
        batches, scored = (registry.get_sample_value(f"sopd_batch_requests_{s}") - b for s, b in zip(("count", "sum"), before))
        assert scored == 3 and batches < 3, (batches, scored)


def test_a_micro_batch_is_one_teacher_batch(tiny_teacher, data_dir):
    """The trainer's scorer sends a micro-batch as one request group: the batcher runs the three
    requests as one batch, though its own window (0 ms here) would take them as they come."""
    from student_worker.data import load_records
    from student_worker.rollout import MicroBatch, StudentPrompt
    from student_worker.teacher import TeacherScorer

    records = load_records(str(data_dir / "train.jsonl"))[:3]
    prompts = [StudentPrompt(r.index, None, None, None, None, tuple(p.read_bytes() for p in r.images)) for r in records]
    cfg = make_config(tiny_teacher, f"local:{tiny_teacher}", data_dir, data_dir / "unused", top_k=4, full_logprobs=False)
    with LocalTeacher(tiny_teacher, threads=1, max_wait_ms=0, max_group_wait_ms=5000) as t:
        registry = t.service.metrics.registry
        before = [registry.get_sample_value(f"sopd_batch_requests_{s}") or 0.0 for s in ("count", "sum")]
        scorer = TeacherScorer(t, cfg, stopping=lambda: False)
        mb = MicroBatch(prompts, [[[5, 17, 42]], [[7, 7]], [[9]]])
        scorer.submit(mb, records)
        targets = scorer.join(mb)
        scorer.pool.shutdown()
        batches, scored = (registry.get_sample_value(f"sopd_batch_requests_{s}") - b for s, b in zip(("count", "sum"), before))
    assert (batches, scored) == (1, 3) and targets.entropy.shape[0] == 6


def test_dedicated_thread(tiny_teacher, local, data_dir):
    """threads=N: the engine runs on its own thread with N intra-op threads; the caller's own
    thread count is left alone, and the replies are the same."""
    import torch

    messages, answers, images, _ = _request(data_dir)
    kw = dict(temperature=2.0, top_k=5, logprobs_dtype="float32")
    before = torch.get_num_threads()
    with LocalTeacher(tiny_teacher, threads=1) as t:
        _assert_same(t.score(messages, answers, images=images, **kw), local.score(messages, answers, images=images, **kw))
        assert t.device.submit(torch.get_num_threads).result() == 1
        with ThreadPoolExecutor(1) as fresh:  # a thread that starts now gets the process default
            assert fresh.submit(torch.get_num_threads).result() == before
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError):
        LocalTeacher(local.engine, threads=0)


def test_address_parsing(tiny_teacher, tmp_path):
    assert parse_teacher_address(f"local:{tiny_teacher}") == ("local", str(tiny_teacher))
    assert parse_teacher_address("http://a:1, http://b:2") == ("client", ["http://a:1", "http://b:2"])
    with pytest.raises(ConfigError, match="not a folder"):
        parse_teacher_address(f"local:{tmp_path / 'missing'}")
    with pytest.raises(ConfigError, match="cannot be mixed"):
        parse_teacher_address(f"http://a:1,local:{tiny_teacher}")


# ---------------------------------------------------------------------------------------------
# The trainer
# ---------------------------------------------------------------------------------------------


def test_cli_trains_with_a_local_teacher(tiny_teacher, tiny_student, data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("sys.argv", ["sopd"])  # cli.main rewrites sys.argv
    out = tmp_path / "run"
    args = ["student", "train", "--teacher", f"local:{tiny_teacher}", "--model", str(tiny_student),
            "--data", str(data_dir / "train.jsonl"), "--out", str(out), "--max-steps", "3", "--lr", "1e-3",
            "--batch-size", "2", "--samples-per-prompt", "2", "--max-new-tokens", "8", "--no-progress"]
    assert cli.main(args) == EXIT_OK
    assert f"at local:{tiny_teacher}" in capsys.readouterr().out
    rows = train_records(out)
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert all(math.isfinite(r["loss"]) and r["teacher_ms"] > 0 for r in rows)
    assert (out / "latest").exists() and (out / "curves.png").exists()

    bad = args[:3] + [f"local:{tmp_path / 'missing'}"] + args[4:]
    bad[bad.index("--out") + 1] = str(tmp_path / "run2")  # a fresh folder: the teacher check is what fails
    assert cli.main(bad) == EXIT_USAGE
    assert "not a folder" in capsys.readouterr().err


def test_http_and_local_teacher_give_the_same_losses(teacher, tiny_teacher, tiny_student, data_dir, tmp_path):
    """Same seed, same student, same data: the rollouts are identical, so any difference in the
    losses would come from the teacher targets. Step 2 also checks the update that step 1 made."""
    runs = {}
    for name, address in (("http", teacher.url), ("local", f"local:{tiny_teacher}")):
        cfg = make_config(tiny_student, address, data_dir, tmp_path / name, max_steps=2)
        assert train(cfg) == EXIT_OK
        runs[name] = train_records(tmp_path / name)
    for a, b in zip(runs["http"], runs["local"]):
        assert (a["n_tokens"], a["n_selected"]) == (b["n_tokens"], b["n_selected"])
        # (bit-identical here; from step 3 on the server's batcher may pad two requests into one
        # forward, which moves the 8th digit)
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6, abs=1e-8)
        assert a["teacher_entropy"] == pytest.approx(b["teacher_entropy"], rel=1e-6)

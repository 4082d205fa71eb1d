"""`sopd teacher label --engine vllm`: the teacher's checkpoint in vLLM in this process gives the
served teacher's greedy answers, token for token, into the same output, and a job SIGKILLed
halfway and run again ends with the uninterrupted job's file.

The tests that run vLLM are marked vllm (`make test-vllm`); the teacher is the `s` preset, as
vLLM's CPU attention refuses the `xs` one's head_dim of 16.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from protocol.client import TeacherClient
from sopd import cli
from sopd.label import label, label_with_vllm
from sopd.label_journal import journal_path
from student_fixtures import REPO, write_dataset
from student_worker.data import load_records
from student_worker.rollout import teacher_messages
from teacher_server.engine import EngineConfig
from teacher_server.serve import BackgroundServer, ServeConfig

MAX_NEW = 8


def _cli(*argv: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["teacher", "label", *argv])
    return code, err.getvalue()


def test_vllm_engine_takes_a_model_folder_not_an_address(tiny_teacher, tmp_path, monkeypatch):
    monkeypatch.setattr("sys.argv", ["sopd", "teacher", "label"])  # (cli registers by argv)
    data = write_dataset(tmp_path / "data", n=2)
    out = tmp_path / "o.jsonl"
    for teacher in ("http://127.0.0.1:8000", "zenoh:tcp/127.0.0.1:7447", str(tmp_path / "missing")):
        code, err = _cli("--engine", "vllm", "--teacher", teacher, "--data", str(data), "--out", str(out))
        assert code == 2 and "names its model folder" in err and teacher in err, err
    code, err = _cli("--engine", "vllm", "--teacher", f"local:{tiny_teacher}", "--data", str(data), "--out", str(out), "--store-distributions")
    assert code == 2 and "--store-distributions asks a served teacher" in err
    assert not out.exists() and not journal_path(out).exists()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # sizes 28-56 px: the teacher's processor upscales each (to >= 65,536 pixels), so the resize matters
    return write_dataset(tmp_path_factory.mktemp("label-vllm"), n=16, seed=5)


@pytest.fixture(scope="module")
def vllm_teacher(tiny_teacher_s):
    from models.vllm_engine import VllmSettings
    from sopd.label_vllm import VllmTeacher

    teacher = VllmTeacher(tiny_teacher_s, VllmSettings(gpu_memory_utilization=0.1, max_model_len=1024, dtype="float32"))
    yield teacher
    del teacher.llm


@pytest.fixture(scope="module")
def served(tiny_teacher_s):
    with BackgroundServer(ServeConfig(EngineConfig(model=str(tiny_teacher_s), max_new_tokens=MAX_NEW), port=0)) as server:
        yield server


@pytest.mark.vllm
def test_vllm_answers_are_the_served_teachers(vllm_teacher, served, data, tmp_path):
    records = load_records(data)
    answers = vllm_teacher.answer(records, MAX_NEW)
    with TeacherClient(served.url) as client:
        expected = []
        for r in records:
            messages, images = teacher_messages(r)
            expected.append(client.generate(messages, images=images, max_new_tokens=MAX_NEW).answers[0])
    assert [a.token_ids for a in answers] == [e.token_ids for e in expected]
    assert [(a.text, a.finish_reason) for a in answers] == [(e.text, e.finish_reason) for e in expected]
    assert max(abs(a.mean_logprob - e.mean_logprob) for a, e in zip(answers, expected)) < 1e-3

    # the same output file as the server's label job, the model's name aside
    by_server, by_vllm = tmp_path / "server.jsonl", tmp_path / "vllm.jsonl"
    label(served.url, data, by_server, max_new_tokens=MAX_NEW)
    summary = label_with_vllm(vllm_teacher, data, by_vllm, max_new_tokens=MAX_NEW, chunk=5)
    assert summary.records == len(records) and not journal_path(by_vllm).exists()
    rows = [json.loads(line) for line in by_vllm.read_text().splitlines()]
    server_rows = [json.loads(line) for line in by_server.read_text().splitlines()]
    assert len(rows) == len(server_rows) == summary.labelled > 0
    for row, other in zip(rows, server_rows):
        assert row["teacher"].pop("mean_logprob") == pytest.approx(other["teacher"].pop("mean_logprob"), abs=1e-3)
        assert row["teacher"].pop("model") == vllm_teacher.name
        other["teacher"].pop("model")
        assert row == other


@pytest.mark.vllm
def test_a_killed_vllm_job_run_again_ends_with_the_uninterrupted_output(vllm_teacher, tiny_teacher_s, data, tmp_path):
    whole = tmp_path / "whole.jsonl"
    label_with_vllm(vllm_teacher, data, whole, max_new_tokens=MAX_NEW, chunk=1)
    out = tmp_path / "killed.jsonl"
    job = subprocess.Popen(
        [sys.executable, "-c", "import sys; from sopd.cli import main; sys.exit(main())", "teacher", "label", "--engine", "vllm",
         "--teacher", str(tiny_teacher_s), "--data", str(data), "--out", str(out), "--max-new-tokens", str(MAX_NEW), "--workers", "1",
         "--vllm-gpu-memory-utilization", "0.1", "--vllm-max-model-len", "1024", "--vllm-dtype", "float32"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        journal = journal_path(out)
        deadline = time.monotonic() + 300
        while not (journal.exists() and len(journal.read_text().splitlines()) >= 3):  # the header and two answers
            assert job.poll() is None, job.stderr.read()[-3000:]
            assert time.monotonic() < deadline, "no answer journaled in 300 s"
            time.sleep(0.01)
        job.send_signal(signal.SIGKILL)
    finally:
        job.kill()
        job.wait(timeout=30)
        job.stderr.close()
    kept = len(journal_path(out).read_text().splitlines()) - 1
    assert not out.exists() and 2 <= kept < 16, kept  # killed halfway: answers kept, the output not written
    summary = label_with_vllm(vllm_teacher, data, out, max_new_tokens=MAX_NEW, chunk=4)
    assert summary.records == 16
    # the same records and answers; a confidence moves in its last digits with the batch it was decoded in
    rows, expected = ([json.loads(line) for line in path.read_text().splitlines()] for path in (out, whole))
    assert len(rows) == len(expected) == summary.labelled
    for row, other in zip(rows, expected):
        assert row["teacher"].pop("mean_logprob") == pytest.approx(other["teacher"].pop("mean_logprob"), abs=1e-6)
        assert row == other

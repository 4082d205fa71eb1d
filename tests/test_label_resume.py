"""`sopd teacher label` survives being killed: its journal (sopd/label_journal.py) and, marked
slow, the real thing: a labelling job over two `sopd teacher serve` replicas loses one replica
(SIGKILL) and is then SIGKILLed itself halfway; run again with the same arguments it asks the
teacher only for the prompts it lacked, and writes what an uninterrupted run writes.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from student_fixtures import write_dataset

from sopd.label_journal import JournalError, LabelJournal, journal_path, record_key, verify_output
from teacher_server.serve import teacher_process

ANSWER = {"token_ids": [5, 6], "text": "Move Forward", "finish_reason": "stop", "mean_logprob": -0.5}


def _keys(n: int) -> list[str]:
    return [record_key({"id": f"p{i}", "messages": []}) for i in range(n)]


def test_a_journal_reopened_after_a_torn_write_keeps_every_whole_answer_and_asks_for_the_rest(tmp_path):
    out, keys = tmp_path / "labels.jsonl", _keys(5)
    with LabelJournal(out, keys, {"model": "m"}) as j:
        for i in (3, 0):
            j.add(i, ANSWER)
        with pytest.raises(JournalError, match="already has an answer"):
            j.add(3, ANSWER)
    with journal_path(out).open("a") as fh:
        fh.write('{"index": 1, "key": "')  # killed mid-line
    with LabelJournal(out, keys, {"model": "m"}) as j:
        assert (j.resumed, j.missing()) == (2, [1, 2, 4])
        with pytest.raises(JournalError, match="3 of 5 prompts have no answer"):
            j.verify()
        for i in j.missing():
            j.add(i, ANSWER)
        j.verify()
        assert [e["index"] for e in j.entries()] == [0, 1, 2, 3, 4]
    lines = journal_path(out).read_text().splitlines()
    assert len(lines) == 6 and all(json.loads(line) for line in lines)  # the torn line was cut, not kept


def test_a_journal_of_another_job_is_refused_and_one_with_no_answer_is_replaced(tmp_path):
    out, keys = tmp_path / "labels.jsonl", _keys(3)
    with LabelJournal(out, keys, {"model": "m", "max_new_tokens": 8}) as j:
        j.add(0, ANSWER)
    with pytest.raises(JournalError, match="max_new_tokens: 8 then, 16 now"):
        LabelJournal(out, keys, {"model": "m", "max_new_tokens": 16})
    with pytest.raises(JournalError, match="other prompts"):
        LabelJournal(out, _keys(4), {"model": "m", "max_new_tokens": 8})
    journal_path(out).unlink()
    LabelJournal(out, keys, {"model": "m", "max_new_tokens": 8}).close()  # a header alone
    with LabelJournal(out, keys, {"model": "m", "max_new_tokens": 16}) as j:
        assert j.missing() == [0, 1, 2]


def test_the_output_is_checked_against_the_prompt_list(tmp_path):
    out = tmp_path / "labels.jsonl"
    out.write_text("".join(json.dumps({"id": i}) + "\n" for i in ("a", "b", "b")))
    verify_output(out, ["a", "b", "b"], 3)
    with pytest.raises(JournalError, match="holds 3 records, 2 expected"):
        verify_output(out, ["a", "b"], 2)
    with pytest.raises(JournalError, match="record 2 has id 'b', 'c' expected"):
        verify_output(out, ["a", "b", "c"], 3)


def _generated(url: str) -> int:
    text = httpx.get(url + "/metrics", timeout=10).text
    m = re.search(r'^sopd_generate_requests_total\{code="ok"\} (\S+)$', text, re.M)
    return int(float(m.group(1))) if m else 0


def _entries(path: Path) -> int:
    """Whole answer lines in a journal (the header not counted)."""
    if not path.exists():
        return 0
    raw = path.read_bytes()
    return max(0, raw[: raw.rfind(b"\n") + 1].count(b"\n") - 1)


@pytest.mark.slow
def test_a_label_job_killed_halfway_continues_where_it_stopped_and_survives_a_lost_replica(tiny_teacher, tmp_path):
    n = 40
    folder = tmp_path / "data"
    write_dataset(folder, n=n, seed=3, name="prompts.jsonl")
    data = folder / "prompts.jsonl"
    data.write_text("".join(json.dumps({"id": f"p{i}", **json.loads(line)}) + "\n" for i, line in enumerate(data.read_text().splitlines())))
    out = tmp_path / "labels.jsonl"
    procs: list[subprocess.Popen] = []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with teacher_process(tiny_teacher, env=env) as a, teacher_process(tiny_teacher, env=env, on_spawn=procs.append) as b:
        def label_cmd(teacher: str, to: Path) -> list[str]:
            return [sys.executable, "-m", "sopd.cli", "teacher", "label", "--teacher", teacher, "--data", str(data), "--out", str(to),
                    "--max-new-tokens", "24", "--workers", "2", "--timeout", "60"]

        cmd = label_cmd(f"{a},{b}", out)
        job = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        journal = journal_path(out)
        deadline, replica_killed = time.monotonic() + 240, False
        while _entries(journal) < n // 2:
            assert job.poll() is None, job.stdout.read()  # it must still be running halfway
            assert time.monotonic() < deadline, "the job did not reach half its prompts in 240 s"
            if not replica_killed and _entries(journal) >= n // 4:
                procs[0].send_signal(signal.SIGKILL)  # one replica gone mid-run: its requests go to the other
                replica_killed = True
            time.sleep(0.01)
        job.send_signal(signal.SIGKILL)
        assert job.wait(timeout=30) == -signal.SIGKILL
        assert replica_killed and procs[0].wait(timeout=30) == -signal.SIGKILL
        kept = _entries(journal)
        assert n // 2 <= kept < n and not out.exists(), kept  # killed halfway: answers kept, no output yet

        before = _generated(a)
        rerun = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)  # the same arguments, replica b still dead
        assert rerun.returncode == 0, rerun.stdout + rerun.stderr
        assert _generated(a) - before == n - kept  # only the prompts without an answer were asked: none twice
        assert not journal.exists()
        m = re.search(r"labelled (\d+) of (\d+) records .* (\d+) empty\)", rerun.stdout)
        assert m and int(m.group(2)) == n and int(m.group(1)) + int(m.group(3)) == n, rerun.stdout

        fresh = tmp_path / "fresh.jsonl"  # the same job, never interrupted, on the live replica
        once = subprocess.run(label_cmd(a, fresh), env=env, capture_output=True, text=True, timeout=240)
        assert once.returncode == 0, once.stdout + once.stderr
    resumed = [json.loads(line) for line in out.read_text().splitlines()]
    uninterrupted = [json.loads(line) for line in fresh.read_text().splitlines()]
    assert [r["id"] for r in resumed] == [r["id"] for r in uninterrupted]  # every prompt once, in the data's order
    assert len({r["id"] for r in resumed}) == len(resumed) == int(m.group(1))
    assert [r["messages"][-1] for r in resumed] == [r["messages"][-1] for r in uninterrupted]

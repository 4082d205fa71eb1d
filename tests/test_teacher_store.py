"""The teacher store (student_worker/teacher_store.py, sopd/score_store.py, `--teacher-store`).

- what is read back is what was written, bit for bit, and keys name what an entry depends on;
- a truncated or corrupted shard, or a shard of another store, is refused naming the file, and a
  writer reopened over it writes it again;
- a fill stopped halfway (the teacher lost) and run again gives the same store, file for file,
  as one uninterrupted fill;
- the trainer: losses and weights from stored replies equal the live teacher's on the same
  batches (bit-equal), metrics count stored and live scorings, a store-only run needs no teacher,
  and a store of another teacher, tokenizer, temperature or k is refused naming the difference.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from protocol.schema import ScoreReply
from sopd.score_store import fill_store, remote_tokenizer, student_tokenizer
from student_fixtures import data_dir, eval_records, make_config, train_records  # noqa: F401 (fixture)
from student_worker import checkpoint
from student_worker.config import ConfigError
from student_worker.data import load_records
from student_worker.teacher import AttachError, attach_store
from student_worker.teacher_store import MANIFEST, StoreError, StoreHeader, StoreWriter, TeacherStore, entry_key, prompt_digest
from student_worker.train import train
from teacher_server.local import LocalTeacher

K, T = 4, 2.0


def header(**kw) -> StoreHeader:
    fields = dict(model="t", revision=None, model_type="qwen3_vl", dtype="float32", vocab_size=64, is_vision=True,
                  tokenizer="ab" * 32, temperature=T, top_k=K)
    return StoreHeader(**{**fields, **kw})


def fake_reply(rng, length: int) -> ScoreReply:
    ids = np.stack([rng.permutation(64)[:K] for _ in range(length)]).astype(np.int32)
    return ScoreReply(request_id="r", model="t", temperature=T, top_k=K, lengths=[length], topk_ids=ids,
                      topk_logprobs=rng.normal(-2, 1, (length, K)).astype(np.float16),
                      tail_logprob=rng.normal(-1, 0.5, length).astype(np.float32),
                      entropy=rng.random(length).astype(np.float32), sampled_logprob=rng.normal(-3, 1, length).astype(np.float32))


def write_fake(root, n: int, shard_entries: int = 3, seed: int = 0, close: bool = True):
    rng = np.random.default_rng(seed)
    h = header()
    writer = StoreWriter(root, h, shard_entries=shard_entries)
    items = []
    for i in range(n):
        messages = [{"role": "user", "content": f"prompt {i}"}]
        answer = [int(t) for t in rng.integers(0, 64, 3 + i % 4)]
        reply = fake_reply(rng, len(answer))
        writer.add(entry_key(prompt_digest(h, messages), answer), answer, reply)
        items.append((messages, answer, reply))
    if close:
        writer.close()
    return items


def files(root) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


def test_entries_read_back_bit_for_bit_and_keys_name_their_inputs(tmp_path):
    items = write_fake(tmp_path / "s", 7)
    store = TeacherStore(tmp_path / "s")
    assert len(store) == 7 and len(store.shards) == 3  # 3 + 3 + 1
    for messages, answer, reply in items:
        got = store.reply(messages, [answer])
        for name in ("topk_ids", "topk_logprobs", "tail_logprob", "entropy", "sampled_logprob"):
            a, b = getattr(got, name), getattr(reply, name)
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    small = TeacherStore(tmp_path / "s", cache_bytes=1)  # one shard in memory: the others read (and checked) again
    for messages, answer, reply in items[::-1] + items:
        assert small.reply(messages, [answer]).topk_logprobs.tobytes() == reply.topk_logprobs.tobytes()
    assert len(small._cache) == 1
    messages, answer, _ = items[0]
    assert store.reply(messages, [answer + [1]]) is None  # another answer
    assert store.reply([{"role": "user", "content": "prompt 0 "}], [answer]) is None  # another prompt
    # two answers of one prompt: both must be held, and come back concatenated in order
    m1, a1, _ = items[1]
    assert store.reply(m1, [a1, a1]).lengths == [len(a1), len(a1)]
    assert store.reply(m1, [a1, answer]) is None
    # every field of the header enters the key
    k = entry_key(prompt_digest(header(), messages), answer)
    for change in (dict(model="u"), dict(tokenizer="cd" * 32), dict(temperature=1.0), dict(top_k=8), dict(revision="main")):
        assert entry_key(prompt_digest(header(**change), messages), answer) != k, change


def test_a_truncated_or_corrupted_shard_is_refused_and_a_writer_rewrites_it(tmp_path):
    root = tmp_path / "s"
    write_fake(root, 7)
    whole = files(root)
    shard = root / "shard-00001.safetensors"
    shard.write_bytes(whole[shard.name][:-10])
    with pytest.raises(StoreError, match="shard-00001.safetensors.*truncated"):
        TeacherStore(root)
    data = bytearray(whole[shard.name])
    data[-5] ^= 0xFF  # one byte of a log-prob
    shard.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="shard-00001.safetensors.*corrupted"):
        TeacherStore(root)
    # a shard of another store, with its manifest record: refused for its header
    other = tmp_path / "other"
    w = StoreWriter(other, header(temperature=1.0), shard_entries=3)
    rng = np.random.default_rng(1)
    for i in range(3):
        r = fake_reply(rng, 3)
        w.add(bytes([i]) * 32, [1, 2, 3], r.model_copy(update={"temperature": 1.0}))
    manifest = json.loads((root / MANIFEST).read_text())
    foreign = json.loads((other / MANIFEST).read_text())["shards"][0]
    shard.write_bytes((other / foreign["file"]).read_bytes())
    manifest["shards"][1] = {**foreign, "file": shard.name}
    (root / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(StoreError, match="another header"):
        TeacherStore(root)
    # the writer, reopened, drops the bad shard and those after it; the same input rewrites them
    (root / MANIFEST).write_text(whole[MANIFEST].decode())
    shard.write_bytes(whole[shard.name][:-10])
    writer = StoreWriter(root, header(), shard_entries=3)
    assert writer.dropped == ["shard-00001.safetensors", "shard-00002.safetensors"] and "truncated" in writer.damage
    write_fake(root, 7)
    assert files(root) == whole


def test_a_writer_refuses_a_store_of_another_setting(tmp_path):
    write_fake(tmp_path / "s", 2)
    with pytest.raises(StoreError, match=r"top_k: the store's 4, this job's 8"):
        StoreWriter(tmp_path / "s", header(top_k=8))


def test_a_fill_stopped_halfway_and_rerun_gives_the_same_store(tiny_teacher, data_dir, tmp_path):  # noqa: F811
    records = load_records(data_dir / "train.jsonl")

    class LostTeacher:
        """The teacher, gone after `n` replies (as a SIGKILL of the job, or of the teacher, would end it)."""

        def __init__(self, client, n):
            self.client, self.left = client, n

        def score(self, *a, **kw):
            if self.left == 0:
                raise ConnectionError("teacher lost")
            self.left -= 1
            return self.client.score(*a, **kw)

        def __getattr__(self, name):
            return getattr(self.client, name)

    with LocalTeacher(tiny_teacher, threads=1) as local:
        tokenize = remote_tokenizer(local)
        once = fill_store(local, records, tmp_path / "once", temperature=T, top_k=K, tokenize=tokenize, workers=1, shard_entries=3)
        assert (once.scored, once.positions) == (8, sum(len(tokenize(r.reference)) for r in records))
        with pytest.raises(ConnectionError):
            fill_store(LostTeacher(local, 5), records, tmp_path / "twice", temperature=T, top_k=K, tokenize=tokenize,
                       workers=1, shard_entries=3)
        assert [s["entries"] for s in json.loads((tmp_path / "twice" / MANIFEST).read_text())["shards"]] == [3]
        again = fill_store(local, records, tmp_path / "twice", temperature=T, top_k=K, tokenize=tokenize, workers=1, shard_entries=3)
        assert (again.already, again.scored) == (3, 5)
        assert files(tmp_path / "once") == files(tmp_path / "twice")
        # run once more: nothing to score, nothing changes
        assert fill_store(local, records, tmp_path / "twice", temperature=T, top_k=K, tokenize=tokenize, workers=1,
                          shard_entries=3).scored == 0
        assert files(tmp_path / "once") == files(tmp_path / "twice")


# ---------------------------------------------------------------------------------------------
# The trainer
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def store(tiny_teacher, tiny_student, data_dir, tmp_path_factory):  # noqa: F811
    """The train split's references, scored by the tiny teacher; the student's tokenizer makes the ids."""
    root = tmp_path_factory.mktemp("store") / "train.store"
    records = load_records(data_dir / "train.jsonl") + load_records(data_dir / "heldout.jsonl")
    with LocalTeacher(tiny_teacher, threads=1) as local:
        fill_store(local, records, root, temperature=T, top_k=K, tokenize=student_tokenizer(tiny_student), workers=1)
    return root


def weights(out):
    return load_file(str(checkpoint.resolve(out) / "model" / "model.safetensors"))


def test_stored_replies_train_exactly_as_the_live_teacher(tiny_teacher, tiny_student, data_dir, store, tmp_path):  # noqa: F811
    """kd on the references: live (the teacher in this process, one request at a time, as the store
    was filled), and from the store without any teacher: the same losses and weights, bit for bit."""
    common = dict(method="kd", full_logprobs=False, top_k=K, teacher_workers=1, max_steps=3, eval_data=str(data_dir / "heldout.jsonl"))
    live = make_config(tiny_student, f"local:{tiny_teacher}", data_dir, tmp_path / "live", **common)
    stored = make_config(tiny_student, None, data_dir, tmp_path / "stored", teacher_store=str(store), **common)
    assert train(live) == 0 and train(stored) == 0
    a, b = train_records(tmp_path / "live"), train_records(tmp_path / "stored")
    assert [r["loss"] for r in a] == [r["loss"] for r in b] and all(r["loss"] > 0 for r in a)
    assert [(r["teacher_live"], r["teacher_stored"]) for r in a] == [(2, 0)] * 3
    assert [(r["teacher_live"], r["teacher_stored"]) for r in b] == [(0, 2)] * 3
    wa, wb = weights(tmp_path / "live"), weights(tmp_path / "stored")
    assert all(torch.equal(wa[n], wb[n]) for n in wa)
    evals = [[r["eval_loss"] for r in eval_records(tmp_path / run)] for run in ("live", "stored")]
    assert evals[0] == evals[1] and len(evals[0]) == 2  # the held-out references come from the store too


def test_sopd_asks_the_live_teacher_only_about_its_own_samples(tiny_teacher, tiny_student, data_dir, store, tmp_path):  # noqa: F811
    common = dict(method="sopd", full_logprobs=False, top_k=K, teacher_workers=1, max_steps=6, on_policy_fraction=0.5,
                  on_policy_draw="batch", sft_weight=0.0)
    runs = {}
    for name, extra in (("live", {}), ("stored", dict(teacher_store=str(store)))):
        assert train(make_config(tiny_student, f"local:{tiny_teacher}", data_dir, tmp_path / name, **common, **extra)) == 0
        runs[name] = train_records(tmp_path / name)
    assert [r["loss"] for r in runs["live"]] == [r["loss"] for r in runs["stored"]]
    rows = runs["stored"]
    assert {r["sampled_frac"] for r in rows} == {0.0, 1.0}  # some steps sampled, some trained on references
    for r in rows:  # 2 prompts a step: sampled ones asked live, references read from the store
        assert (r["teacher_live"], r["teacher_stored"]) == ((2, 0) if r["sampled_frac"] == 1.0 else (0, 2)), r


def test_a_mismatched_or_damaged_store_is_refused_naming_why(tiny_teacher, tiny_teacher_s, tiny_student, data_dir, store, tmp_path):  # noqa: F811
    base = dict(method="kd", full_logprobs=False, top_k=K, max_steps=1, teacher_store=str(store))
    for change, why in ((dict(temperature=1.0), "temperature: the store's 2.0, this run's 1.0"),
                        (dict(top_k=8), "top_k: the store's 4, this run's 8")):
        with pytest.raises(AttachError, match=why):
            train(make_config(tiny_student, None, data_dir, tmp_path / f"r{len(why)}", **{**base, **change}))
    with pytest.raises(AttachError, match="teacher model: the store's"):  # another teacher, live
        train(make_config(tiny_student, f"local:{tiny_teacher_s}", data_dir, tmp_path / "other", **base))

    class OtherTokenizer:  # the student's, with one token renamed
        def __init__(self, tokenizer):
            self.t = tokenizer
            self.eos_token, self.pad_token = tokenizer.eos_token, tokenizer.pad_token

        def get_vocab(self):
            vocab = dict(self.t.get_vocab())
            token = next(iter(vocab))
            vocab["~" + token] = vocab.pop(token)
            return vocab

        def convert_tokens_to_ids(self, token):
            return self.t.convert_tokens_to_ids(token)

    from models.loading import load_processor
    from student_worker.rollout import tokenizer_of

    cfg = make_config(tiny_student, None, data_dir, tmp_path / "tok", **base)
    tokenizer = tokenizer_of(load_processor(str(tiny_student)))
    assert attach_store(cfg, None, tokenizer, student_rows=10**6, needs_images=True)[1].suppress[:1] != ()
    with pytest.raises(AttachError, match="another tokenizer"):
        attach_store(cfg, None, OtherTokenizer(tokenizer), student_rows=10**6, needs_images=True)
    # the live teacher's info, another model or tokenizer: each named
    info = LocalTeacher(tiny_teacher, threads=1)
    try:
        live = info.info()
    finally:
        info.close()
    got = TeacherStore(store).header
    assert got.teacher_mismatch(live) == []
    named = got.teacher_mismatch(live.model_copy(update={"tokenizer": live.tokenizer.model_copy(update={"sha256": "0" * 64}),
                                                         "dtype": "bfloat16"}))
    assert [p.split(":")[0] for p in named] == ["teacher dtype", "tokenizer"]

    # a damaged shard: the run stops at set-up, naming it
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    for p in store.iterdir():
        (damaged / p.name).write_bytes(p.read_bytes())
    shard = next(damaged.glob("shard-*"))
    shard.write_bytes(shard.read_bytes()[:-1])
    with pytest.raises(AttachError, match=f"{shard.name}.*truncated"):
        train(make_config(tiny_student, None, data_dir, tmp_path / "damaged-run", **{**base, "teacher_store": str(damaged)}))


def test_a_store_only_run_refuses_what_needs_a_live_teacher(tiny_student, data_dir, store, tmp_path, tiny_teacher):  # noqa: F811
    with pytest.raises(ConfigError, match="own samples need a live teacher"):
        make_config(tiny_student, None, data_dir, tmp_path / "a", method="sopd", full_logprobs=False, top_k=K,
                    teacher_store=str(store))
    with pytest.raises(ConfigError, match="top-k replies"):
        make_config(tiny_student, f"local:{tiny_teacher}", data_dir, tmp_path / "b", method="kd", teacher_store=str(store))
    # references the store lacks, and no teacher: stopped before the first step, naming one
    extra = data_dir / "more.jsonl"
    lines = (data_dir / "train.jsonl").read_text().splitlines()
    extra.write_text("\n".join(lines + [lines[0].replace("Move left.", "Move right.")]) + "\n")
    cfg = make_config(tiny_student, None, data_dir, tmp_path / "c", method="kd", full_logprobs=False, top_k=K, teacher_store=str(store))
    from student_worker.data import DataError

    with pytest.raises(DataError, match="1 reference answers have no reply in the teacher store"):
        train(dataclasses.replace(cfg, data=str(extra)))


# ---------------------------------------------------------------------------------------------
# sopd teacher label --store-distributions
# ---------------------------------------------------------------------------------------------


def test_label_stores_its_answers_distributions_and_a_run_on_them_asks_no_teacher(tiny_teacher, tiny_student, data_dir, tmp_path, monkeypatch):  # noqa: F811
    from protocol.client import TeacherClient
    from sopd import cli
    from student_fixtures import start_teacher
    from student_worker.rollout import reference_answer, teacher_messages
    from student_worker.teacher_store import default_path

    out = tmp_path / "labels" / "teacher.jsonl"
    monkeypatch.setattr("sys.argv", ["sopd"])
    with start_teacher(tiny_teacher) as server:
        assert cli.main(["teacher", "label", "--teacher", server.url, "--data", str(data_dir / "train.jsonl"), "--out", str(out),
                         "--max-new-tokens", "8", "--workers", "1", "--store-distributions", "--top-k", str(K)]) == 0
        labelled = load_records(out)
        store = TeacherStore(default_path(out))
        assert 0 < len(store) <= len(labelled) and store.header.top_k == K and store.header.temperature == T
        from models.loading import load_processor
        from student_worker.rollout import tokenizer_of

        tokenizer = tokenizer_of(load_processor(str(tiny_student)))
        with TeacherClient(server.url) as client:
            for record in labelled[:3]:  # what the trainer would be told, asked now: the same numbers
                messages, images = teacher_messages(record)
                answer = reference_answer(record, tokenizer, tokenizer.eos_token_id)
                live = client.score(messages, [answer], images=images, temperature=T, top_k=K)
                got = store.reply(messages, [answer])
                assert got is not None and got.topk_ids.tobytes() == live.topk_ids.tobytes()
                assert np.array_equal(got.entropy, live.entropy) and np.array_equal(got.topk_logprobs, live.topk_logprobs)
    cfg = make_config(tiny_student, None, data_dir, tmp_path / "kd", method="kd", full_logprobs=False, top_k=K,
                      teacher_store=str(default_path(out)), max_steps=2)
    assert train(dataclasses.replace(cfg, data=str(out))) == 0  # the teacher is gone: every reply is stored
    assert [(r["teacher_live"], r["teacher_stored"]) for r in train_records(tmp_path / "kd")] == [(0, 2), (0, 2)]


@pytest.mark.slow
def test_a_label_job_killed_while_storing_and_rerun_gives_the_same_store(tiny_teacher, tmp_path):
    """SIGKILL once two shards are whole; the rerun (the same arguments) ends with the store an
    uninterrupted job writes, file for file (one request at a time: the teacher's numbers do not
    depend on batch-mates)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from student_fixtures import write_dataset
    from teacher_server.serve import teacher_process

    data = write_dataset(tmp_path / "data", n=24, seed=5, name="prompts.jsonl")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with teacher_process(tiny_teacher, env=env) as url:
        def cmd(out):
            return [sys.executable, "-m", "sopd.cli", "teacher", "label", "--teacher", url, "--data", str(data), "--out", str(out),
                    "--max-new-tokens", "12", "--workers", "1", "--store-distributions", "--top-k", str(K), "--shard-entries", "3"]

        killed = tmp_path / "killed" / "teacher.jsonl"
        job = subprocess.Popen(cmd(killed), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        manifest, deadline = killed.parent / "teacher.store" / MANIFEST, time.monotonic() + 240
        while True:
            assert job.poll() is None, job.stdout.read()
            assert time.monotonic() < deadline, "the job did not write two shards in 240 s"
            try:
                if len(json.loads(manifest.read_text())["shards"]) >= 2:
                    break
            except (FileNotFoundError, json.JSONDecodeError):
                pass
            time.sleep(0.01)
        job.send_signal(signal.SIGKILL)
        assert job.wait(timeout=30) == -signal.SIGKILL
        assert len(json.loads(manifest.read_text())["shards"]) < 8  # halfway: 24 answers make 8 shards
        rerun = subprocess.run(cmd(killed), env=env, capture_output=True, text=True, timeout=300)
        assert rerun.returncode == 0 and "held already" in rerun.stdout, rerun.stdout + rerun.stderr
        fresh = tmp_path / "fresh" / "teacher.jsonl"
        once = subprocess.run(cmd(fresh), env=env, capture_output=True, text=True, timeout=300)
        assert once.returncode == 0, once.stdout + once.stderr
    assert files(killed.parent / "teacher.store") == files(fresh.parent / "teacher.store")
    assert len(TeacherStore(fresh.parent / "teacher.store")) > 12

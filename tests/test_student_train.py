"""The student trainer end to end against a real teacher over HTTP on loopback, plus its pieces:
rollouts, the student's answer logits, the attach check, the CLI.

The end-to-end runs use the xs presets (~0.3M parameters), answers of at most 10 tokens and
batches of 2 prompts x 2 answers, so a step takes ~0.2 s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import threading
import time

import pytest
import torch
from student_fixtures import (  # noqa: F401 (fixtures)
    data_dir,
    eval_records,
    make_config,
    run_trainer,
    start_teacher,
    teacher,
    train_records,
)

from protocol.fingerprint import fingerprint, tokenizer_vocab
from protocol.schema import Limits, TeacherInfo, VocabReply
from models.loading import load_model, load_processor
from student_worker import checkpoint
from student_worker.data import ShardedBatches, load_records
from student_worker.rollout import (
    SamplingConfig,
    answer_logits,
    build_answer_batch,
    cut_at_eos,
    generate,
    render_prompt,
    rollout_seed,
    teacher_messages,
)
from student_worker.teacher import AttachError, attach_check
from student_worker.train import (
    EXIT_CODES,
    EXIT_SIGNAL,
    EXIT_TEACHER,
    EXIT_USAGE,
    add_cli,
    config_from_args,
    run_cli,
    train,
)

# ---------------------------------------------------------------------------------------------
# Rollouts and the student's logits
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def student(tiny_student):
    return load_model(tiny_student).train(), load_processor(tiny_student)


def test_cut_at_eos_keeps_the_eos():
    assert cut_at_eos([5, 6, 2, 9, 2], eos_ids=(2, 3)) == [5, 6, 2]
    assert cut_at_eos([5, 3, 2], eos_ids=(2, 3)) == [5, 3]
    assert cut_at_eos([5, 6], eos_ids=(2,)) == [5, 6]  # hit max_new_tokens: no EOS


def test_sampling_is_seeded_per_prompt_and_leaves_global_rng_alone(student, data_dir):
    model, processor = student
    prompts = [render_prompt(r, processor) for r in load_records(data_dir / "train.jsonl")[:2]]
    eos = (processor.tokenizer.eos_token_id,)
    sampling = SamplingConfig(n=3, temperature=3.0, max_new_tokens=6, eos_ids=eos, pad_id=eos[0])
    seeds = [rollout_seed(0, 0, p.index) for p in prompts]
    torch.manual_seed(123)
    expected_next = torch.rand(2)
    torch.manual_seed(123)
    first = generate(model, prompts, sampling, seeds)
    assert torch.equal(torch.rand(2), expected_next)  # the global stream did not move
    assert generate(model, prompts, sampling, seeds) == first
    assert generate(model, prompts[1:], sampling, seeds[1:]) == first[1:]  # batch-mates change nothing
    assert len(first) == 2 and all(len(a) == 3 and all(1 <= len(x) <= 6 for x in a) for a in first)
    assert len({tuple(x) for a in first for x in a}) > 1  # each sample has its own stream
    assert model.training  # restored after sampling in eval mode
    suppressed = SamplingConfig(**{**sampling.__dict__, "suppress_ids": tuple(range(0, 1100))})
    for answers in generate(model, prompts, suppressed, seeds):
        assert all(t >= 1100 for ans in answers for t in ans)


def test_answer_logits_match_one_row_at_a_time(student, data_dir):
    """Padding several prompts (different image sizes and lengths) into one batch gives the same
    logits at every answer position as each row alone: position i from sequence prompt_len + i - 1."""
    model, processor = student
    records = load_records(data_dir / "train.jsonl")[:2]
    prompts = [render_prompt(r, processor) for r in records]
    assert prompts[0].length != prompts[1].length
    answers = [[[5, 6, 7], [8]], [[9, 10, 11, 12, 13]]]
    batch = build_answer_batch(prompts, answers, pad_id=0, device="cpu")
    with torch.no_grad():
        logits = answer_logits(model, batch)
        assert logits.shape == (9, model.config.text_config.vocab_size)
        assert batch.targets.tolist() == [5, 6, 7, 8, 9, 10, 11, 12, 13]
        rows = []
        for prompt, prompt_answers in zip(prompts, answers):
            for ans in prompt_answers:
                one = build_answer_batch([prompt], [[ans]], pad_id=0, device="cpu")
                full = model(**one.inputs).logits[0]
                rows.append(full[prompt.length - 1 : prompt.length - 1 + len(ans)])
    torch.testing.assert_close(logits, torch.cat(rows), atol=1e-4, rtol=1e-4)


def test_teacher_messages_refer_to_images_by_hash(data_dir):
    record = load_records(data_dir / "train.jsonl")[0]
    messages, images = teacher_messages(record)
    (digest,) = messages[0].image_hashes()
    assert images[digest] == record.images[0].read_bytes()
    assert messages[-1].role == "user"  # the reference answer is not sent


# ---------------------------------------------------------------------------------------------
# Attach check
# ---------------------------------------------------------------------------------------------


def _info(vocab: dict, special: dict, vocab_size: int, is_vision: bool = True) -> TeacherInfo:
    return TeacherInfo(
        model="t", model_type="qwen3_vl", dtype="float32", device="cpu", vocab_size=vocab_size, is_vision=is_vision,
        tokenizer=fingerprint(vocab, special),
        limits=Limits(max_top_k=256, max_answers=64, max_images=16, max_image_pixels=1 << 24, max_body_bytes=0, max_seq_len=4096, max_batch_tokens=16384),
    )


def test_attach_check(student):
    tokenizer = student[1].tokenizer
    vocab, special = tokenizer_vocab(tokenizer)
    rows = 1216
    kw = dict(student_rows=rows, full_logprobs=False, needs_images=True)
    fetched = []

    def getter(v, s):
        return lambda: fetched.append(1) or VocabReply(vocab=v, special_tokens=s)

    # identical: no vocabulary fetch, nothing suppressed, nothing to warn about
    same = attach_check(_info(vocab, special, rows), getter(vocab, special), tokenizer, **kw)
    assert same.suppress == () and same.warning is None
    assert not fetched

    # a mismatch says what differs
    by_id = {i: t for t, i in vocab.items()}
    a, b = by_id[300], by_id[301]
    swapped = {**vocab, a: vocab[b], b: vocab[a]}
    with pytest.raises(AttachError, match="mismatch") as err:
        attach_check(_info(swapped, special, rows), getter(swapped, special), tokenizer, **kw)
    assert "2 tokens with different ids" in str(err.value) and repr(a) in str(err.value)
    renamed = {**special, "eos_token": 7}
    with pytest.raises(AttachError, match="special token eos_token"):
        attach_check(_info(vocab, renamed, rows), getter(vocab, renamed), tokenizer, **kw)

    # a superset is accepted by default with one warning line, and every id the student's
    # tokenizer lacks is suppressed; --strict-tokenizer refuses it
    bigger = {**vocab, "<|teacher_only|>": len(vocab)}
    attached = attach_check(_info(bigger, special, rows), getter(bigger, special), tokenizer, **kw)
    assert attached.suppress == tuple(range(len(vocab), rows))  # the teacher-only id and the padded rows
    assert attached.warning == (f"warning: the teacher's tokenizer has 1 id the student's lacks ({len(vocab)} <|teacher_only|>); "
                                "the student never samples them (--strict-tokenizer refuses such a teacher)")
    with pytest.raises(AttachError, match="superset") as err:
        attach_check(_info(bigger, special, rows), getter(bigger, special), tokenizer, strict=True, **kw)
    assert "--strict-tokenizer refuses" in str(err.value)

    with pytest.raises(AttachError, match="text-only"):
        attach_check(_info(vocab, special, rows, is_vision=False), getter(vocab, special), tokenizer, **kw)
    with pytest.raises(AttachError, match="larger than the student"):
        attach_check(_info(vocab, special, rows + 64), getter(vocab, special), tokenizer, **kw)
    # a smaller teacher vocabulary: the ids it would reject are never sampled
    assert attach_check(_info(vocab, special, rows - 16), getter(vocab, special), tokenizer,
                        **kw).suppress == tuple(range(rows - 16, rows))


def test_attach_mismatch_stops_the_cli(tiny_student, teacher, data_dir, tmp_path, monkeypatch, capsys):
    """Over HTTP: a teacher whose tokenizer differs stops the run before any step, saying why."""
    from protocol import client as client_module

    real_info = client_module.TeacherClient.info

    def other_fingerprint(self):
        info = real_info(self)
        return info.model_copy(update={"tokenizer": info.tokenizer.model_copy(update={"sha256": "0" * 64})})

    def other_vocab(self):
        vocab, special = tokenizer_vocab(load_processor(tiny_student).tokenizer)
        return VocabReply(vocab={**{k: v for k, v in vocab.items() if k != "Ġrobot"}, "Ġrobot": 5000}, special_tokens=special)

    monkeypatch.setattr(client_module.TeacherClient, "info", other_fingerprint)
    monkeypatch.setattr(client_module.TeacherClient, "vocab", other_vocab)
    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    args = parser.parse_args(["train", "--teacher", teacher.url, "--model", str(tiny_student), "--data",
                              str(data_dir / "train.jsonl"), "--out", str(tmp_path / "o"), "--max-steps", "1", "--no-progress"])
    assert args.func is run_cli
    assert args.func(args) == 2
    out = capsys.readouterr().err
    assert "cannot score this student's answers" in out and "'Ġrobot': student" in out
    assert not (tmp_path / "o" / "metrics.jsonl").exists()


@pytest.mark.parametrize("strict", [False, True], ids=["default", "strict"])
def test_superset_teacher_is_accepted_by_default_and_refused_when_strict(tiny_student, teacher, data_dir, tmp_path,
                                                                         monkeypatch, capsys, strict):
    """Over HTTP: a teacher whose tokenizer adds a token trains with one warning line, or with
    --strict-tokenizer stops before any step, saying why."""
    from protocol import client as client_module

    vocab, special = tokenizer_vocab(load_processor(tiny_student).tokenizer)
    bigger = {**vocab, "<|teacher_only|>": len(vocab)}
    real_info = client_module.TeacherClient.info

    def superset_info(self):
        info = real_info(self)
        return info.model_copy(update={"tokenizer": fingerprint(bigger, special)})

    monkeypatch.setattr(client_module.TeacherClient, "info", superset_info)
    monkeypatch.setattr(client_module.TeacherClient, "vocab", lambda self: VocabReply(vocab=bigger, special_tokens=special))
    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    argv = ["train", "--teacher", teacher.url, "--model", str(tiny_student), "--data", str(data_dir / "train.jsonl"),
            "--out", str(tmp_path / "o"), "--max-steps", "1", "--no-progress", "--batch-size", "2",
            "--max-new-tokens", "6", "--sample-temperature", "1.0"]
    args = parser.parse_args(argv + (["--strict-tokenizer"] if strict else []))
    code = args.func(args)
    captured = capsys.readouterr()
    if strict:
        assert code == 2 and "--strict-tokenizer refuses" in captured.err
        assert not (tmp_path / "o" / "metrics.jsonl").exists()
    else:
        assert code == 0 and [r["step"] for r in train_records(tmp_path / "o")] == [1]
        warnings = [line for line in captured.out.splitlines() if line.startswith("warning: the teacher's tokenizer")]
        assert warnings == [f"warning: the teacher's tokenizer has 1 id the student's lacks ({len(vocab)} <|teacher_only|>); "
                            "the student never samples them (--strict-tokenizer refuses such a teacher)"]


# ---------------------------------------------------------------------------------------------
# End to end over HTTP
# ---------------------------------------------------------------------------------------------


def test_sopd_reduces_the_heldout_divergence(tiny_student, teacher, data_dir, tmp_path):
    out = tmp_path / "run"
    # The paper's loss (tau 1.5, no anchors): on random tiny models the SFT anchor pulls towards
    # random reference text, which is not what this test measures.
    cfg = make_config(tiny_student, teacher.url, data_dir, out, max_steps=30, eval_data=str(data_dir / "heldout.jsonl"),
                      eval_every=10, top_k=16, full_logprobs=False, save_every=15, tau="1.5", unselected_weight=0.0,
                      sft_weight=0.0)
    assert train(cfg) == 0
    steps = train_records(out)
    assert [r["step"] for r in steps] == list(range(1, 31))
    for r in steps:
        assert 0 < r["selected_frac"] <= 1 and r["teacher_entropy"] > 0 and r["teacher_ms"] > 0 and r["tokens_per_s"] > 0
        assert math.isfinite(r["loss"]) and r["lr"] > 0
        assert 0 < r["cpu_ms"] < r["step_ms"] * (os.cpu_count() or 1) + 50  # the process's CPU over the step, every thread's
    evals = eval_records(out)
    assert [r["step"] for r in evals] == [0, 10, 20, 30]
    first, last = evals[0]["eval_loss"], evals[-1]["eval_loss"]
    assert last < 0.7 * first, evals
    assert (out / "curves.png").stat().st_size > 10_000
    assert [p.name for p in checkpoint.list_checkpoints(out)] == ["step_000015", "step_000030"]


def test_each_heldout_record_is_rendered_once_a_run(tiny_student, teacher, data_dir, tmp_path, monkeypatch):
    """The held-out answers are sampled from the prompts that the scored batches then keep: one
    rendering per record for the whole run, over every evaluation."""
    from student_worker import heldout

    rendered = []
    real = heldout.render_prompt
    monkeypatch.setattr(heldout, "render_prompt", lambda record, processor: rendered.append(record) or real(record, processor))
    cfg = make_config(tiny_student, teacher.url, data_dir, tmp_path / "run", max_steps=2, eval_every=1,
                      eval_data=str(data_dir / "heldout.jsonl"))
    assert cfg.on_policy and cfg.eval_answers == "auto"  # sampled held-out answers: they need the prompts first
    assert train(cfg) == 0
    assert [r["step"] for r in eval_records(tmp_path / "run")] == [0, 1, 2]
    records = load_records(data_dir / "heldout.jsonl")
    assert len(rendered) == len(records) == 4
    assert sorted(map(repr, rendered)) == sorted(map(repr, records))


def test_gradient_accumulation_equals_one_big_batch(tiny_student, teacher, data_dir, tmp_path):
    """2 micro-batches of 2 prompts give the step of one batch of 4: the loss is normalised by the
    selected tokens of the whole step, once."""
    big = make_config(tiny_student, teacher.url, data_dir, tmp_path / "big", batch_size=4, max_steps=2)
    acc = make_config(tiny_student, teacher.url, data_dir, tmp_path / "acc", batch_size=2, grad_accum=2, max_steps=2)
    assert train(big) == 0 and train(acc) == 0
    for a, b in zip(train_records(tmp_path / "big"), train_records(tmp_path / "acc")):
        assert a["n_selected"] == b["n_selected"] and a["n_tokens"] == b["n_tokens"]
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5)
        assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-4)


def test_pipelined_micro_batches_equal_the_sequential_step(tiny_student, teacher, data_dir, tmp_path, monkeypatch):
    """--pipeline rolls micro-batch i+1 out on a worker thread while i trains: the same samples
    (per-prompt generators, same weights) and the same losses and gradients as --no-pipeline,
    step for step (3 micro-batches a step, across an epoch's end; the sopd default, whose tau and
    anchor carry over from step to step)."""
    from student_worker.train import Recipe

    threads: dict[bool, set[str]] = {True: set(), False: set()}
    rollout = Recipe._rollout

    def recorded(self, *a, **k):
        threads[self.cfg.pipeline].add(threading.current_thread().name.split("_")[0])
        return rollout(self, *a, **k)

    monkeypatch.setattr(Recipe, "_rollout", recorded)
    for pipeline in (False, True):
        cfg = make_config(tiny_student, teacher.url, data_dir, tmp_path / str(pipeline), grad_accum=3, max_steps=2, pipeline=pipeline)
        assert train(cfg) == 0
    assert threads == {False: {"MainThread"}, True: {"rollout"}}
    off, on = train_records(tmp_path / "False"), train_records(tmp_path / "True")
    for a, b in zip(off, on, strict=True):
        assert (a["n_tokens"], a["n_selected"], a["epoch"]) == (b["n_tokens"], b["n_selected"], b["epoch"])
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-6) and a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-6)


def test_each_batch_after_the_first_is_rendered_ahead_on_its_own_thread(tiny_student, teacher, data_dir, tmp_path, monkeypatch):
    """The trainer renders batch i+1 (`ShardedBatches.peek`) on the render thread while batch i
    generates: with the rollouts in line, only the first batch's prompts render on the main
    thread, and every prompt of every step is rendered exactly once."""
    from student_worker import rollout

    where, real = [], rollout.render_prompt

    def recorded(record, *a, **k):
        where.append((threading.current_thread().name.split("_")[0], record.index))
        return real(record, *a, **k)

    monkeypatch.setattr(rollout, "render_prompt", recorded)
    cfg = make_config(tiny_student, teacher.url, data_dir, tmp_path / "run", max_steps=3, pipeline=False)
    assert train(cfg) == 0
    batches = ShardedBatches(len(load_records(data_dir / "train.jsonl")), cfg.batch_size, seed=cfg.seed)
    steps = [batches.next()[1] for _ in range(3)]
    rollouts = [(t, i) for t, i in where if t in ("MainThread", "sopd-render")]
    assert [i for t, i in rollouts if t == "MainThread"] == steps[0]
    # the 3 steps' prompts, and the 4th batch's prefetched as the last step began (never used)
    assert [i for t, i in rollouts if t == "sopd-render"] == steps[1] + steps[2] + batches.peek()


def _checksum(model) -> float:
    with torch.no_grad():
        return float(sum(p.double().sum() for p in model.parameters()))


def _generations(monkeypatch) -> list[tuple[list[int], float]]:
    """Every `generate` call of the trainer: its prompts' indices and a checksum of the weights that sampled."""
    from student_worker import train as train_module

    calls, real = [], train_module.generate

    def recorded(model, prompts, *a, **k):
        calls.append(([p.index for p in prompts], _checksum(model)))
        return real(model, prompts, *a, **k)

    monkeypatch.setattr(train_module, "generate", recorded)
    return calls


def test_async_rollouts_sample_with_the_weights_of_the_step_before(tiny_student, teacher, data_dir, tmp_path, monkeypatch):
    """--async-rollouts 1: the first step is the synchronous one; step s >= 1 samples the same
    prompts in the same order, with the weights step s-1 started with; the last step makes
    nothing ahead."""
    from student_worker.train import Recipe

    calls, starts, step = _generations(monkeypatch), [], Recipe._train_step

    def recorded(self):
        starts.append(_checksum(self.hf))
        return step(self)

    monkeypatch.setattr(Recipe, "_train_step", recorded)
    runs = {}
    for mode in (0, 1):
        calls.clear()
        starts.clear()
        cfg = make_config(tiny_student, teacher.url, data_dir, tmp_path / str(mode), max_steps=4, async_rollouts=mode)
        assert train(cfg) == 0
        runs[mode] = (list(calls), list(starts), train_records(tmp_path / str(mode)))
    (sync_calls, sync_starts, sync), (async_calls, w, asyn) = runs[0], runs[1]
    assert [c[0] for c in async_calls] == [c[0] for c in sync_calls] and len(sync_calls) == 4  # the data order
    assert [c[1] for c in sync_calls] == pytest.approx(sync_starts, rel=1e-12) and len(set(w)) == 4  # on-policy; every update moved the weights
    assert [c[1] for c in async_calls] == pytest.approx([w[0], w[0], w[1], w[2]], rel=1e-12)
    assert sync[0]["loss"] == pytest.approx(asyn[0]["loss"], rel=1e-6) and sync[0]["n_tokens"] == asyn[0]["n_tokens"]
    assert sync[0]["grad_norm"] == pytest.approx(asyn[0]["grad_norm"], rel=1e-6)


def test_async_rollouts_resume_from_a_checkpoint_reproduces_the_run(tiny_student, teacher, data_dir, tmp_path, monkeypatch):
    """A step a checkpoint follows makes no rollouts ahead, so the step after it samples with the
    checkpoint's weights in the uninterrupted run too: stopped there and resumed, the run has the
    same samples and losses."""
    from student_worker.train import Recipe

    calls = _generations(monkeypatch)
    whole = make_config(tiny_student, teacher.url, data_dir, tmp_path / "whole", max_steps=4, save_every=2, async_rollouts=1)
    assert train(whole) == 0
    whole_calls = list(calls)
    calls.clear()
    step = Recipe._train_step

    def stop_in_3(self):
        # as SIGTERM during step 3 (whose rollouts are in line, after the checkpoint of step 2, and
        # which makes step 4's ahead): the step aborts, drops step 4's, and the checkpoint is step 2's
        self.stop_requested = self.step == 2
        return step(self)

    monkeypatch.setattr(Recipe, "_train_step", stop_in_3)
    cut = dataclasses.replace(whole, out=str(tmp_path / "cut"))
    assert train(cut) == EXIT_SIGNAL
    assert checkpoint.read_trainer_state(checkpoint.resolve(tmp_path / "cut"))["step"] == 2
    assert [c[0] for c in calls[:3]] == [c[0] for c in whole_calls[:3]]  # steps 1-3, the aborted one's too
    monkeypatch.setattr(Recipe, "_train_step", step)
    calls.clear()
    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    assert run_cli(parser.parse_args(["train", "--resume", str(tmp_path / "cut")])) == 0
    assert [c[0] for c in calls] == [c[0] for c in whole_calls[2:]]  # steps 3-4: the same prompts, the same weights
    assert [c[1] for c in calls] == pytest.approx([c[1] for c in whole_calls[2:]], rel=1e-12)
    a, b = train_records(tmp_path / "whole"), train_records(tmp_path / "cut")
    assert [r["step"] for r in b] == list(range(1, 5))
    for x, y in zip(a[2:], b[2:], strict=True):
        assert x["n_tokens"] == y["n_tokens"] and x["loss"] == pytest.approx(y["loss"], rel=1e-5, abs=1e-7)


@pytest.mark.slow
def test_two_rank_ddp_matches_one_process(tiny_student, teacher, data_dir, tmp_path):
    """torchrun, 2 ranks on gloo, 2 prompts each, against one process with the 4 prompts: the same
    first-step loss, and the same gradient (norm, then step-2 loss), so the global normalisation
    and the world_size compensation of DDP's averaging are right."""
    one = make_config(tiny_student, teacher.url, data_dir, tmp_path / "one", batch_size=4, max_steps=2)
    one.save(tmp_path / "one.yaml")
    proc = run_trainer(["--config", str(tmp_path / "one.yaml"), "--batch-size", "2", "--out", str(tmp_path / "two")], torchrun=2)
    assert train(one) == 0  # meanwhile, in this process
    log = proc.communicate(timeout=180)[0]
    assert proc.returncode == 0, log[-3000:]
    assert "2 rank(s)" in log
    a, b = train_records(tmp_path / "one"), train_records(tmp_path / "two")
    assert [r["n_tokens"] for r in a] == [r["n_tokens"] for r in b]
    assert a[0]["n_selected"] == b[0]["n_selected"]
    assert a[0]["loss"] == pytest.approx(b[0]["loss"], rel=1e-5)
    assert a[0]["grad_norm"] == pytest.approx(b[0]["grad_norm"], rel=1e-4)
    assert a[1]["loss"] == pytest.approx(b[1]["loss"], rel=1e-4)


@pytest.mark.slow
def test_fsdp_two_ranks_match_one_process_and_resume(tiny_student, teacher, data_dir, tmp_path):
    """FSDP2 (fully_shard per block, gloo on CPU): the same steps as one process, a full HF
    checkpoint gathered from the shards, and a resume (constant lr, so max_steps may grow)."""
    one = make_config(tiny_student, teacher.url, data_dir, tmp_path / "one", batch_size=4, max_steps=3,
                      schedule="constant", warmup=0.0)
    one.save(tmp_path / "one.yaml")
    two = tmp_path / "two"
    proc = run_trainer(["--config", str(tmp_path / "one.yaml"), "--batch-size", "2", "--parallel", "fsdp",
                        "--max-steps", "2", "--out", str(two)], torchrun=2)
    assert train(one) == 0
    log = proc.communicate(timeout=180)[0]
    assert proc.returncode == 0 and "(FSDP)" in log, log[-3000:]
    gathered = load_model(checkpoint.resolve(two) / "model")
    assert sorted(p.name for p in checkpoint.resolve(two).glob("rng_rank*.pt")) == ["rng_rank0.pt", "rng_rank1.pt"]
    proc = run_trainer(["--resume", str(two), "--max-steps", "3"], torchrun=2)
    log = proc.communicate(timeout=180)[0]
    assert proc.returncode == 0 and "resumed from" in log, log[-3000:]
    a, b = train_records(tmp_path / "one"), train_records(two)
    assert [r["step"] for r in b] == [1, 2, 3]
    for x, y in zip(a, b):
        assert x["n_selected"] == y["n_selected"]
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-4)
        assert x["grad_norm"] == pytest.approx(y["grad_norm"], rel=1e-3)
    assert sum(p.numel() for p in gathered.parameters()) == sum(p.numel() for p in load_model(tiny_student).parameters())


@pytest.mark.slow
@pytest.mark.parametrize("how", ["sigterm", "sigkill"])
def test_resume_after_a_kill_matches_the_uninterrupted_run(tiny_student, teacher, data_dir, tmp_path, how):
    """SIGTERM: the trainer finishes its step and checkpoints. SIGKILL: it dies right after a
    periodic checkpoint (and may have logged steps past it). Either way, the resumed run's next
    steps have the losses of the run that was never interrupted."""
    save_every = 0 if how == "sigterm" else 2
    base = make_config(tiny_student, teacher.url, data_dir, tmp_path / "whole", max_steps=8, save_every=save_every)
    base.save(tmp_path / "run.yaml")
    cut = tmp_path / "cut"
    proc = run_trainer(["--config", str(tmp_path / "run.yaml"), "--out", str(cut)])
    assert train(base) == 0  # the uninterrupted run, meanwhile
    deadline = time.monotonic() + 120
    ready = (lambda: any(r["step"] >= 2 for r in train_records(cut))) if how == "sigterm" else (lambda: checkpoint.list_checkpoints(cut))
    while not ready():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0][-3000:]
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM if how == "sigterm" else signal.SIGKILL)
    log = proc.communicate(timeout=60)[0]
    assert proc.returncode == (EXIT_SIGNAL if how == "sigterm" else -signal.SIGKILL), log[-3000:]
    k = checkpoint.read_trainer_state(checkpoint.resolve(cut))["step"]
    assert 2 <= k <= 5, log[-2000:]
    if how == "sigterm":
        assert [r["step"] for r in train_records(cut)] == list(range(1, k + 1))

    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    args = parser.parse_args(["train", "--resume", str(cut)])  # everything else from the checkpoint
    assert run_cli(args) == 0
    whole, resumed = train_records(tmp_path / "whole"), train_records(cut)
    assert [r["step"] for r in resumed] == list(range(1, 9))  # each step once, also after a kill
    for a, b in zip(whole[k : k + 3], resumed[k : k + 3]):
        assert a["step"] == b["step"] and a["n_tokens"] == b["n_tokens"] and a["n_selected"] == b["n_selected"]
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5, abs=1e-7), (a, b)
        assert a["lr"] == pytest.approx(b["lr"], rel=1e-9)


@pytest.mark.slow
def test_teacher_restart_mid_run_loses_no_step(tiny_student, tiny_teacher, data_dir, tmp_path):
    server = start_teacher(tiny_teacher)
    port, out, restarted = server.port, tmp_path / "run", []

    def outage():
        while not any(r["step"] >= 3 for r in train_records(out)):
            time.sleep(0.02)
        server.stop()
        time.sleep(3.0)
        restarted.append(start_teacher(tiny_teacher, port=port))  # same address, empty image cache

    chaos = threading.Thread(target=outage, daemon=True)
    chaos.start()
    cfg = make_config(tiny_student, server.url, data_dir, out, max_steps=10, teacher_deadline=60)
    try:
        assert train(cfg) == 0
    finally:
        chaos.join(timeout=60)
        for s in restarted:
            s.stop()
    steps = train_records(out)
    assert [r["step"] for r in steps] == list(range(1, 11))  # every step once, none skipped
    assert max(r["teacher_wait_ms"] for r in steps) > 1500  # one step did wait out the outage
    assert checkpoint.read_trainer_state(checkpoint.resolve(out))["step"] == 10


def test_teacher_gone_past_the_deadline_stops_with_a_checkpoint(tiny_student, tiny_teacher, data_dir, tmp_path, capsys):
    server = start_teacher(tiny_teacher)
    out = tmp_path / "run"

    def outage():
        while not any(r["step"] >= 2 for r in train_records(out)):
            time.sleep(0.02)
        server.stop()

    threading.Thread(target=outage, daemon=True).start()
    cfg = make_config(tiny_student, server.url, data_dir, out, max_steps=20, teacher_deadline=2.0)
    assert train(cfg) == EXIT_TEACHER
    assert "no teacher answered" in capsys.readouterr().err
    k = train_records(out)[-1]["step"]
    state = checkpoint.read_trainer_state(checkpoint.resolve(out))
    assert state["step"] == k and k < 20
    # the checkpoint holds the data position after exactly k steps (the failed step is rewound)
    batches = ShardedBatches(8, 2, seed=cfg.seed)
    for _ in range(k):
        batches.next()
    assert state["data"] == batches.state_dict()


@pytest.mark.parametrize("how", ["refused", "lengths"])
def test_a_teacher_refusal_stops_with_a_checkpoint_and_exit_2(tiny_student, teacher, data_dir, tmp_path, monkeypatch,
                                                              capsys, how):
    """Not an outage: a 4xx (here the server's own 422 invalid_answer_token) or replies that do not
    match the answers sent stop the run at once with exit 2, a checkpoint of the last completed
    step and the teacher's message; only a teacher past its deadline exits 3 (the test above)."""
    from models.special_tokens import forbidden_answer_ids
    from student_worker import teacher as teacher_module

    bad_id = min(forbidden_answer_ids(load_processor(tiny_student).tokenizer))
    real, calls = teacher_module.timed_score, []

    def after_two_steps(client, messages, answers, images, cfg, group=None):
        calls.append(1)
        if len(calls) > 4:  # two prompts a step: steps 1 and 2 are scored as usual
            answers = [[bad_id, *a[1:]] for a in answers] if how == "refused" else answers[:-1]
        return real(client, messages, answers, images, cfg, group)

    monkeypatch.setattr(teacher_module, "timed_score", after_two_steps)
    out = tmp_path / "run"
    assert train(make_config(tiny_student, teacher.url, data_dir, out, max_steps=6)) == EXIT_USAGE
    err = capsys.readouterr().err
    assert ("invalid_answer_token" if how == "refused" else "do not match the answers") in err
    assert "--resume" in err and "once the teacher is back" not in err
    assert [r["step"] for r in train_records(out)] == [1, 2]
    assert checkpoint.read_trainer_state(checkpoint.resolve(out))["step"] == 2


def test_every_exit_code_is_in_the_help(capsys):
    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--help"])
    shown = capsys.readouterr().out
    for code in (0, EXIT_USAGE, EXIT_TEACHER, 4, EXIT_SIGNAL):
        assert f"\n  {code} " in shown, code
    assert EXIT_CODES.splitlines()[1] in shown  # the epilog as written (RawDescriptionHelpFormatter)


@pytest.mark.parametrize(
    "overrides",
    [
        dict(method="sft", teacher=None),
        dict(method="kd"),
        dict(method="gkd", beta=0.3, selection="quantile", rho=0.25, top_k=8, full_logprobs=False),
        dict(method="opd", lora=True, lora_r=4, grad_accum=2, gradient_checkpointing=True),
    ],
    ids=["sft", "kd", "gkd-quantile", "opd-lora"],
)
def test_methods_run_and_resume(tiny_student, teacher, data_dir, tmp_path, overrides):
    out = tmp_path / "run"
    cfg = make_config(tiny_student, teacher.url, data_dir, out, max_steps=2, **overrides)
    assert train(cfg) == 0
    cfg2 = config_from_args(argparse.Namespace(resume=str(out), max_steps=3, config=None))
    assert train(cfg2) == 0
    steps = train_records(out)
    assert [r["step"] for r in steps] == [1, 2, 3]
    if cfg.method in ("sft", "kd"):  # the reference answers: "Move left." + EOS etc.
        assert all(r["selected_frac"] == 1.0 for r in steps)
    if cfg.selection == "quantile":
        assert all(0.25 <= r["selected_frac"] < 0.5 for r in steps)
    if cfg.lora:
        assert (checkpoint.resolve(out) / "model" / "adapter_config.json").is_file()


def test_on_policy_fraction_mixes_reference_and_own_answers(tiny_student, teacher, data_dir, tmp_path):
    """GKD's lmbda per record: at 0 an on-policy method trains on the references (fkl equals kd
    step for step); at 0.5 some of each, drawn alike in a rerun (per micro-batch with
    --on-policy-draw batch: all of a batch or none); a teacher's answer as the
    reference (a `teacher` field, as `sopd teacher label` writes) gets no SFT term."""
    runs = {}
    for name, overrides in {"kd": dict(method="kd"), "fkl0": dict(method="fkl", on_policy_fraction=0.0),
                            "half": dict(method="fkl", on_policy_fraction=0.5, on_policy_draw="record", max_steps=4),
                            "half-again": dict(method="fkl", on_policy_fraction=0.5, on_policy_draw="record", max_steps=4),
                            "half-by-batch": dict(method="fkl", on_policy_fraction=0.5, on_policy_draw="batch", max_steps=6)}.items():
        overrides.setdefault("max_steps", 2)
        assert train(make_config(tiny_student, teacher.url, data_dir, tmp_path / name, **overrides)) == 0
        runs[name] = train_records(tmp_path / name)
    assert [r["loss"] for r in runs["fkl0"]] == pytest.approx([r["loss"] for r in runs["kd"]], rel=1e-5)
    assert all(r["sampled_frac"] == 0 for r in runs["fkl0"])
    mixed = [r["sampled_frac"] for r in runs["half"]]
    assert 0 < sum(mixed) < len(mixed) and mixed == [r["sampled_frac"] for r in runs["half-again"]]
    assert any(0 < f < 1 for f in mixed)  # drawn per record: a step of two records can sample one of them
    # drawn per micro-batch (one a step here): a step samples its whole batch or none of it
    by_batch = [r["sampled_frac"] for r in runs["half-by-batch"]]
    assert set(by_batch) == {0.0, 1.0}, by_batch

    labelled = [json.loads(x) for x in (data_dir / "train.jsonl").read_text().splitlines()]
    (data_dir / "by_teacher.jsonl").write_text("".join(json.dumps({**r, "teacher": {"model": "t"}}) + "\n" for r in labelled))
    for name, data in (("own-labels", "train.jsonl"), ("teacher-labels", "by_teacher.jsonl")):
        cfg = make_config(tiny_student, teacher.url, data_dir, tmp_path / name, max_steps=1, on_policy_fraction=0.0)
        assert train(dataclasses.replace(cfg, data=str(data_dir / data))) == 0
        runs[name] = train_records(tmp_path / name)
    assert runs["own-labels"][0]["sft_loss"] > 0 and runs["teacher-labels"][0]["sft_loss"] is None
    # sopd's mask is for its own samples: a reference answer is trained on at every position
    assert runs["own-labels"][0]["selected_frac"] == 1.0


def test_sopd_defaults_log_tau_anchor_and_rollout_health_and_resume_them(tiny_student, teacher, data_dir, tmp_path):
    """The default sopd: automatic tau (none before the first step's entropies, then a number),
    the SFT anchor on the labelled records, the rollouts' health; a resume continues the tau."""
    out = tmp_path / "run"
    assert train(make_config(tiny_student, teacher.url, data_dir, out, max_steps=2)) == 0
    assert train(config_from_args(argparse.Namespace(resume=str(out), max_steps=3, config=None))) == 0
    steps = train_records(out)
    assert [r["step"] for r in steps] == [1, 2, 3]
    assert steps[0]["tau"] is None and all(r["tau"] > 0 for r in steps[1:])
    assert steps[0]["selected_frac"] > 0.9  # the first step, with no history, counts every position
    for r in steps:
        assert r["sft_loss"] > 0 and 0 <= r["repetition"] <= 1 and 0 <= r["truncated"] <= 1 and r["student_nll"] > 0
        assert r["collapse"] == [] and r["collapsed"] is False
    state = json.loads((checkpoint.resolve(out) / "trainer_state.json").read_text())
    assert state["objective"]["auto_tau"]["log_tau"] is not None and len(state["guard"]["history"]) == 3


def test_collapse_guard_stops_with_a_checkpoint(tiny_student, teacher, data_dir, tmp_path, monkeypatch, capsys):
    """A guard whose band nothing fits (every step unhealthy) stops the run with exit 4 and a
    checkpoint after `patience` steps; the message says what to do."""
    from student_worker import collapse, train as train_module

    monkeypatch.setattr(train_module, "CollapseGuard", lambda: collapse.CollapseGuard(baseline_steps=1, patience=2,
                                                                                        max_truncation_rise=-2.0))
    out = tmp_path / "run"
    code = train(make_config(tiny_student, teacher.url, data_dir, out, max_steps=6, collapse_guard="stop"))
    assert code == train_module.EXIT_COLLAPSE
    steps = train_records(out)
    assert [r["step"] for r in steps] == [1, 2, 3] and steps[-1]["collapsed"] and not steps[0]["collapse"]
    assert checkpoint.resolve(out).name == "step_000003"
    assert "Lower the lr" in capsys.readouterr().err

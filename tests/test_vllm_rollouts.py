"""`sopd student train --rollout-engine vllm`: the trainer's weights pushed into its vLLM engine after
every optimizer step keep the rollouts on-policy, under full fine-tuning, LoRA, a frozen vision
tower, DDP and a resume (student_worker/rollout_engine.py).

Needs vLLM (`make test-vllm`; deselected elsewhere). Every test uses the `s` student (head_dim 64:
vLLM's CPU attention refuses the xs student's 16) and the local xs teacher (no server). One
engine at a time lives in a process (vLLM's CPU memory check counts the whole process), so the
tests that drive an engine directly are in test_vllm_engine.py.
"""

from __future__ import annotations

import re
import signal
import time

import pytest

from student_fixtures import make_config, run_trainer, train_records, write_dataset
from student_worker.train import train

pytestmark = pytest.mark.vllm

VLLM = dict(rollout_engine="vllm", vllm_gpu_memory_utilization=0.1, vllm_max_model_len=1024)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("vllm-data")
    write_dataset(folder, n=8, seed=0)
    return folder


def _gaps(out):
    return [r["rollout_logprob_gap"] for r in train_records(out)]


def test_synced_rollouts_are_on_policy_and_unsynced_ones_are_not(tiny_student_s, tiny_teacher, data, tmp_path):
    """After each step's sync the engine's log-probs are the trainer's (<= 1e-3 in fp32); with the
    sync turned off they drift past 0.05 within a few steps, so this fails if syncing breaks."""
    common = dict(lr=3e-3, max_steps=4, teacher=f"local:{tiny_teacher}", **VLLM)
    synced = make_config(tiny_student_s, None, data, tmp_path / "synced", **common)
    assert train(synced) == 0
    gaps = _gaps(tmp_path / "synced")
    assert len(gaps) == 4 and max(gaps) <= 1e-3
    assert all(r["sync_ms"] > 0 for r in train_records(tmp_path / "synced"))
    stale = make_config(tiny_student_s, None, data, tmp_path / "stale", vllm_sync_every=1000, **common)
    assert train(stale) == 0
    gaps = _gaps(tmp_path / "stale")
    assert gaps[0] <= 1e-3 and max(gaps[1:]) > 0.05
    assert all(r["sync_ms"] is None for r in train_records(tmp_path / "stale"))


@pytest.mark.parametrize("mode", ["lora", "freeze_vision"])
def test_lora_and_frozen_vision_runs_sync(tiny_student_s, tiny_teacher, data, tmp_path, mode):
    """LoRA: the adapters merged, pushed under the base names, unmerged; a frozen vision tower is
    pushed once and left out of every later sync. Either way the rollouts stay on-policy."""
    extra = dict(lora=True, lora_r=4, lora_alpha=8) if mode == "lora" else dict(freeze_vision=True)
    cfg = make_config(tiny_student_s, None, data, tmp_path / mode, lr=3e-2 if mode == "lora" else 3e-3, max_steps=3,
                      teacher=f"local:{tiny_teacher}", **extra, **VLLM)
    assert train(cfg) == 0
    rows = train_records(tmp_path / mode)
    assert len(rows) == 3 and max(r["rollout_logprob_gap"] for r in rows) <= 1e-3
    assert rows[-1]["loss"] != rows[0]["loss"]  # it trained: a sync of unchanged weights would pass trivially


@pytest.mark.parametrize("parallel", ["ddp", "fsdp"])
def test_each_rank_syncs_its_own_engine(tiny_student_s, tiny_teacher, data, tmp_path, parallel):
    """torchrun, 2 ranks: each its own engine; under FSDP every rank gathers each tensor in turn."""
    out = tmp_path / parallel
    args = ["--model", str(tiny_student_s), "--teacher", f"local:{tiny_teacher}", "--data", str(data / "train.jsonl"),
            "--out", str(out), "--max-steps", "3", "--batch-size", "2", "--samples-per-prompt", "2", "--max-new-tokens", "10",
            "--full-logprobs", "--lr", "3e-3", "--no-progress", "--rollout-engine", "vllm",
            "--vllm-gpu-memory-utilization", "0.1", "--vllm-max-model-len", "1024", "--parallel", parallel]
    proc = run_trainer(args, torchrun=2)
    output, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, output[-3000:]
    rows = train_records(out)
    assert len(rows) == 3 and max(r["rollout_logprob_gap"] for r in rows) <= 1e-3


def test_killed_run_resumes_with_the_vllm_engine(tiny_student_s, tiny_teacher, data, tmp_path):
    """A run SIGKILLed after its step-2 checkpoint and started again with --resume auto: the new
    engine starts from the base folder, gets the checkpoint's weights pushed before its first
    rollout, and the run goes on from its checkpoint, on-policy."""
    out = tmp_path / "run"
    args = ["--model", str(tiny_student_s), "--teacher", f"local:{tiny_teacher}", "--data", str(data / "train.jsonl"),
            "--out", str(out), "--max-steps", "6", "--save-every", "2", "--batch-size", "2", "--samples-per-prompt", "2",
            "--max-new-tokens", "10", "--full-logprobs", "--lr", "3e-3", "--no-progress", "--rollout-engine", "vllm",
            "--vllm-gpu-memory-utilization", "0.1", "--vllm-max-model-len", "1024"]
    proc = run_trainer(args)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "step_000002").is_dir() and (out / "metrics.jsonl").exists() and len(train_records(out)) >= 3:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    resumed = run_trainer(args + ["--resume", "auto"])
    output, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, output[-3000:]
    start = int(re.search(r"resumed from \S+ at step (\d+)", output).group(1))
    assert start in (2, 4)
    rows = train_records(out)
    steps = [r["step"] for r in rows]
    assert steps[-(6 - start):] == list(range(start + 1, 7))  # the resumed run's steps, after the killed run's
    assert max(r["rollout_logprob_gap"] for r in rows) <= 1e-3
    assert "rollout_engine: vllm" in (out / "step_000006" / "config.yaml").read_text()

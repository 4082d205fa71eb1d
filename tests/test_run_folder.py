"""Safe run folders and verified checkpoints, with real short SFT runs (no teacher) of the xs
student through the CLI entry point: a folder holding a run refuses without --resume or
--overwrite; --overwrite clears only the run's own files; --resume auto continues or starts; a
corrupt or partial latest checkpoint falls back to the previous one; a failed save keeps it.
"""

from __future__ import annotations

import errno
import shutil

import pytest
import torch
from student_fixtures import data_dir, make_config, train_records  # noqa: F401 (fixtures)

from student_worker import checkpoint
from student_worker.train import EXIT_SAVE, EXIT_USAGE, main


@pytest.fixture()
def run_yaml(tiny_student, data_dir, tmp_path):
    """An SFT run of 4 steps, a checkpoint every 2, all kept: `--config RUN_YAML --out DIR`."""
    cfg = make_config(tiny_student, None, data_dir, tmp_path / "unused", method="sft", max_steps=4, save_every=2, keep_last=0)
    cfg.save(tmp_path / "run.yaml")
    return str(tmp_path / "run.yaml")


def _losses(out, steps) -> list[float]:
    return [r["loss"] for r in train_records(out) if r["step"] in steps]


def test_a_folder_holding_a_run_refuses_and_overwrite_clears_only_the_run(run_yaml, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["--config", run_yaml, "--out", str(out)]) == 0
    (out / "notes.txt").write_text("mine\n")  # not the run's: kept by --overwrite
    before = (out / "metrics.jsonl").read_text(), (out / "curves.png").stat().st_mtime_ns
    capsys.readouterr()

    assert main(["--config", run_yaml, "--out", str(out), "--max-steps", "2"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--resume" in err and "--overwrite" in err, err
    assert ((out / "metrics.jsonl").read_text(), (out / "curves.png").stat().st_mtime_ns) == before  # nothing touched
    assert [p.name for p in checkpoint.list_checkpoints(out)] == ["step_000002", "step_000004"]

    assert main(["--config", run_yaml, "--out", str(out), "--max-steps", "1", "--save-every", "0", "--overwrite"]) == 0
    assert [r["step"] for r in train_records(out)] == [1]
    assert [p.name for p in checkpoint.list_checkpoints(out)] == ["step_000001"]
    assert checkpoint.resolve(out).name == "step_000001"
    assert (out / "notes.txt").read_text() == "mine\n" and (out / "curves.png").is_file()


def test_resume_auto_starts_a_new_run_and_continues_an_existing_one(run_yaml, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.jsonl").write_text('{"kind": "train", "step": 1, "loss": 9.0}\n')  # an attempt that never saved
    assert main(["--config", run_yaml, "--out", str(out), "--max-steps", "2", "--resume", "auto"]) == 0
    log = capsys.readouterr().out
    assert "resumed from" not in log and "found no checkpoint" in log
    assert [r["step"] for r in train_records(out)] == [1, 2] and 9.0 not in _losses(out, {1})

    assert main(["--config", run_yaml, "--out", str(out), "--max-steps", "4", "--resume", "auto"]) == 0
    assert f"resumed from {out / 'step_000002'} at step 2" in capsys.readouterr().out
    assert [r["step"] for r in train_records(out)] == [1, 2, 3, 4]
    assert checkpoint.resolve(out).name == "step_000004"


def test_a_corrupt_or_partial_latest_checkpoint_falls_back_to_the_previous_one(run_yaml, tmp_path, capsys):
    out, ref = tmp_path / "run", tmp_path / "ref"
    assert main(["--config", run_yaml, "--out", str(out)]) == 0
    shutil.copytree(out, ref)
    # the reference: the same run resumed from its step-2 checkpoint by name
    assert main(["--resume", str(ref / "step_000002"), "--out", str(ref)]) == 0

    weights = out / "step_000004" / "model" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit in the middle of the tensors
    weights.write_bytes(bytes(data))
    capsys.readouterr()
    assert main(["--config", run_yaml, "--out", str(out), "--resume", "auto"]) == 0
    captured = capsys.readouterr()
    assert f"skipping checkpoint {out / 'step_000004'}" in captured.err and str(weights) in captured.err, captured.err
    assert f"resumed from {out / 'step_000002'} at step 2" in captured.out
    assert [r["step"] for r in train_records(out)] == [1, 2, 3, 4]
    assert _losses(out, {3, 4}) == pytest.approx(_losses(ref, {3, 4}), rel=1e-6)

    # a checkpoint committed without its manifest (lost mid-write) is partial: skipped too
    (out / "step_000004" / checkpoint.MANIFEST).unlink()
    assert checkpoint.resolve(out).name == "step_000002"
    assert f"{out / 'step_000004' / checkpoint.MANIFEST} is missing" in capsys.readouterr().err
    # named by hand, a bad checkpoint is an error (exit 2), not a silent fallback
    assert main(["--resume", str(out / "step_000004")]) == EXIT_USAGE
    assert "partial checkpoint" in capsys.readouterr().err


def test_a_failed_save_stops_the_run_and_keeps_the_previous_checkpoint(run_yaml, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    real_save = torch.save

    def disk_full_at_step_4(obj, path, *a, **kw):
        if "step_000004" in str(path) and str(path).endswith("optimizer.pt"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_save(obj, path, *a, **kw)

    monkeypatch.setattr(torch, "save", disk_full_at_step_4)
    assert main(["--config", run_yaml, "--out", str(out)]) == EXIT_SAVE
    err = capsys.readouterr().err
    assert "No space left on device" in err and f"the previous checkpoint {out / 'step_000002'} is intact" in err, err
    assert [p.name for p in out.iterdir() if "step_000004" in p.name] == []  # the temp folder is gone too
    assert checkpoint.resolve(out).name == "step_000002"

    monkeypatch.setattr(torch, "save", real_save)
    assert main(["--config", run_yaml, "--out", str(out), "--resume", "auto"]) == 0
    assert f"resumed from {out / 'step_000002'} at step 2" in capsys.readouterr().out
    assert [r["step"] for r in train_records(out)] == [1, 2, 3, 4]

"""Checkpoints: everything round-trips, a save killed half-way leaves the previous one intact."""

from __future__ import annotations

import hashlib
import json
import random

import numpy as np
import pytest
import torch

from models.loading import load_model, load_processor
from student_worker import checkpoint
from student_worker.config import TrainConfig
from student_worker.metrics import MetricsLogger, read_jsonl


@pytest.fixture()
def state(tiny_student, tmp_path):
    """A student after one AdamW step, its optimizer, scheduler and config."""
    torch.manual_seed(0)
    model = load_model(tiny_student).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (s + 1))
    model(input_ids=torch.tensor([[1, 2, 3, 4]])).logits.square().mean().backward()
    opt.step()
    sched.step()
    cfg = TrainConfig(model=str(tiny_student), teacher="http://t:1", data="d", out=str(tmp_path / "out"))
    return model, opt, sched, cfg


def _save(state, out, step, **kw):
    model, opt, sched, cfg = state
    return checkpoint.save_checkpoint(out, step, model=model, optimizer=opt, scheduler=sched,
                                      trainer_state={"data": {"epoch": 0, "batch": step}}, config=cfg, **kw)


def test_round_trip(state, tiny_student, tmp_path):
    model, opt, sched, cfg = state
    out = tmp_path / "out"
    random.seed(5)
    np.random.seed(5)
    path = _save(state, out, 3, processor=load_processor(tiny_student), command=["sopd", "student", "train"])
    after = (random.random(), np.random.rand(), torch.rand(3))  # what the saved RNG streams give next

    assert path == out / "step_000003" and (out / "latest").read_text().strip() == "step_000003"
    assert sorted(p.name for p in path.iterdir()) == [
        "config.yaml", "manifest.json", "model", "optimizer.pt", "rng_rank0.pt", "scheduler.pt", "trainer_state.json"]
    assert "# launched with: sopd student train" in (path / "config.yaml").read_text()
    assert TrainConfig.load(path / "config.yaml") == cfg

    # the weights, loadable on their own (with the processor)
    loaded = load_model(path / "model")
    for (name, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    assert load_processor(path / "model").image_processor.patch_size == 14
    # in the hub's layout, which vLLM and AutoProcessor resolve: no processor_config.json naming
    # sopd's own processor class
    saved = json.loads((path / "model" / "preprocessor_config.json").read_text())
    assert saved["processor_class"] == "Qwen2_5_VLProcessor" and saved["patch_size"] == 14
    assert not (path / "model" / "processor_config.json").exists()

    # optimizer, scheduler and RNG into fresh objects
    opt2 = torch.optim.AdamW(loaded.parameters(), lr=1e-3)
    sched2 = torch.optim.lr_scheduler.LambdaLR(opt2, lambda s: 1.0 / (s + 1))
    random.seed(0), np.random.seed(0), torch.manual_seed(0)
    trainer_state = checkpoint.load_training_state(checkpoint.resolve(out), model=loaded, optimizer=opt2, scheduler=sched2)
    assert trainer_state["step"] == 3 and trainer_state["data"] == {"epoch": 0, "batch": 3}
    assert (random.random(), np.random.rand()) == after[:2] and torch.equal(torch.rand(3), after[2])
    assert sched2.state_dict()["last_epoch"] == sched.state_dict()["last_epoch"]
    s1, s2 = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert s1.keys() == s2.keys() and all(torch.equal(s1[k]["exp_avg_sq"], s2[k]["exp_avg_sq"]) for k in s1)


def test_a_save_killed_half_way_leaves_the_last_checkpoint(state, tmp_path, monkeypatch):
    out = tmp_path / "out"
    _save(state, out, 1)
    real_save = torch.save

    def dies_on_the_optimizer(obj, path, *a, **kw):
        if str(path).endswith("optimizer.pt"):
            raise KeyboardInterrupt("killed")  # as if the process died mid-write
        return real_save(obj, path, *a, **kw)

    monkeypatch.setattr(torch, "save", dies_on_the_optimizer)
    with pytest.raises(KeyboardInterrupt):
        _save(state, out, 2)
    monkeypatch.setattr(torch, "save", real_save)

    assert (out / ".tmp-step_000002").is_dir()  # the partial write ...
    assert not (out / "step_000002").exists()  # ... never appears under a checkpoint's name
    assert [p.name for p in checkpoint.list_checkpoints(out)] == ["step_000001"]
    assert checkpoint.resolve(out).name == "step_000001"
    assert (out / "latest").read_text().strip() == "step_000001"

    _save(state, out, 2)  # the next save cleans the leftover and commits
    assert not (out / ".tmp-step_000002").exists()
    assert checkpoint.resolve(out).name == "step_000002"


def test_keep_last_and_saving_a_step_twice(state, tmp_path):
    out = tmp_path / "out"
    for step in (1, 2, 3):
        _save(state, out, step, keep_last=2)
    assert [p.name for p in checkpoint.list_checkpoints(out)] == ["step_000002", "step_000003"]
    _save(state, out, 3, keep_last=2)  # e.g. SIGTERM right after a periodic save
    assert [p.name for p in checkpoint.list_checkpoints(out)] == ["step_000002", "step_000003"]


def test_a_checkpoint_from_before_manifests_resumes_with_a_note(state, tmp_path, capsys):
    out = tmp_path / "out"
    path = _save(state, out, 1)
    (path / checkpoint.MANIFEST).unlink()
    trainer_state = checkpoint.read_trainer_state(path)
    del trainer_state["manifest"]  # what a save before manifests wrote
    (path / checkpoint.STATE_FILE).write_text(json.dumps(trainer_state))
    assert checkpoint.resolve(out) == path
    assert capsys.readouterr().out.count("has no manifest.json") == 1


def test_the_manifest_lists_every_file_with_its_sha256(state, tmp_path):
    path = _save(state, tmp_path / "out", 1)
    files = json.loads((path / checkpoint.MANIFEST).read_text())["files"]
    on_disk = sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file() and p.name != checkpoint.MANIFEST)
    assert sorted(files) == on_disk and "model/model.safetensors" in files
    want = hashlib.sha256((path / "optimizer.pt").read_bytes()).hexdigest()
    assert files["optimizer.pt"] == {"sha256": want, "bytes": (path / "optimizer.pt").stat().st_size}


def test_resolve_errors(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint there"):
        checkpoint.resolve(tmp_path)


def test_metrics_log_is_cut_back_on_resume(tmp_path):
    path = tmp_path / "metrics.jsonl"
    log = MetricsLogger(path, total_steps=5, progress=False)
    for step in range(1, 5):
        log.log({"kind": "train", "step": step, "loss": float(step)})
    log.close()
    with path.open("a") as fh:
        fh.write('{"kind": "train", "st')  # a line cut by a kill
    log = MetricsLogger(path, total_steps=5, start_step=2, progress=False)  # resumed from step 2
    log.log({"kind": "train", "step": 3, "loss": 30.0})
    log.close()
    assert [(r["step"], r["loss"]) for r in read_jsonl(path)] == [(1, 1.0), (2, 2.0), (3, 30.0)]


def test_a_lora_checkpoint_holds_the_merged_student_as_a_model_folder(tiny_student, tmp_path):
    """model/ keeps the adapter (what a resume reads); merged/ is the whole student with the
    adapters' updates in its weights, loadable as a plain model folder (vLLM's `LLM(DIR)`, either
    engine of `sopd student serve`), and it computes what base + adapter computes."""
    from peft import PeftModel

    from student_fixtures import make_config, write_dataset
    from student_worker.train import train

    data = tmp_path / "data"
    write_dataset(data, n=4)
    cfg = make_config(tiny_student, None, data, tmp_path / "run", method="sft", lora=True, lora_r=4, lora_alpha=8, lr=3e-2,
                      max_steps=2)
    assert train(cfg) == 0
    ckpt = tmp_path / "run" / "step_000002"
    assert (ckpt / "model" / "adapter_config.json").is_file() and not (ckpt / "merged" / "adapter_config.json").exists()
    assert (ckpt / "merged" / "preprocessor_config.json").is_file()
    merged = load_model(str(ckpt / "merged")).eval()
    adapted = PeftModel.from_pretrained(load_model(str(tiny_student)), str(ckpt / "model")).eval()
    base = load_model(str(tiny_student)).eval()
    x = torch.randint(0, 200, (1, 12))
    with torch.no_grad():
        want, got, before = adapted(input_ids=x).logits, merged(input_ids=x).logits, base(input_ids=x).logits
    assert float((got - want).abs().max()) < 1e-4
    assert float((before - want).abs().max()) > 1e-2  # the adapter trained: merged differs from the base
    assert "merged/model.safetensors" in (ckpt / "manifest.json").read_text()

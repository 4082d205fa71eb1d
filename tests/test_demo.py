"""`sopd demo --quick` end to end from a clean folder, and the two training facts the demo rests on:
SFT teaches a tiny Qwen3-VL teacher the task, and distillation runs on prompts without answers."""

import json
import os
import subprocess
import sys

import pytest
from student_fixtures import teacher  # noqa: F401 (fixture)
from test_readme import commands, demo_paths, flag, run_teacher_and_query

from sopd import stages
from sopd.demo import QUICK
from student_worker.config import TrainConfig
from student_worker.metrics import read_jsonl
from student_worker.train import train
from task.synth import synthesize

NAMES = ("teacher", "warm", "sft", "sopd")


def _demo(folder):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "sopd.cli", "demo", "--quick", "--out", str(folder)],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def _table(text: str) -> list[list[str]]:
    lines = [line for line in text.splitlines() if line.startswith("| ")]
    assert lines[0].startswith("| model | Acc | macro-F1 | Per-cos | Rea-cos | unparseable |"), lines[:1]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines[1:]]


@pytest.mark.slow
def test_quick_demo_from_a_clean_folder(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    out = _demo(run)
    rows = _table(out)
    summary = json.loads((run / "summary.json").read_text())
    assert len(rows) == 4
    for row, name in zip(rows, NAMES):
        r = summary["results"][name]
        assert [float(c) for c in row[1:5]] == [round(r[k], 3) for k in ("accuracy", "macro_f1", "per_cos", "rea_cos")]
        assert row[5] == f"{r['unparseable']}/{r['n']}" and r["n"] == summary["config"]["eval_records"]
        assert json.loads((run / "eval" / name / "eval.json").read_text())["accuracy"] == r["accuracy"]
        assert (run / "figures" / f"confusion-{name}.png").read_bytes()[:4] == b"\x89PNG"
    assert (run / "figures" / "curves.png").stat().st_size > 5000
    report = (run / "report.md").read_text()
    assert _table(report) == rows and "figures/curves.png" in report
    # the SOPD student really trained against the served teacher, with the entropy mask
    sopd = [r for r in read_jsonl(run / "runs" / "sopd" / "metrics.jsonl") if r["kind"] == "train"]
    assert sopd[-1]["step"] == summary["config"]["steps"] and all(0 < r["selected_frac"] <= 1 for r in sopd)
    assert "teacher model (qwen3_vl" in (run / "runs" / "sopd.log").read_text()
    # the demo's recipe: SOPD without its anchors (no SFT term, w 0), which its flags must say
    command = json.loads((run / "runs" / "sopd" / "stage.json").read_text())["command"]
    assert [flag(command, "--unselected-weight"), flag(command, "--sft-weight")] == ["0.0", "0.0"]
    assert all(r["sft_loss"] is None for r in sopd)
    # it read the teacher's replies to its answers from the store the labels stage wrote
    from student_worker.teacher_store import TeacherStore

    store = TeacherStore(flag(command, "--teacher-store"))
    assert len(store) > 0 and store.root.parent == run / "data" / f"sopd-{QUICK.unlabelled + QUICK.more_prompts}"
    assert all(r["teacher_live"] + r["teacher_stored"] == QUICK.batch_size for r in sopd) and "scorings" in summary
    assert "highest tempered entropy" in out and f"report: {run / 'report.md'}" in out
    # what the README's journeys read after `make demo` is here (the full demo's checkpoint steps as --quick's)
    # (--quick has no warm-start stage: its initial student is the warm start, so no runs/warm)
    wanted = [p for p in demo_paths(QUICK) if not (QUICK.warm_steps == 0 and p.parts[:2] == ("runs", "warm"))]
    missing = [p for p in wanted if not (run / p).exists()]
    assert wanted and not missing, missing
    # the README's teacher and query journeys, as written, on this demo's teacher and scenes
    query = run_teacher_and_query(run, QUICK, monkeypatch, capsys)
    (serve,) = [a for a in commands("teacher") if a[:3] == ["sopd", "teacher", "serve"]]
    assert f"model {flag(serve, '--served-model-name')} " in query and "top alternatives" in query, query



def test_a_stage_runs_once_per_command_and_reruns_when_it_changes(tmp_path):
    """The demo's cache: a finished stage with the same command is skipped (its files untouched);
    a changed command wipes the folder and runs again; a failing command names itself and its log."""
    folder = tmp_path / "synth"
    args = ["data", "synth", "--out", str(folder), "--n", "4", "--size", "32"]
    first = stages.run(folder, args, quiet=True)
    stamp = (folder / "train.jsonl").stat().st_mtime_ns
    (folder / "extra").write_text("kept while cached")
    second = stages.run(folder, args, quiet=True)
    assert (first["cached"], second["cached"]) == (False, True)
    assert (folder / "train.jsonl").stat().st_mtime_ns == stamp and (folder / "extra").exists()
    third = stages.run(folder, [*args[:-1], "40"], quiet=True)
    assert not third["cached"] and not (folder / "extra").exists()
    with pytest.raises(stages.StageError, match=r"sopd data synth .*--n 0.*exited with 2") as err:
        stages.run(tmp_path / "bad", ["data", "synth", "--out", str(tmp_path / "bad"), "--n", "0"], quiet=True)
    assert "--n must be >= 1" in str(err.value)  # the log's tail travels with the error
    assert stages.cached(tmp_path / "bad", ["data", "synth"]) is None


def test_a_stage_reruns_when_a_model_it_reads_is_retrained_in_place(tmp_path):
    """A model named by path can change under the same path (a stage rerun with another lr writes
    the same step folder): the cache holds its weights' fingerprint, named in the command or passed
    as the model behind a served URL, and a record from before fingerprints is taken as it is."""
    model = tmp_path / "run" / "step_000010" / "model"
    model.mkdir(parents=True)
    (model / "config.json").write_text("{}")
    (model / "model.safetensors").write_bytes(b"weights one")
    key = ["eval", "--model", str(model), "--data", "test.jsonl"]
    (tmp_path / "eval").mkdir()
    stages.mark_done(tmp_path / "eval", key, 1.0)
    assert stages.cached(tmp_path / "eval", key) is not None
    (model / "model.safetensors").write_bytes(b"weights two")
    assert stages.cached(tmp_path / "eval", key) is None
    (model.parent / "manifest.json").write_text('{"files": {"model/model.safetensors": {"sha256": "ab"}}}')
    stages.mark_done(tmp_path / "eval", key, 1.0)
    (model / "model.safetensors").write_bytes(b"weights three")  # a checkpoint's manifest speaks for it
    assert stages.cached(tmp_path / "eval", key) is not None
    (model.parent / "manifest.json").write_text('{"files": {"model/model.safetensors": {"sha256": "cd"}}}')
    assert stages.cached(tmp_path / "eval", key) is None
    legacy = {"command": key, "returncode": 0, "seconds": 1.0}
    (tmp_path / "eval" / stages.STAGE_FILE).write_text(json.dumps(legacy))
    assert stages.cached(tmp_path / "eval", key) is not None

    folder = tmp_path / "synth"  # a model behind a URL: the served teacher of a labels stage
    args = ["data", "synth", "--out", str(folder), "--n", "2", "--size", "32"]
    first = stages.run(folder, args, quiet=True, inputs={"SERVED-TEACHER": model})
    again = stages.run(folder, args, quiet=True, inputs={"SERVED-TEACHER": model})
    (model.parent / "manifest.json").write_text('{"files": {"model/model.safetensors": {"sha256": "ef"}}}')
    retrained = stages.run(folder, args, quiet=True, inputs={"SERVED-TEACHER": model})
    assert (first["cached"], again["cached"], retrained["cached"]) == (False, True, False)


def test_the_verdict_compares_models_scene_by_scene():
    """The demo's verdict is the paired test: two models that differ on few scenes are resolved
    by a difference that two independent accuracies would call noise."""
    from sopd.demo import paired, verdict

    mean, se = paired([1, 1, 0, 0], [1, 0, 0, 1])  # differences 0, 1, 0, -1
    assert mean == 0 and se == pytest.approx((2 / 3) ** 0.5 / 2)
    with pytest.raises(ValueError, match="same scenes"):
        paired([1, 0], [1])
    n = 300
    sft = [1] * 150 + [0] * 150
    sopd = [1] * 150 + [1] * 18 + [0] * 132  # right wherever SFT-only is, and on 18 more: +0.06
    results = {name: {"accuracy": sum(c) / n, "n": n, "correct": c} for name, c in
               (("teacher", [1] * 200 + [0] * 100), ("warm", [1] * 140 + [0] * 160), ("sft", sft), ("sopd", sopd))}
    lines = verdict(results)
    assert lines[2].endswith("SOPD ahead"), lines[2]  # paired: 18 discordant scenes, +4.3 SE
    results["sopd"]["correct"] = [0] * 9 + [1] * 141 + [1] * 15 + [0] * 135  # +0.02 over 24 discordant: 1.2 SE
    results["sopd"]["accuracy"] = 156 / n
    assert "a tie" in verdict(results)[2] and "+1.2 SE" in verdict(results)[2]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes")
    synthesize(out, n=40, seed=3, size=64, balance="uniform", unlabelled=6)
    return out


def test_sft_teaches_the_tiny_qwen3_vl_teacher(tiny_teacher, scenes, tmp_path):
    """Teacher stage 1: its held-out loss on the task falls well below where it started."""
    cfg = TrainConfig(model=str(tiny_teacher), data=str(scenes / "train.jsonl"), out=str(tmp_path / "t"), method="sft",
                      eval_data=str(scenes / "test.jsonl"), max_steps=30, batch_size=4, lr=3e-3, warmup=0.05,
                      save_every=0, progress=False).validate()
    assert train(cfg) == 0
    evals = [r["eval_loss"] for r in read_jsonl(tmp_path / "t" / "metrics.jsonl") if r["kind"] == "eval"]
    assert len(evals) == 2 and evals[1] < 0.25 * evals[0], evals


def test_distillation_on_unlabelled_prompts_only(tiny_student, teacher, scenes, tmp_path):
    """Records without an assistant turn: rollouts, teacher scores and the masked loss, no SFT term."""
    cfg = TrainConfig(model=str(tiny_student), teacher=teacher.url, data=str(scenes / "unlabelled.jsonl"),
                      out=str(tmp_path / "s"), method="sopd", max_steps=3, batch_size=2, samples_per_prompt=2,
                      max_new_tokens=12, lr=1e-3, save_every=0, progress=False).validate()
    assert train(cfg) == 0
    rows = [r for r in read_jsonl(tmp_path / "s" / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert all(r["sft_loss"] is None and r["n_tokens"] > 0 and r["loss"] >= 0 for r in rows)
    assert any(r["n_selected"] > 0 for r in rows)


def test_mean_selected_counts_only_the_steps_that_sampled(tmp_path):
    """With --on-policy-fraction < 1 a step on references keeps every position (selected 1.0):
    the demo's "SOPD selected X% of its own samples" averages the sampling steps only."""
    rows = [{"kind": "train", "step": 1, "selected_frac": 1.0, "sampled_frac": 0.0},
            {"kind": "train", "step": 2, "selected_frac": 0.2, "sampled_frac": 1.0},
            {"kind": "train", "step": 3, "selected_frac": 0.3, "sampled_frac": 0.5},
            {"kind": "eval", "step": 3, "task_accuracy": 0.5}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert stages.mean_selected(tmp_path) == pytest.approx(0.25)
    (tmp_path / "metrics.jsonl").write_text(json.dumps(rows[0]) + "\n")
    assert stages.mean_selected(tmp_path) is None

"""`--report-to`: a real short training read back with TensorBoard's own reader, the resume purge,
the start-up refusal of a tracker that is not installed, and of a tracker that does not exist."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
from student_fixtures import REPO, data_dir, train_records  # noqa: F401 (fixtures)

from student_worker.config import ConfigError, TrainConfig
from student_worker.metrics import read_jsonl
from student_worker.tracking import NOT_TRACKED, TRACKER_NAMES, Trackers
from student_worker.train import EXIT_USAGE, main


def _scalars(folder) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of a run folder, as TensorBoard's own reader shows it (purges applied)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    found = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    return {tag: events for tag, events in found.items() if events}  # a purge leaves a tag, empty


def test_tensorboard_holds_every_figure_of_metrics_jsonl(tiny_student, data_dir, tmp_path):  # noqa: F811
    pytest.importorskip("tensorboard", reason="the tensorboard extra (pip install -e '.[dev]')")
    out = tmp_path / "run"
    code = main(["--model", str(tiny_student), "--data", str(data_dir / "train.jsonl"), "--out", str(out),
                 "--eval-data", str(data_dir / "heldout.jsonl"), "--method", "sft", "--max-steps", "2",
                 "--batch-size", "2", "--lr", "1e-3", "--no-progress", "--report-to", "tensorboard", "--run-name", "smoke"])
    assert code == 0
    rows = read_jsonl(out / "metrics.jsonl")
    assert [(r["kind"], r["step"]) for r in rows] == [("eval", 0), ("train", 1), ("train", 2), ("eval", 2)]
    # every key a row holds is either a figure with a tracker name or one of the row's non-figures
    assert {k for r in rows for k in r} <= TRACKER_NAMES.keys() | NOT_TRACKED
    scalars = _scalars(out / "tensorboard" / "smoke")
    assert {"train/loss", "train/selected_frac", "train/lr", "train/grad_norm", "train/tokens_per_s", "train/n_tokens",
            "train/step_ms", "train/epoch", "eval/loss"} <= scalars.keys()
    assert not {"train/tau", "train/teacher_ms", "train/teacher_entropy"} & scalars.keys()  # sft: None, not logged
    # each figure at each step is the metrics.jsonl value (TensorBoard stores float32)
    expected: dict[str, list] = {}
    for r in rows:
        for key, value in r.items():
            if key in TRACKER_NAMES and value is not None and not isinstance(value, bool):
                expected.setdefault(TRACKER_NAMES[key], []).append((r["step"], np.float32(value)))
    assert scalars == expected
    assert [v for _, v in scalars["train/loss"]] == [np.float32(r["loss"]) for r in train_records(out)]


def test_the_readme_table_is_the_name_map():
    """README's metrics.jsonl key -> tracker name table, read pairwise, is exactly TRACKER_NAMES."""
    pairs = {}
    for line in (REPO / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[1].startswith(("`train/", "`eval/")):
            keys, names = ([n.strip(" `") for n in cell.split(",")] for cell in cells[:2])
            assert len(keys) == len(names), line
            pairs.update(zip(keys, names))
    assert pairs == TRACKER_NAMES


def test_resume_purges_the_events_past_the_resumed_step(tmp_path):
    """A killed run logged steps 1-3 after its checkpoint of step 1: the resumed run's steps replace
    them, as metrics.jsonl is cut back; held-out task figures go under eval/; a new run replaces all."""
    pytest.importorskip("tensorboard", reason="the tensorboard extra (pip install -e '.[dev]')")
    cfg = TrainConfig(model="m", data="d", out=str(tmp_path / "r"), method="sft", report_to=["tensorboard"]).validate()
    first = Trackers(cfg, cfg.out)
    for step in (1, 2, 3):
        first.log({"kind": "train", "step": step, "loss": float(step), "tau": None, "collapse": [], "stop": False})
    first.close()
    resumed = Trackers(cfg, cfg.out, start_step=1)
    resumed.log({"kind": "train", "step": 2, "loss": 20.0})
    resumed.log({"kind": "eval", "step": 2, "eval_loss": 0.5, "task_accuracy": 0.25, "task_n": 4, "task_per_cos": None})
    resumed.close()
    scalars = _scalars(tmp_path / "r" / "tensorboard" / "r")
    assert scalars == {"train/loss": [(1, 1.0), (2, 20.0)], "eval/loss": [(2, 0.5)],
                       "eval/task_accuracy": [(2, 0.25)], "eval/task_n": [(2, 4.0)]}
    anew = Trackers(cfg, cfg.out)  # a new run into the same folder: only its own events
    anew.log({"kind": "eval", "step": 0, "eval_loss": 0.75})
    anew.close()
    assert _scalars(tmp_path / "r" / "tensorboard" / "r") == {"eval/loss": [(0, 0.75)]}


def test_wandb_and_trackio_get_the_run_name_config_and_steps(tmp_path, monkeypatch):
    """Their one API (init, log(step=), finish), exercised on a stand-in module: what we call, not
    what they do with it."""
    calls = []
    fake = types.ModuleType("trackio")
    fake.init = lambda **kw: calls.append(("init", kw["project"], kw["name"], kw["config"]["lr"]))
    fake.log = lambda figures, step: calls.append(("log", figures, step))
    fake.finish = lambda: calls.append(("finish",))
    monkeypatch.setitem(sys.modules, "trackio", fake)
    monkeypatch.setenv("TRACKIO_PROJECT", "nav")
    cfg = TrainConfig(model="m", data="d", out=str(tmp_path / "runs" / "exp7"), method="sft", lr=3e-4,
                      report_to=["trackio"]).validate()
    run = Trackers(cfg, cfg.out)
    run.log({"kind": "train", "step": 5, "loss": 1.5, "teacher_ms": None, "collapsed": False})
    run.close()
    assert calls == [("init", "nav", "exp7", 3e-4), ("log", {"train/loss": 1.5}, 5), ("finish",)]

    def refuse(**kw):  # e.g. wandb without a login
        raise RuntimeError("no api key")

    fake.init = refuse
    with pytest.raises(ConfigError, match="report_to: trackio.init failed: RuntimeError: no api key"):
        Trackers(cfg, cfg.out)


@pytest.mark.parametrize("tracker, blocked", [("wandb", ["wandb"]), ("trackio", ["trackio"]),
                                              ("tensorboard", ["tensorboard", "torch.utils.tensorboard"])])
def test_a_tracker_not_installed_stops_at_start_up(tracker, blocked, tmp_path, monkeypatch, capsys):
    """Absence simulated by a None entry in sys.modules (what `import` then refuses), so this holds
    whether or not the package is installed here. The model folder does not exist either: the
    message proves the check comes before anything is loaded."""
    for name in blocked:
        monkeypatch.setitem(sys.modules, name, None)
    out = tmp_path / "run"
    code = main(["--model", str(tmp_path / "no-model"), "--data", str(tmp_path / "no.jsonl"), "--out", str(out),
                 "--method", "sft", "--report-to", tracker, "--no-progress"])
    assert code == EXIT_USAGE
    err = capsys.readouterr().err
    assert f"pip install {tracker}" in err and "report_to" in err
    assert not out.exists()


@pytest.mark.parametrize("value", ["foo", "tensorboard,foo"])
def test_an_unknown_tracker_is_refused_with_the_choices(value, tmp_path, capsys):
    code = main(["--model", "m", "--data", "d.jsonl", "--out", str(tmp_path / "run"), "--method", "sft",
                 "--report-to", value])
    assert code == EXIT_USAGE
    assert "report_to: 'foo' is not one of none | tensorboard | wandb | trackio" in capsys.readouterr().err

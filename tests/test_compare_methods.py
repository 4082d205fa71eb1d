"""benchmarks/compare_methods.py's rows, without training: each row's `sopd student train` command
(as the script builds it, `train_stage`'s common flags included) parses into a valid TrainConfig
with the real CLI; every row has the same budget (SFT at its own searched lr); SFT trains on the
labelled set only, every row with a teacher on SOPD's data (the labels and the teacher's answers)
and, when on-policy, with SOPD's on-policy schedule, the `@unlabelled` rows on the prompts alone;
the served teacher goes to the rows that need one and name none of their own."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from student_fixtures import write_dataset

from sopd import stages
from student_worker.config import from_args
from student_worker.data import load_records, require_references
from student_worker.loss import METHODS

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compare_methods  # noqa: E402

URL = "http://127.0.0.1:9"  # the served teacher's address (nothing is sent)


def demo_files(tmp: Path) -> dict[str, Path]:
    """The files rows read, as the demo lays them out: the student's labelled set, the distillation
    folder (labelled records and unlabelled prompts) and SOPD's (the labels and the teacher's
    answers, marked as the teacher's as `sopd teacher label` writes them)."""
    write_dataset(tmp, n=2, name="student.jsonl")
    distil = tmp / "distil"
    write_dataset(distil, n=2, name="labelled.jsonl")
    prompt = json.loads((distil / "labelled.jsonl").read_text().splitlines()[0])
    prompt["messages"] = prompt["messages"][:1]  # ends with the user's turn: an unlabelled prompt
    (distil / "unlabelled.jsonl").write_text(json.dumps(prompt) + "\n")
    sopd = tmp / "sopd"
    write_dataset(sopd, n=2, name="student.jsonl")
    answered = json.loads((sopd / "student.jsonl").read_text().splitlines()[1])
    (sopd / "teacher.jsonl").write_text(json.dumps({**answered, "teacher": {"model": "teacher"}}) + "\n")
    return {"student": tmp / "student.jsonl", "distil": distil, "sopd": sopd}


def test_every_row_is_a_valid_run_with_the_same_budget_and_data_its_method_accepts(tmp_path, monkeypatch):
    from sopd.cli import build_parser

    files, commands = demo_files(tmp_path), {}
    monkeypatch.setattr(stages, "run", lambda folder, args, **_: commands.setdefault(folder.name, args))
    monkeypatch.setattr(stages, "model_of", lambda folder: folder)
    monkeypatch.setattr(sys, "argv", ["sopd", "student", "train"])  # the CLI registers the trainer's flags when named
    cfg = compare_methods.DemoConfig()  # main()'s budget: the demo's
    parser, configs = build_parser(), {}
    for _, name, flags in compare_methods.ROWS:
        folder = compare_methods.train_row(cfg, tmp_path / "work", files, tmp_path / "warm", flags, 0, URL)
        configs[flags] = from_args(parser.parse_args(commands[folder.name])).validate()
    assert {"--method skd", "--method opsd --teacher self"} <= set(configs), sorted(configs)
    assert len({(c.max_steps, c.batch_size, c.max_new_tokens, c.seed) for c in configs.values()}) == 1
    assert {c.max_steps for c in configs.values()} == {cfg.steps}
    on_policy = [c for c in configs.values() if c.on_policy]
    assert len({c.samples_per_prompt for c in on_policy}) == 1, {c.method: c.samples_per_prompt for c in on_policy}
    for flags, c in configs.items():
        method, records = METHODS[c.method], load_records(c.data)
        assert c.lr == (cfg.lr if method.needs_teacher else cfg.sft_lr), (flags, c.lr)
        if flags.startswith(compare_methods.UNLABELLED):
            assert all(r.reference is None for r in records), flags
        elif not method.needs_teacher:  # SFT-only: the student's labels and nothing else
            require_references(records, flags)
            assert not any(r.teacher_label for r in records), flags
        else:  # SOPD's data: the labels and the teacher's answers, every record with a reference
            require_references(records, flags)
            assert any(r.teacher_label for r in records) and not all(r.teacher_label for r in records), flags
        if method.on_policy and not flags.startswith(compare_methods.UNLABELLED):
            assert (c.on_policy_fraction, c.on_policy_draw) == (cfg.on_policy_fraction, cfg.on_policy_draw), flags
        wanted = "self" if "--teacher self" in flags else URL if method.needs_teacher else None
        assert c.teacher == wanted, (flags, c.teacher)


def test_the_fresh_split_adds_a_column_with_each_rows_own_runs():
    """--fresh-test: the tables get one more column, each row's mean ± sd of its runs' accuracy on
    the fresh split (the reference rows' own), saying how many seeds it holds when not all were
    scored there; without it the tables are as before."""
    base = {"macro_f1": 0.4, "per_cos": 0.6, "rea_cos": 0.7, "unparseable": 0, "n": 300, "selected": None, "seconds": 10}
    results = {"--method sft|0": {**base, "accuracy": 0.40, "fresh_accuracy": 0.50},
               "--method sft|1": {**base, "accuracy": 0.42, "fresh_accuracy": 0.54},
               "--method kd|0": {**base, "accuracy": 0.55}}
    reference = {"teacher": {**base, "accuracy": 0.61}, "warm": {**base, "accuracy": 0.43}}
    fresh = {"teacher": {**base, "accuracy": 0.65}, "warm": {**base, "accuracy": 0.44}}

    def row(text: str, name: str) -> list[str]:
        line = next(ln for ln in text.splitlines() if ln.startswith(f"| {name} |"))
        return [c.strip() for c in line.strip("|").split("|")]

    plain, with_fresh = compare_methods.tables(results, reference), compare_methods.tables(results, reference, fresh)
    header = next(ln for ln in with_fresh.splitlines() if ln.startswith("| method"))
    assert "Acc, fresh split" in header and "fresh" not in plain
    sft, kd = row(with_fresh, "SFT"), row(with_fresh, "off-policy KD (forward KL, reference answers)")
    assert sft[3] == "0.410 ± 0.014" and sft[4] == "0.520 ± 0.028"  # mean ± sample sd of (0.50, 0.54)
    assert kd[3] == "0.550" and kd[4] == "- (0 seeds)"
    assert row(with_fresh, "teacher (SFT on the labelled pool)")[3:5] == ["0.610", "0.650"]
    assert len(row(plain, "SFT")) == len(sft) - 1
    assert len(header.split("|")) == len(next(ln for ln in with_fresh.splitlines() if ln.startswith("|---")).split("|"))

"""`sopd eval`: scoring known texts, and the command end to end on a tiny model (same numbers as the API)."""

import json

import numpy as np

import pytest

from models.loading import load_model, load_processor
from student_worker.data import load_records
from student_worker.task_eval import count, evaluate, score
from task.synth import synthesize


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenes")
    synthesize(out, n=10, seed=2, size=64, balance="uniform", unlabelled=1)
    return out


def test_score_on_known_answers(scenes, sentence_encoder):
    records = load_records(scenes / "test.jsonl") + load_records(scenes / "unlabelled.jsonl")
    assert len(records) == 3
    first, second, _ = records
    wrong = next(a for a in ("Stop", "Turn Left") if a not in second.reference)
    texts = [first.reference,  # exactly the reference: right, both cosines 1
             f"Action: {wrong}.",  # wrong, and no perception or reasoning part: cosines 0
             "anything"]  # the unlabelled prompt is skipped
    result = score(records, texts, sentence_encoder)
    assert (result.n, result.skipped, result.unparseable) == (2, 1, 0)
    assert result.accuracy == 0.5
    assert result.per_cos == pytest.approx(0.5, abs=1e-5) and result.rea_cos == pytest.approx(0.5, abs=1e-5)
    assert sum(map(sum, result.confusion)) == 2
    # sums over parts (batches, ranks) give the figures of the whole
    (c1, _), (c2, _) = count(records[:1], texts[:1], sentence_encoder), count(records[1:], texts[1:], sentence_encoder)
    merged = c1.from_vector(np.add(c1.vector(), c2.vector())).result()
    for key, value in result.to_dict().items():
        assert getattr(merged, key) == (pytest.approx(value) if isinstance(value, float) else value), key
    unparsed = score(records[:2], ["no idea", first.reference], None)
    assert unparsed.unparseable == 1 and unparsed.per_cos is None and unparsed.confusion[_row(second)][-1] + unparsed.confusion[_row(first)][-1] == 1


def _row(record):
    from task.answer import ACTIONS, parse_answer

    return ACTIONS.index(parse_answer(record.reference).action)


def test_sopd_eval_prints_the_python_api_numbers(scenes, tiny_student, sentence_encoder, tmp_path, capsys):
    from sopd.cli import main

    data = scenes / "train.jsonl"
    api = evaluate(load_model(tiny_student), load_processor(tiny_student), load_records(data, limit=4),
                   max_new_tokens=8, batch_size=3, encoder=sentence_encoder, progress=False)
    assert api.n == 4 and 0 <= api.accuracy <= 1 and api.per_cos is not None
    assert sum(map(sum, api.confusion)) == 4 and api.unparseable == sum(row[-1] for row in api.confusion)
    code = main(["eval", "--model", str(tiny_student), "--data", str(data), "--limit", "4", "--max-new-tokens", "8",
                 "--batch-size", "3", "--json", "--out", str(tmp_path / "ev"), "--no-progress"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed.keys() == api.to_dict().keys()
    for key, value in api.to_dict().items():
        assert printed[key] == (pytest.approx(value, abs=1e-6) if isinstance(value, float) else value), key
    assert json.loads((tmp_path / "ev" / "eval.json").read_text()) == printed
    written = [json.loads(line) for line in (tmp_path / "ev" / "answers.jsonl").read_text().splitlines()]
    assert written == api.answers  # the same greedy texts, so the same figures
    assert (tmp_path / "ev" / "confusion.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "ev" / "confusion.txt").read_text().startswith("gold \\ pred")


def test_training_logs_the_task_figures_of_sopd_eval(scenes, tiny_student, sentence_encoder, tmp_path):
    """`--answer-format navigation`: every evaluation row holds the task figures, and the last
    one equals `sopd eval`'s numbers on the final checkpoint (greedy answers are deterministic)."""
    from student_worker import checkpoint
    from student_worker.config import TrainConfig
    from student_worker.metrics import read_jsonl
    from student_worker.train import train

    out = tmp_path / "run"
    cfg = TrainConfig(model=str(tiny_student), data=str(scenes / "train.jsonl"), out=str(out), method="sft",
                      eval_data=str(scenes / "test.jsonl"), answer_format="navigation", max_steps=2, batch_size=2,
                      max_new_tokens=8, lr=1e-3, progress=False).validate()
    assert train(cfg) == 0
    evals = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [0, 2]
    final = checkpoint.resolve(out) / "model"
    api = evaluate(load_model(final), load_processor(final), load_records(scenes / "test.jsonl"), max_new_tokens=8,
                   batch_size=2, encoder=sentence_encoder, progress=False)
    last = evals[-1]
    assert last["task_n"] == api.n == 2
    assert last["task_accuracy"] == api.accuracy and last["task_unparseable"] == api.unparseable
    assert last["task_per_cos"] == pytest.approx(api.per_cos, abs=1e-5)

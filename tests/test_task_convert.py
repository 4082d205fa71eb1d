"""Converters on SNEI-, MUSON- and chat-style fixtures written here, each bad record kind, the split."""

import json
import re
from pathlib import Path

import pytest
from PIL import Image

from student_worker.data import load_records
from task.answer import QUESTION, parse_answer
from task.convert import ConvertError, convert, load_field_map, split_indices

SNEI_QUESTIONS = ["<image>\nWhat do you perceive from the image?", "What do you predict these humans will do next?",
                  "Why do you think that?", "What should the robot do?", "Explain your decision."]


def _image(path: Path, colour=(200, 30, 30)) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (32, 24), colour).save(path)
    return path.name


def _snei(i: int, action_text: str = "The robot should move forward and slightly to the right.", **over) -> dict:
    answers = [f"Two people walk on the left ({i}).", "They will keep walking.", "The left is busy.", action_text,
               "Keeping right leaves them space."]
    conv = []
    for q, a in zip(SNEI_QUESTIONS, answers):
        conv += [{"from": "human", "value": q}, {"from": "gpt", "value": a}]
    return {"id": f"snei_{i}", "image": f"img_{i}.png", "conversations": conv, **over}


def _write_snei(tmp_path: Path, records: list[dict], images=None) -> Path:
    for r in records:
        if isinstance(r.get("image"), str) and (images is None or r["image"] in images):
            _image(tmp_path / "data" / r["image"])
    path = tmp_path / "data" / "snei.json"
    path.write_text(json.dumps(records))
    return path


def test_snei_five_part_records_load_with_the_trainer_reader(tmp_path):
    src = _write_snei(tmp_path, [_snei(i) for i in range(10)])
    out = tmp_path / "out"
    report = convert("snei", src, out)
    assert (report["records"], report["written"], report["train"], report["test"], report["skipped"]) == (10, 10, 8, 2, 0)
    records = load_records(out / "train.jsonl") + load_records(out / "test.jsonl")
    assert len(records) == 10
    r = records[0]
    assert r.prompt[0]["content"] == [{"type": "image"}, {"type": "text", "text": QUESTION}]
    assert r.images[0].parent == (tmp_path / "data").resolve() and r.images[0].name.startswith("img_")
    parsed = parse_answer(r.reference)
    assert parsed.action == "Move Forward Right" and not parsed.problems
    assert parsed.part("prediction") == "They will keep walking."
    line = json.loads((out / "train.jsonl").read_text().splitlines()[0])
    assert line["images"][0].startswith("../data/img_")  # relative to OUT, not copied
    assert line["action"] == "Move Forward Right"


def test_snei_multi_turn_keeps_the_conversation(tmp_path):
    src = _write_snei(tmp_path, [_snei(0), _snei(1)])
    convert("snei", src, tmp_path / "out", snei_mode="multi-turn", split=1.0)
    (r0, r1) = load_records(tmp_path / "out" / "train.jsonl")
    assert [m["role"] for m in r0.prompt] == ["user", "assistant"] * 4 + ["user"]
    assert r0.prompt[0]["content"] == [{"type": "image"}, {"type": "text", "text": "What do you perceive from the image?"}]
    assert r0.prompt[6]["content"] == [{"type": "text", "text": "What should the robot do?"}]
    assert r0.reference == "Keeping right leaves them space."  # the last answer, as it is
    assert (tmp_path / "out" / "test.jsonl").read_text() == ""


def _muson_fixture(tmp_path: Path, n: int = 5) -> Path:
    root = tmp_path / "muson"
    anns = []
    for i in range(n):
        _image(root / "frames" / f"f{i}.png")
        anns.append({"Image_Path": f"frames/f{i}.png", "Sample": {"Perception": f"a wall ({i})", "Prediction": "nobody moves",
                     "Reasoning": "the way is closed", "Decision": ["TL", "Turn Right", "stop", "MF", "MFL"][i % 5],
                     "Explanation": "turning avoids the wall"}})
    path = tmp_path / "ann.json"
    path.write_text(json.dumps({"annotations": anns}))
    return path


def test_muson_with_a_yaml_field_map_and_flags(tmp_path):
    path = _muson_fixture(tmp_path)
    (tmp_path / "map.yaml").write_text("image: Image_Path\nperception: Sample.Perception\nprediction: sample.prediction\n"
                                       "reasoning: Sample.Reasoning\naction: Sample.Decision\n")
    fields = load_field_map(tmp_path / "map.yaml", ["explanation=Sample.Explanation"])
    report = convert("muson", path, tmp_path / "out", images_root=tmp_path / "muson", fields=fields, split=0.6, seed=3)
    assert (report["train"], report["test"]) == (3, 2)
    records = load_records(tmp_path / "out" / "train.jsonl") + load_records(tmp_path / "out" / "test.jsonl")
    actions = sorted(parse_answer(r.reference).action for r in records)
    assert actions == sorted(["Turn Left", "Turn Right", "Stop", "Move Forward", "Move Forward Left"])
    ids = [json.loads(line)["id"] for f in ("train", "test") for line in (tmp_path / "out" / f"{f}.jsonl").read_text().splitlines()]
    assert sorted(ids) == [f"f{i}" for i in range(5)]  # no id field: the image name is the id
    with pytest.raises(ValueError, match="unknown field 'colour'"):
        load_field_map(None, ["colour=Colour"])


def test_chat_passthrough_and_unlabelled_prompts(tmp_path):
    _image(tmp_path / "in" / "a.png")
    records = [{"messages": [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "go?"}]},
                             {"role": "assistant", "content": "Action: MFR."}], "images": ["a.png"]},
               {"id": "u1", "messages": [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "go?"}]}],
                "images": ["a.png"]}]
    (tmp_path / "in" / "chat.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    convert("chat", tmp_path / "in" / "chat.jsonl", tmp_path / "out", split=1.0)
    labelled, unlabelled = load_records(tmp_path / "out" / "train.jsonl")
    assert labelled.reference == "Action: MFR." and unlabelled.reference is None
    assert labelled.images == unlabelled.images == ((tmp_path / "in" / "a.png").resolve(),)
    assert json.loads((tmp_path / "out" / "train.jsonl").read_text().splitlines()[0])["action"] == "Move Forward Right"


BAD = {
    "missing image": (lambda tmp: _snei(1, image="gone.png"), "'image': image not found"),
    "unreadable image": (lambda tmp: (tmp / "data" / "junk.png").write_bytes(b"not a png") and _snei(1, image="junk.png"),
                         "'image': unreadable image"),
    "unknown action": (lambda tmp: _snei(1, action_text="Dance with them."), "unknown action 'Dance with them.'"),
    "empty part": (lambda tmp: _snei(1) | {"conversations": _snei(1)["conversations"][:3] + [{"from": "gpt", "value": " "}]
                                          + _snei(1)["conversations"][4:]}, "field 'conversations[3].value': empty"),
    "duplicate id": (lambda tmp: _snei(0), "field 'id': duplicate id"),
}


@pytest.mark.parametrize("kind", list(BAD))
def test_each_bad_record_stops_naming_record_and_field_or_is_skipped_and_listed(tmp_path, kind):
    make, message = BAD[kind]
    (tmp_path / "data").mkdir()
    _image(tmp_path / "data" / "img_0.png")
    _image(tmp_path / "data" / "img_1.png")
    records = [_snei(0), make(tmp_path), _snei(2)]
    _image(tmp_path / "data" / "img_2.png")
    src = tmp_path / "data" / "snei.json"
    src.write_text(json.dumps(records))
    with pytest.raises(ConvertError, match=re.escape(message)) as err:
        convert("snei", src, tmp_path / "out")
    assert str(err.value).startswith("record 1 (id ")
    report = convert("snei", src, tmp_path / "out", skip_bad=True)
    assert (report["written"], report["skipped"]) == (2, 1)
    assert report["bad"] == [err.value.to_dict()] and report["bad"][0]["record"] == 1
    assert json.loads((tmp_path / "out" / "report.json").read_text())["bad"] == report["bad"]


def test_the_split_is_seeded_and_disjoint(tmp_path):
    train, test = split_indices(50, 0.8, seed=7)
    assert (len(train), len(test)) == (40, 10) and not set(train) & set(test) and set(train) | set(test) == set(range(50))
    assert split_indices(50, 0.8, seed=7) == (train, test)
    assert split_indices(50, 0.8, seed=8) != (train, test)
    src = _write_snei(tmp_path, [_snei(i) for i in range(20)])
    convert("snei", src, tmp_path / "a", seed=1)
    convert("snei", src, tmp_path / "b", seed=1)
    ids = lambda out, f: {json.loads(x)["id"] for x in (out / f).read_text().splitlines()}  # noqa: E731
    assert (tmp_path / "a" / "train.jsonl").read_bytes() == (tmp_path / "b" / "train.jsonl").read_bytes()
    assert not ids(tmp_path / "a", "train.jsonl") & ids(tmp_path / "a", "test.jsonl")


def test_sopd_data_convert_cli_reports_a_bad_record(tmp_path, capsys):
    from sopd.cli import main

    src = _write_snei(tmp_path, [_snei(0), _snei(0)])
    assert main(["data", "convert", "--format", "snei", "--input", str(src), "--out", str(tmp_path / "out")]) == 2
    assert "record 1 (id 'snei_0'): field 'id': duplicate id" in capsys.readouterr().out
    assert main(["data", "convert", "--format", "snei", "--input", str(src), "--out", str(tmp_path / "out"), "--skip-bad"]) == 0
    assert "1 of 2 records" in capsys.readouterr().out

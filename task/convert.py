"""`sopd data convert`: SNEI, MUSON or chat records -> the chat JSONL the trainer reads.

Output (in OUT): `train.jsonl` and `test.jsonl`, a seeded split (8:2 by default, as the paper),
one record per line,

    {"id": "...", "messages": [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": QUESTION}]},
                               {"role": "assistant", "content": "Perception: ...\\nAction: Stop.\\n..."}],
     "images": ["../data/img_001.png"], "action": "Stop"}

with image paths relative to OUT (the images are not copied), and `report.json` (counts, and
every bad record skipped). A bad record (missing or unreadable image, unknown action, empty part,
duplicate id) stops the conversion with a message naming the record and the field; with
`skip_bad` it is counted and listed in the report instead. Nothing is dropped silently.

Inputs (README.md, "Bring your own data", has an example of each):
- `snei`: a JSON list of LLaVA-style records `{"id", "image", "conversations": [{"from": "human"|"gpt",
  "value"}]}`, five question/answer pairs per image. `snei_mode="five-part"` writes one record per
  image whose answer is the five parts (the action as its MUSON name); `"multi-turn"` keeps the
  conversation as it is (the last answer is the reference).
- `muson`: one annotation JSON (a list, `{"annotations": [...]}`, an id -> record object, or JSONL)
  with per-image fields for the image and the five parts; names set by a field map (DEFAULT_FIELDS).
- `chat`: records already in the output format (validated, image paths rewritten).
"""

from __future__ import annotations

import argparse
import json
import os
import random
from dataclasses import dataclass, field
from pathlib import Path

from PIL import Image

from task.answer import ACTIONS, PARTS, QUESTION, Answer, find_actions, format_answer, normalise_action, parse_answer

FORMATS = ("snei", "muson", "chat")
SNEI_MODES = ("five-part", "multi-turn")
# MUSON's released field names are not known here: each field is looked up under these names
# (case-insensitive; a dotted name reads a nested object). A field map overrides them.
DEFAULT_FIELDS = {
    "id": ("id", "sample_id", "image_id"),
    "image": ("image", "image_path", "img", "file_name", "filename"),
    "perception": ("perception",),
    "prediction": ("prediction",),
    "reasoning": ("reasoning", "reason"),
    "action": ("action", "decision"),
    "explanation": ("explanation",),
}
# SNEI's five questions, recognised by a keyword each (the text varies a little between releases).
SNEI_QUESTIONS = {"perception": "perceive", "prediction": "predict", "reasoning": "why",
                  "action": "should the robot do", "explanation": "explain"}


class ConvertError(ValueError):
    """A bad record: the message names the record, the field and what is wrong."""

    def __init__(self, record: int, rid, field: str, problem: str):
        self.record, self.rid, self.field, self.problem = record, rid, field, problem
        super().__init__(f"record {record} (id {rid!r}): field {field!r}: {problem}")

    def to_dict(self) -> dict:
        return {"record": self.record, "id": self.rid, "field": self.field, "problem": self.problem}


def read_action(text: str) -> str | None:
    """The action a label or a sentence names: an exact label, else the only action it mentions."""
    exact = normalise_action(text)
    if exact is not None:
        return exact
    named = set(find_actions(text))
    return named.pop() if len(named) == 1 else None


def chat_record(rid: str, image: str, question: str, answer: str | None, action: str | None) -> dict:
    """One output record; `answer` None makes an unlabelled prompt (no assistant turn)."""
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": question}]}]
    if answer is not None:
        messages.append({"role": "assistant", "content": answer})
    record = {"id": rid, "messages": messages, "images": [image]}
    if action is not None:
        record["action"] = action
    return record


def split_indices(n: int, split: float, seed: int) -> tuple[list[int], list[int]]:
    """A seeded, disjoint (train, test) partition of range(n); train gets round(n * split)."""
    if not 0 < split <= 1:
        raise ValueError(f"split {split}: the train fraction must be in (0, 1]")
    order = list(range(n))
    random.Random(f"split:{seed}").shuffle(order)
    k = round(n * split)
    return sorted(order[:k]), sorted(order[k:])


def write_split(records: list[dict], out: Path, split: float = 0.8, seed: int = 0) -> dict:
    """OUT/train.jsonl and OUT/test.jsonl; returns their sizes."""
    train, test = split_indices(len(records), split, seed)
    for name, idx in (("train", train), ("test", test)):
        with (out / f"{name}.jsonl").open("w", encoding="utf-8") as fh:
            fh.writelines(json.dumps(records[i], ensure_ascii=False) + "\n" for i in idx)
    return {"train": len(train), "test": len(test)}


# ---------------------------------------------------------------------------------------------
# Reading each input format
# ---------------------------------------------------------------------------------------------


@dataclass
class _Context:
    out: Path
    images_root: Path  # relative image paths start here
    seen: set = field(default_factory=set)

    def image(self, i: int, rid, value, name: str = "image") -> str:
        """The image path relative to OUT, after checking the file opens as a picture."""
        if not isinstance(value, str) or not value:
            raise ConvertError(i, rid, name, "missing (a path to the image file)")
        path = Path(value) if Path(value).is_absolute() else self.images_root / value
        if not path.is_file():
            raise ConvertError(i, rid, name, f"image not found: {path}")
        try:
            with Image.open(path) as img:
                img.verify()
        except Exception as e:  # PIL raises many kinds; all mean "not a picture we can read"
            raise ConvertError(i, rid, name, f"unreadable image {path}: {e}") from None
        return os.path.relpath(path.resolve(), self.out.resolve())

    def new_id(self, i: int, rid) -> str:
        if rid is None or rid == "":
            raise ConvertError(i, rid, "id", "missing")
        if str(rid) in self.seen:
            raise ConvertError(i, rid, "id", "duplicate id (an id names one image)")
        self.seen.add(str(rid))
        return str(rid)


def _text(i: int, rid, name: str, value) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ConvertError(i, rid, name, "empty" if isinstance(value, str) else "missing" if value is None else
                           f"expected text, got {type(value).__name__}")
    return value.strip()


def _action(i: int, rid, name: str, text: str) -> str:
    action = read_action(text)
    if action is None:
        raise ConvertError(i, rid, name, f"unknown action {text[:80]!r}: expected one of {', '.join(ACTIONS)}")
    return action


def _load_json_records(path: Path) -> list:
    text = path.read_text(encoding="utf-8")
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        try:  # JSONL
            return [json.loads(line) for line in text.splitlines() if line.strip()]
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: neither JSON nor JSONL: {e}") from None
    if isinstance(data, dict):
        if isinstance(data.get("annotations"), list):
            return data["annotations"]
        # an id -> record object: the key is the id unless the record has one
        return [{"id": k, **v} if isinstance(v, dict) else v for k, v in data.items()]
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of records, got {type(data).__name__}")
    return data


def _snei(i: int, rec, ctx: _Context, mode: str) -> dict:
    if not isinstance(rec, dict):
        raise ConvertError(i, None, "record", f"expected an object, got {type(rec).__name__}")
    rid = ctx.new_id(i, rec.get("id"))
    image = ctx.image(i, rid, rec.get("image"))
    turns = rec.get("conversations")
    if not isinstance(turns, list) or len(turns) < 2 or len(turns) % 2:
        raise ConvertError(i, rid, "conversations", "expected human/gpt pairs")
    pairs = []
    for t in range(0, len(turns), 2):
        q, a = turns[t], turns[t + 1]
        if not (isinstance(q, dict) and q.get("from") == "human" and isinstance(a, dict) and a.get("from") == "gpt"):
            raise ConvertError(i, rid, f"conversations[{t}]", "turns alternate from 'human' then 'gpt'")
        pairs.append((_text(i, rid, f"conversations[{t}].value", q.get("value")),
                      _text(i, rid, f"conversations[{t + 1}].value", a.get("value"))))
    # Which answer is which part: by the question's keyword, else by position (five pairs).
    by_part = {}
    for t, (q, a) in enumerate(pairs):
        part = next((p for p, key in SNEI_QUESTIONS.items() if key in q.lower() and p not in by_part), None)
        if part is None and len(pairs) == len(PARTS):
            part = PARTS[t] if PARTS[t] not in by_part else None
        if part is not None:
            by_part[part] = (t, a)
    missing = [p for p in PARTS if p not in by_part]
    if missing:
        raise ConvertError(i, rid, "conversations", f"no answer for the {', '.join(missing)} question(s)")
    t_action, action_text = by_part["action"]
    action = _action(i, rid, f"conversations[{2 * t_action + 1}].value", action_text)
    if mode == "multi-turn":
        messages = []
        for t, (q, a) in enumerate(pairs):
            # LLaVA marks the picture with "<image>" in the first question: it becomes the image part.
            content = [{"type": "image"}, {"type": "text", "text": q.replace("<image>", "").strip()}] if t == 0 \
                else [{"type": "text", "text": q}]
            messages += [{"role": "user", "content": content}, {"role": "assistant", "content": a}]
        return {"id": rid, "messages": messages, "images": [image], "action": action}
    answer = Answer(**{p: by_part[p][1] for p in PARTS if p != "action"}, action=action)
    return chat_record(rid, image, QUESTION, format_answer(answer), action)


def _field(rec: dict, names) -> object:
    lower = {k.lower(): v for k, v in rec.items()} if isinstance(rec, dict) else {}
    for name in names:
        head, _, rest = name.lower().partition(".")
        if head in lower:
            return _field(lower[head], [rest]) if rest else lower[head]
    return None


def _muson(i: int, rec, ctx: _Context, fields: dict) -> dict:
    if not isinstance(rec, dict):
        raise ConvertError(i, None, "record", f"expected an object, got {type(rec).__name__}")
    image_value = _field(rec, fields["image"])
    rid = _field(rec, fields["id"])
    if rid is None and isinstance(image_value, str):
        rid = Path(image_value).stem  # no id field: the image's name is the id
    rid = ctx.new_id(i, rid)
    image = ctx.image(i, rid, image_value, fields["image"][0])
    texts = {p: _text(i, rid, fields[p][0], _field(rec, fields[p])) for p in PARTS}
    action = _action(i, rid, fields["action"][0], texts["action"])
    answer = Answer(**{p: texts[p] for p in PARTS if p != "action"}, action=action)
    return chat_record(rid, image, QUESTION, format_answer(answer), action)


def _chat(i: int, rec, ctx: _Context) -> dict:
    if not isinstance(rec, dict) or not isinstance(rec.get("messages"), list) or not rec["messages"]:
        raise ConvertError(i, None, "messages", "a chat record is an object with a non-empty 'messages' list")
    rid = ctx.new_id(i, rec.get("id", str(i)))
    n_images = 0
    for m, msg in enumerate(rec["messages"]):
        if not isinstance(msg, dict) or msg.get("role") not in ("system", "user", "assistant"):
            raise ConvertError(i, rid, f"messages[{m}].role", "system, user or assistant")
        content = msg.get("content")
        parts = [{"type": "text", "text": content}] if isinstance(content, str) else content
        if not isinstance(parts, list) or not parts:
            raise ConvertError(i, rid, f"messages[{m}].content", "empty")
        for part in parts:
            kind = part.get("type") if isinstance(part, dict) else None
            if kind == "image":
                n_images += 1
            elif kind != "text" or not isinstance(part.get("text"), str):
                raise ConvertError(i, rid, f"messages[{m}].content", f"parts are image or text, got {part!r}")
        if msg["role"] == "assistant" and not "".join(p.get("text", "") for p in parts).strip():
            raise ConvertError(i, rid, f"messages[{m}].content", "empty answer")
    images = rec.get("images", [])
    if not isinstance(images, list) or len(images) != n_images:
        raise ConvertError(i, rid, "images", f"{n_images} image parts need as many paths, got {images!r}")
    out = {**rec, "id": rid, "images": [ctx.image(i, rid, p, f"images[{k}]") for k, p in enumerate(images)]}
    last = rec["messages"][-1]
    if last["role"] == "assistant" and "action" not in out:
        text = last["content"] if isinstance(last["content"], str) else "".join(p.get("text", "") for p in last["content"])
        if (action := parse_answer(text).action) is not None:
            out["action"] = action
    return out


# ---------------------------------------------------------------------------------------------
# The conversion
# ---------------------------------------------------------------------------------------------


def load_field_map(path: str | Path | None, overrides: list[str] = ()) -> dict[str, tuple[str, ...]]:
    """DEFAULT_FIELDS, updated from a YAML file ({field: name}) and then from "field=name" pairs."""
    fields = dict(DEFAULT_FIELDS)
    given: dict = {}
    if path is not None:
        import yaml

        given = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(given, dict):
            raise ValueError(f"{path}: a field map is a mapping of field: name")
    for pair in overrides:
        key, sep, value = pair.partition("=")
        if not sep or not value:
            raise ValueError(f"--field {pair!r}: expected FIELD=NAME, e.g. action=Action")
        given[key] = value
    for key, value in given.items():
        if key not in DEFAULT_FIELDS:
            raise ValueError(f"unknown field {key!r} in the field map: fields are {', '.join(DEFAULT_FIELDS)}")
        fields[key] = (str(value),)
    return fields


def convert(fmt: str, input_path: str | Path, out: str | Path, *, split: float = 0.8, seed: int = 0,
            images_root: str | Path | None = None, skip_bad: bool = False, snei_mode: str = "five-part",
            fields: dict | None = None) -> dict:
    """Convert; returns the report (also written to OUT/report.json). Raises ConvertError on the
    first bad record unless `skip_bad`."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}: choose one of {FORMATS}")
    if snei_mode not in SNEI_MODES:
        raise ValueError(f"unknown SNEI mode {snei_mode!r}: choose one of {SNEI_MODES}")
    input_path, out = Path(input_path), Path(out)
    if not input_path.is_file():
        raise ValueError(f"{input_path}: no such file")
    root = Path(images_root) if images_root else input_path.parent
    ctx = _Context(out=out, images_root=root)
    fields = fields or DEFAULT_FIELDS
    read = {"snei": lambda i, r: _snei(i, r, ctx, snei_mode), "muson": lambda i, r: _muson(i, r, ctx, fields),
            "chat": lambda i, r: _chat(i, r, ctx)}[fmt]
    records, bad = [], []
    raw = _load_json_records(input_path)
    for i, rec in enumerate(raw):
        try:
            records.append(read(i, rec))
        except ConvertError as e:
            if not skip_bad:
                raise
            bad.append(e.to_dict())
    if not records:
        raise ValueError(f"{input_path}: no usable records ({len(bad)} bad)")
    out.mkdir(parents=True, exist_ok=True)
    counts = write_split(records, out, split=split, seed=seed)
    report = {"format": fmt, "input": str(input_path), "records": len(raw), "written": len(records),
              **counts, "skipped": len(bad), "bad": bad}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def _run(args: argparse.Namespace) -> int:
    try:
        fields = load_field_map(args.field_map, args.field or [])
        report = convert(args.format, args.input, args.out, split=args.split, seed=args.seed,
                         images_root=args.images_root, skip_bad=args.skip_bad, snei_mode=args.snei_mode,
                         fields=fields)
    except ConvertError as e:
        print(f"error: {e} (use --skip-bad to skip such records and list them in OUT/report.json)")
        return 2
    except ValueError as e:
        print(f"error: {e}")
        return 2
    print(f"{report['written']} of {report['records']} records -> {args.out}/train.jsonl ({report['train']}), "
          f"test.jsonl ({report['test']})" + (f"; skipped {report['skipped']} bad records, listed in "
                                               f"{args.out}/report.json" if report["skipped"] else ""))
    return 0


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register `convert` on the `sopd data` subparsers."""
    p = subparsers.add_parser("convert", help="convert SNEI, MUSON or chat records to the trainer's chat JSONL",
                              description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog="exit codes:\n  0  converted\n  2  a bad record or argument (the message says which; --skip-bad skips bad records)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--input", required=True, type=Path, help="the annotation file (JSON or JSONL)")
    p.add_argument("--out", required=True, type=Path, help="output folder: train.jsonl, test.jsonl, report.json")
    p.add_argument("--split", type=float, default=0.8, help="train fraction (default 0.8)")
    p.add_argument("--seed", type=int, default=0, help="split seed (default 0)")
    p.add_argument("--images-root", type=Path, help="folder the image paths are relative to (default: the input's folder)")
    p.add_argument("--skip-bad", action="store_true", help="skip bad records (counted and listed in report.json)")
    p.add_argument("--snei-mode", choices=SNEI_MODES, default="five-part",
                   help="five-part: one answer per image; multi-turn: the conversation as it is")
    p.add_argument("--field-map", type=Path, help="MUSON: YAML {field: name} for id, image and the five parts")
    p.add_argument("--field", action="append", metavar="FIELD=NAME", help="MUSON: one field name (repeatable)")
    p.set_defaults(func=_run)
    return p

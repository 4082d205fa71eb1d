"""Training records and their order: JSONL loading, per-epoch shuffling, sharding by rank, and a
resumable position.

A record is one chat in the format

    {"messages": [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "..."}]},
                  {"role": "assistant", "content": [{"type": "text", "text": "..."}]}],
     "images": ["relative/path.png"]}

The last assistant turn is the reference answer (used by `sft` and `kd`, and by the held-out
eval); everything before it is the prompt. A record that ends with a user turn is an unlabelled
prompt (reference None): on-policy methods need no answer, `sft` and `kd` refuse such data
(`require_references`). Image paths are relative to the JSONL file, and the
n-th `{"type": "image"}` part takes the n-th path.

Order: the global batch b of epoch e is a fixed slice of a permutation seeded by (seed, e), and
rank r takes its own contiguous part of it. So the examples a global batch holds do not depend on
the number of ranks (one process with batch 4 sees what two ranks with batch 2 see together), and
`(epoch, batch)` is the whole position needed to resume.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class DataError(ValueError):
    """A record is malformed; the message names the file and line."""


@dataclass(frozen=True)
class Record:
    """One training example: the prompt turns, the reference answer, and its images."""

    index: int  # position in the dataset (stable: files in sorted order, lines in order)
    prompt: list[dict]  # messages before the last assistant turn, content as a list of parts
    reference: str | None  # text of the last assistant turn; None for an unlabelled prompt
    images: tuple[Path, ...]  # absolute paths, in the order of the image parts
    source: str = ""  # "file.jsonl:line" for error messages
    # The reference is a teacher's answer (`sopd teacher label` wrote a `teacher` field): the
    # divergence trains on it, the SFT term does not (a label is what the task's people wrote).
    teacher_label: bool = False


def _parts(content, where: str) -> list[dict]:
    if isinstance(content, str):
        return [{"type": "text", "text": content}]
    if not isinstance(content, list):
        raise DataError(f"{where}: content must be a string or a list of parts")
    for part in content:
        kind = part.get("type") if isinstance(part, dict) else None
        if kind == "text" and isinstance(part.get("text"), str):
            continue
        if kind == "image":
            continue
        raise DataError(f"{where}: content parts are {{'type': 'image'}} or {{'type': 'text', 'text': str}}, got {part!r}")
    return [{"type": "image"} if p["type"] == "image" else {"type": "text", "text": p["text"]} for p in content]


def parse_record(obj: dict, *, base_dir: Path, index: int, source: str) -> Record:
    if not isinstance(obj, dict) or not isinstance(obj.get("messages"), list) or not obj["messages"]:
        raise DataError(f"{source}: a record is an object with a non-empty 'messages' list")
    messages = []
    for i, m in enumerate(obj["messages"]):
        where = f"{source}: messages[{i}]"
        if not isinstance(m, dict) or m.get("role") not in ("system", "user", "assistant"):
            raise DataError(f"{where}: role must be system, user or assistant")
        messages.append({"role": m["role"], "content": _parts(m.get("content"), where)})
    if messages[-1]["role"] == "user":  # an unlabelled prompt
        prompt, reference = messages, None
    elif messages[-1]["role"] != "assistant":
        raise DataError(f"{source}: the last message must be the assistant's reference answer or a user prompt")
    elif len(messages) < 2:
        raise DataError(f"{source}: a prompt turn must come before the reference answer")
    else:
        last = messages[-1]["content"]
        if any(p["type"] == "image" for p in last):
            raise DataError(f"{source}: the reference answer (last assistant turn) may not hold images")
        reference = "".join(p["text"] for p in last)
        if not reference:
            raise DataError(f"{source}: the reference answer is empty")
        prompt = messages[:-1]
    n_parts = sum(p["type"] == "image" for m in prompt for p in m["content"])
    paths = obj.get("images", [])
    if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
        raise DataError(f"{source}: 'images' must be a list of paths")
    if len(paths) != n_parts:
        raise DataError(f"{source}: {n_parts} image parts in the messages but {len(paths)} paths in 'images'")
    images = []
    for p in paths:
        path = (base_dir / p).resolve()
        if not path.is_file():
            raise DataError(f"{source}: image {p!r} not found (looked at {path}; paths are relative to the JSONL file)")
        images.append(path)
    return Record(index=index, prompt=prompt, reference=reference, images=tuple(images), source=source,
                  teacher_label=reference is not None and "teacher" in obj)


def require_references(records: list[Record], why: str) -> None:
    """Stop with the first record that has no reference answer (an unlabelled prompt)."""
    missing = [r for r in records if r.reference is None]
    if missing:
        raise DataError(f"{missing[0].source}: no reference answer (the record ends with a user turn), "
                        f"but {why}; {len(missing)} of {len(records)} records are unlabelled")


def rebase_images(record: dict, src: Path, dst: Path) -> dict:
    """RECORD, read from a file in folder SRC, as written to a file in folder DST: its relative
    image paths (which resolve against the file's folder) rewritten to resolve the same from DST."""
    images = [p if Path(p).is_absolute() else os.path.relpath(Path(src) / p, dst) for p in record.get("images", [])]
    return {**record, "images": images}


def data_files(path: str | Path) -> list[Path]:
    path = Path(path)
    if path.is_dir():
        files = sorted(path.rglob("*.jsonl"))
        if not files:
            raise DataError(f"{path}: folder holds no *.jsonl files")
        return files
    if not path.is_file():
        raise DataError(f"{path}: no such file or folder")
    return [path]


def read_objects(path: str | Path) -> Iterator[tuple[dict, Path, str]]:
    """(the JSON object, the folder its image paths are relative to, "file.jsonl:line") of every
    non-empty line of a JSONL file, or of every *.jsonl under a folder (sorted by path)."""
    for file in data_files(path):
        with file.open(encoding="utf-8") as fh:
            for line_no, line in enumerate(fh, 1):
                if not line.strip():
                    continue
                source = f"{file}:{line_no}"
                try:
                    yield json.loads(line), file.parent, source
                except json.JSONDecodeError as e:
                    raise DataError(f"{source}: not valid JSON: {e}") from None


def load_records(path: str | Path, limit: int | None = None) -> list[Record]:
    """Every record of a JSONL file, or of every *.jsonl under a folder (sorted by path)."""
    records: list[Record] = []
    for obj, base_dir, source in read_objects(path):
        records.append(parse_record(obj, base_dir=base_dir, index=len(records), source=source))
        if limit is not None and len(records) >= limit:
            return records
    if not records:
        raise DataError(f"{path}: no records")
    return records


@dataclass
class DataPosition:
    """Where the next global batch comes from; saved in checkpoints."""

    epoch: int = 0
    batch: int = 0  # global batches already consumed in this epoch

    def to_dict(self) -> dict:
        return {"epoch": self.epoch, "batch": self.batch}

    @classmethod
    def from_dict(cls, d: dict) -> "DataPosition":
        return cls(epoch=int(d["epoch"]), batch=int(d["batch"]))


@dataclass
class ShardedBatches:
    """Deterministic global batches, each split across ranks; an infinite, resumable stream.

    The last incomplete global batch of an epoch is dropped, so every rank takes the same number
    of batches (DDP needs every rank in every step).
    """

    n_records: int
    batch_size: int  # per rank
    world_size: int = 1
    rank: int = 0
    seed: int = 0
    position: DataPosition = field(default_factory=DataPosition)

    def __post_init__(self):
        if self.batches_per_epoch == 0:
            raise DataError(
                f"{self.n_records} records are fewer than one global batch "
                f"(batch_size {self.batch_size} x {self.world_size} ranks); add data or lower --batch-size"
            )
        self._perm_epoch, self._perm = -1, None

    @property
    def global_batch(self) -> int:
        return self.batch_size * self.world_size

    @property
    def batches_per_epoch(self) -> int:
        return self.n_records // self.global_batch

    def permutation(self, epoch: int) -> np.ndarray:
        if self._perm_epoch != epoch:
            # A fresh generator per epoch: the order of epoch e never depends on how far an
            # earlier run got, only on (seed, e).
            self._perm = np.random.default_rng([self.seed, epoch]).permutation(self.n_records)
            self._perm_epoch = epoch
        return self._perm

    def next(self) -> tuple[int, list[int]]:
        """(epoch, this rank's record indices) of the next global batch; advances the position."""
        pos = self.position
        if pos.batch >= self.batches_per_epoch:
            pos.epoch, pos.batch = pos.epoch + 1, 0
        epoch, indices = pos.epoch, self._indices(pos.epoch, pos.batch)
        pos.batch += 1
        return epoch, indices

    def peek(self) -> list[int]:
        """This rank's record indices of the batch `next` returns next, without advancing (what
        the trainer renders ahead)."""
        pos = self.position
        wraps = pos.batch >= self.batches_per_epoch
        return self._indices(pos.epoch + 1 if wraps else pos.epoch, 0 if wraps else pos.batch)

    def _indices(self, epoch: int, batch: int) -> list[int]:
        start = batch * self.global_batch + self.rank * self.batch_size
        return self.permutation(epoch)[start : start + self.batch_size].tolist()

    def state_dict(self) -> dict:
        return self.position.to_dict()

    def load_state_dict(self, state: dict) -> None:
        self.position = DataPosition.from_dict(state)

"""What a labelling job has answered so far, kept beside its output, so a killed job continues.

`sopd teacher label` writes each answer to `<out>.partial` as it arrives, one JSON line per
prompt, and builds `<out>` from it only once every prompt has its answer. Run again with the
same arguments after a crash, a SIGKILL or a lost teacher, it reads the journal back and asks the
teacher only for the prompts that have no line yet: none is labelled twice, none is missed.

    {"journal": 1, "prompts": N, "digest": "<sha256 of every prompt's key, in order>", ...}   header
    {"index": 7, "key": "<sha256 of record 7's JSON>", "answer": {...}, ...}                   one per prompt

A line is written whole and flushed to the OS before the next answer is taken, so a killed
process loses at most the line it was writing: a torn last line (no newline, or not JSON) is cut
off when the journal is opened again. The header holds what makes an answer what it is (the
prompts, the model, the answer length): a journal made from other prompts or other arguments is
refused with a message, never mixed in (one that holds no answer yet is simply replaced). The filters (`--min-confidence`, `--require-parse`) are
applied when the output is built, so a rerun may change them and reuse every answer.

Entries may carry more than the answer (`extra`): whatever a caller stores per prompt comes back
from `done` as it was written.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

VERSION = 1


class JournalError(ValueError):
    """A journal that does not belong to this job (other prompts or arguments), or is damaged."""


def record_key(obj: dict) -> str:
    """A prompt's identity: the sha256 of its JSON object (keys sorted), whatever its `id` says."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, ensure_ascii=False).encode()).hexdigest()


def prompts_digest(keys: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()


def journal_path(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


class LabelJournal:
    """The answers of one labelling job so far (`done`: index -> entry), open for appending.

    `keys`: every prompt's `record_key`, in the data's order; `settings`: what else must match for
    an old answer to stand (model, max_new_tokens, ...), JSON-serialisable."""

    def __init__(self, out: Path, keys: Sequence[str], settings: dict):
        self.path = journal_path(out)
        self.keys = list(keys)
        self.header = {"journal": VERSION, "prompts": len(self.keys), "digest": prompts_digest(self.keys), **settings}
        self.done: dict[int, dict] = {}
        self.resumed = 0  # answers found on opening: not asked again
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            self._read()
        else:
            self.path.write_text(json.dumps(self.header) + "\n", encoding="utf-8")
        self.resumed = len(self.done)
        self._fh = self.path.open("a", encoding="utf-8")

    def _read(self) -> None:
        raw = self.path.read_bytes()
        whole = raw[: raw.rfind(b"\n") + 1]  # a torn last line (killed mid-write) is dropped
        lines = whole.decode("utf-8", errors="replace").splitlines()
        found = []
        for n, line in enumerate(lines):
            try:
                found.append(json.loads(line))
            except json.JSONDecodeError:
                if n < len(lines) - 1:
                    raise JournalError(f"{self.path}: line {n + 1} is not JSON: delete the file to start over") from None
                whole = whole[: whole.rfind(b"\n", 0, len(whole) - 1) + 1]  # the last line, cut off mid-write
        if not found:  # killed while writing the header: nothing was answered yet
            self.path.write_text(json.dumps(self.header) + "\n", encoding="utf-8")
            return
        if found[0].get("journal") != VERSION:
            raise JournalError(f"{self.path} is not a labelling journal (or an unreadable one): delete it to start over")
        header = found[0]
        differs = [k for k in sorted(set(header) | set(self.header)) if header.get(k) != self.header.get(k)]
        if differs and len(found) == 1:  # another job's header, no answer yet: nothing to keep
            self.path.write_text(json.dumps(self.header) + "\n", encoding="utf-8")
            return
        if differs:
            what = ", ".join(f"{k}: {header.get(k)!r} then, {self.header.get(k)!r} now" for k in differs if k != "digest")
            if "digest" in differs:
                what = "other prompts (the --data records differ)" + (f"; {what}" if what else "")
            raise JournalError(f"{self.path} holds the answers of another labelling job ({what}): run with the same "
                               f"--data and arguments to continue it, or delete it to start over")
        for entry in found[1:]:
            i = entry.get("index")
            if not isinstance(i, int) or not 0 <= i < len(self.keys) or entry.get("key") != self.keys[i]:
                raise JournalError(f"{self.path}: an entry for prompt {i!r} that is not in --data: delete it to start over")
            self.done.setdefault(i, entry)  # (a duplicate cannot be written: `add` refuses one)
        if len(whole) != len(raw):
            with self.path.open("r+b") as fh:
                fh.truncate(len(whole))

    def missing(self) -> list[int]:
        """The indices with no answer yet, in the data's order."""
        return [i for i in range(len(self.keys)) if i not in self.done]

    def add(self, index: int, answer: dict, **extra) -> None:
        """Keep prompt `index`'s answer (and `extra`): one whole line, flushed before returning."""
        if index in self.done:
            raise JournalError(f"prompt {index} already has an answer in {self.path}")
        entry = {"index": index, "key": self.keys[index], "answer": answer, **extra}
        self._fh.write(json.dumps(entry, ensure_ascii=False) + "\n")
        self._fh.flush()  # into the OS: a SIGKILL after this keeps the line (fsync would guard against power loss too)
        self.done[index] = entry

    def verify(self) -> None:
        """Every prompt answered exactly once, by its own key: JournalError saying which are not."""
        missing = self.missing()
        if missing or len(self.done) != len(self.keys):
            raise JournalError(f"{len(missing)} of {len(self.keys)} prompts have no answer (first: {missing[:5]})")
        wrong = [i for i, e in self.done.items() if e["key"] != self.keys[i]]
        if wrong:
            raise JournalError(f"answers for prompts {wrong[:5]} belong to other prompts")

    def entries(self) -> Iterable[dict]:
        """The entries in the data's order (after `verify`, one per prompt)."""
        return (self.done[i] for i in sorted(self.done))

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def remove(self) -> None:
        """Close and delete the journal (the output is written, or nothing was answered)."""
        self.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> "LabelJournal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def verify_output(out: Path, expected_ids: Sequence, expected_count: int) -> None:
    """Read `out` back: JournalError unless it holds `expected_count` records whose `id` fields are
    `expected_ids` in order (None for a record without one)."""
    with out.open(encoding="utf-8") as fh:
        ids = [json.loads(line).get("id") for line in fh if line.strip()]
    if len(ids) != expected_count:
        raise JournalError(f"{out} holds {len(ids)} records, {expected_count} expected")
    if ids != list(expected_ids):
        first = next(i for i, (a, b) in enumerate(zip(ids, expected_ids)) if a != b)
        raise JournalError(f"{out}: record {first} has id {ids[first]!r}, {list(expected_ids)[first]!r} expected")

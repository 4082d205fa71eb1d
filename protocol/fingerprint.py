"""Tokenizer fingerprint and the compatibility report between a student's and a teacher's vocabulary.

Answers cross the wire as student token ids, so the teacher must read every id as the same token.
The fingerprint is a hash of the token->id map and the special tokens: equal fingerprints mean
identical tokenizers. When they differ, `compare` says how: a teacher vocabulary that contains the
student's with the same ids (Qwen3 adds `<think>` to Qwen2.5's) is a *superset*; anything else is a
mismatch, with examples.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from protocol.schema import TokenizerFingerprint


def fingerprint(vocab: Mapping[str, int], special_tokens: Mapping[str, int]) -> TokenizerFingerprint:
    """vocab: token string -> id (added tokens included); special_tokens: e.g. {"eos_token": "<|im_end|>" id}."""
    h = hashlib.sha256()
    for token, idx in sorted(vocab.items(), key=lambda kv: kv[1]):
        h.update(json.dumps([idx, token], ensure_ascii=False).encode())
        h.update(b"\n")
    h.update(json.dumps(sorted(special_tokens.items())).encode())
    return TokenizerFingerprint(sha256=h.hexdigest(), n_tokens=len(vocab), special_tokens=dict(special_tokens))


@dataclass
class CompatibilityReport:
    status: Literal["identical", "superset", "mismatch"]
    n_student: int
    n_teacher: int
    missing: list[str] = field(default_factory=list)  # student tokens the teacher lacks
    conflicting: list[tuple[str, int, int]] = field(default_factory=list)  # (token, student id, teacher id)
    special_diffs: list[tuple[str, int | None, int | None]] = field(default_factory=list)
    extra_in_teacher: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "identical"

    def message(self) -> str:
        if self.status == "identical":
            return f"tokenizers identical ({self.n_student} tokens)"
        lines = [f"student tokenizer ({self.n_student} tokens) vs teacher tokenizer ({self.n_teacher} tokens): {self.status}"]
        if self.status == "superset":
            lines.append(f"  the teacher has every student token at the same id, plus {self.extra_in_teacher} more")
        if self.missing:
            lines.append(f"  {len(self.missing)} student tokens missing in the teacher, e.g. {self.missing[:5]}")
        if self.conflicting:
            ex = ", ".join(f"{t!r}: student {s} vs teacher {te}" for t, s, te in self.conflicting[:5])
            lines.append(f"  {len(self.conflicting)} tokens with different ids, e.g. {ex}")
        for name, s, t in self.special_diffs:
            lines.append(f"  special token {name}: student {s} vs teacher {t}")
        return "\n".join(lines)


def compare(
    student_vocab: Mapping[str, int],
    teacher_vocab: Mapping[str, int],
    student_special: Mapping[str, int] | None = None,
    teacher_special: Mapping[str, int] | None = None,
) -> CompatibilityReport:
    student_special, teacher_special = dict(student_special or {}), dict(teacher_special or {})
    missing, conflicting = [], []
    for token, sid in student_vocab.items():
        tid = teacher_vocab.get(token)
        if tid is None:
            missing.append(token)
        elif tid != sid:
            conflicting.append((token, sid, tid))
    # Only the specials the student relies on matter (eos ends its answers); extra teacher ones do not.
    special_diffs = [(name, sid, teacher_special.get(name)) for name, sid in sorted(student_special.items()) if teacher_special.get(name, sid) != sid]
    report = CompatibilityReport(
        status="mismatch",
        n_student=len(student_vocab),
        n_teacher=len(teacher_vocab),
        missing=sorted(missing)[:100],
        conflicting=sorted(conflicting)[:100],
        special_diffs=special_diffs,
        extra_in_teacher=len(teacher_vocab) - (len(student_vocab) - len(missing)),
    )
    if not missing and not conflicting and not special_diffs:
        report.status = "identical" if len(teacher_vocab) == len(student_vocab) else "superset"
    return report


def tokenizer_vocab(tokenizer) -> tuple[dict[str, int], dict[str, int]]:
    """(token->id with added tokens, special-token name->id) of a Hugging Face tokenizer, duck-typed."""
    vocab = dict(tokenizer.get_vocab())
    special = {}
    for name in ("bos_token", "eos_token", "pad_token", "unk_token"):
        tok = getattr(tokenizer, name, None)
        if tok is not None:
            special[name] = int(tokenizer.convert_tokens_to_ids(str(tok)))
    return vocab, special

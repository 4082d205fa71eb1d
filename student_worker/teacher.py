"""The trainer's teacher: parse `--teacher`, connect, check that it can score this student, score.

`attach` is what the recipe calls at set-up; `timed_score` is one request of a step. The teacher is
either a `protocol.client.TeacherClient` (HTTP or zenoh addresses) or, for `local:DIR`, a
`teacher_server.local.LocalTeacher` (the engine in this process) with the same interface.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from protocol.address import LOCAL_PREFIX
from protocol.auth import TokenError, read_token
from protocol.client import RetryPolicy, TeacherClient
from protocol.fingerprint import compare, fingerprint, tokenizer_vocab
from protocol.schema import ScoreReply, TeacherInfo
from student_worker.config import ConfigError, TrainConfig

SHOWN_EXTRA_IDS = 8  # a warning names at most this many teacher-only ids


class AttachError(RuntimeError):
    """The teacher cannot score this student's answers (tokenizer, vocabulary, modality, limits)."""


# ---------------------------------------------------------------------------------------------
# Address and connection
# ---------------------------------------------------------------------------------------------


def parse_teacher_address(address: str) -> tuple[str, str | list[str]]:
    """`--teacher` -> ("client", [ADDRESS, ...]) or, for `local:DIR`, ("local", DIR).

    The trainer tells its kinds of teacher apart here, and only here. The client's addresses
    (`http://host:port`, `zenoh:<endpoint>[@model]`, comma-separated) are checked by
    `TeacherClient` itself, which knows its transports.
    """
    address = address.strip()
    if address.startswith(LOCAL_PREFIX):
        folder = address[len(LOCAL_PREFIX):]
        if not Path(folder).is_dir():
            raise ConfigError(f"teacher: {address!r}: local:DIR needs the teacher's model folder; {folder!r} is not a folder")
        return "local", folder
    addresses = [a.strip() for a in address.split(",") if a.strip()]
    if any(a.startswith(LOCAL_PREFIX) for a in addresses):
        raise ConfigError(f"teacher: {address!r}: local:DIR is one teacher in this process; it cannot be mixed with other addresses")
    return "client", addresses


def connect_teacher(cfg: TrainConfig, device: torch.device):
    """The teacher the trainer talks to: a `TeacherClient` (HTTP or zenoh), or for `local:DIR` a
    `teacher_server.local.LocalTeacher` (the engine in this process, on this rank's device;
    every rank loads its own copy) with the same interface. On the CPU the local teacher scores
    on one thread with one intra-op thread: a second OpenMP team next to the student's made a
    step 2.2x as long on 2 cores (see teacher_server/local.py)."""
    kind, where = parse_teacher_address(cfg.teacher)
    if kind == "local":
        from teacher_server.local import LocalTeacher

        return LocalTeacher(where, device=str(device), threads=1 if device.type == "cpu" else None)
    try:
        token = read_token(cfg.teacher_token_file)
    except TokenError as e:
        raise ConfigError(f"teacher_token_file: {e}") from None
    return TeacherClient(where, timeout=cfg.teacher_timeout, retry=RetryPolicy(deadline_s=cfg.teacher_deadline), token=token)


# ---------------------------------------------------------------------------------------------
# The attach check
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Attachment:
    """What the attach check found: the ids the student must never sample, and one line to log
    when the teacher's tokenizer is a superset of the student's."""

    suppress: tuple[int, ...] = ()
    warning: str | None = None


def attach_check(info: TeacherInfo, get_vocab, tokenizer, *, student_rows: int, strict: bool = False,
                 full_logprobs: bool, needs_images: bool) -> Attachment:
    """Check that the teacher reads the student's token ids as the same tokens.

    get_vocab: called only on a fingerprint mismatch (fetches the teacher's `/v1/vocab`).
    A teacher tokenizer that holds every student token at the same id plus more (Qwen3 adds
    `<think>` to Qwen2.5's) is accepted with a warning, unless ``strict``; the student then never
    samples an id its tokenizer lacks. Raises AttachError with what differs and what to do.
    """
    vocab, special = tokenizer_vocab(tokenizer)
    suppress: set[int] = set()
    warning = None
    if fingerprint(vocab, special).sha256 != info.tokenizer.sha256:
        teacher = get_vocab()
        report = compare(vocab, teacher.vocab, special, teacher.special_tokens)
        if report.status == "mismatch":
            raise AttachError(f"the teacher {info.model} cannot score this student's answers:\n{report.message()}")
        if strict:
            raise AttachError(f"{report.message()}\n--strict-tokenizer refuses a teacher whose tokenizer is a superset "
                              "of the student's; leave it out to train on the tokens both sides share")
        # Every student token is in the teacher at the same id: keep answers to those tokens, so
        # the student cannot sample an unused embedding row the teacher reads as something else.
        shared = set(vocab.values())
        suppress = {i for i in range(student_rows) if i not in shared}
        warning = _superset_warning(teacher.vocab, shared)
    if full_logprobs and info.vocab_size != student_rows:
        raise AttachError(f"--full-logprobs needs equal vocabularies: teacher {info.vocab_size} rows, student {student_rows}; use --top-k")
    if info.vocab_size > student_rows:
        raise AttachError(f"the teacher's vocabulary ({info.vocab_size} rows) is larger than the student's ({student_rows}): "
                          "its top-k could name tokens the student cannot produce")
    suppress |= set(range(info.vocab_size, student_rows))  # ids the teacher would reject
    if needs_images and not info.is_vision:
        raise AttachError(f"the data has images but the teacher {info.model} ({info.model_type}) is text-only")
    return Attachment(tuple(sorted(suppress)), warning)


def _superset_warning(teacher_vocab: dict[str, int], shared: set[int]) -> str:
    extra = sorted((i, t) for t, i in teacher_vocab.items() if i not in shared)
    named = ", ".join(f"{i} {t}" for i, t in extra[:SHOWN_EXTRA_IDS]) + (", ..." if len(extra) > SHOWN_EXTRA_IDS else "")
    return (f"warning: the teacher's tokenizer has {len(extra)} id{'s' if len(extra) != 1 else ''} the student's lacks ({named}); "
            "the student never samples them (--strict-tokenizer refuses such a teacher)")


def attach(cfg: TrainConfig, device: torch.device, tokenizer, *, student_rows: int, needs_images: bool):
    """Connect to the teacher and run every check that needs it -> (teacher, info, Attachment).

    `info()` waits (retrying) while the teacher starts up. Limits are checked here, at start-up,
    so a run never fails at its first step on a request the teacher would refuse.
    """
    client = connect_teacher(cfg, device)
    try:
        info = client.info()
        attachment = attach_check(info, client.vocab, tokenizer, student_rows=student_rows, strict=cfg.strict_tokenizer,
                                  full_logprobs=cfg.full_logprobs, needs_images=needs_images)
        if cfg.top_k > info.limits.max_top_k:
            raise AttachError(f"top_k {cfg.top_k} is above the teacher's limit {info.limits.max_top_k}")
        if cfg.samples_per_prompt > info.limits.max_answers:
            raise AttachError(f"samples_per_prompt {cfg.samples_per_prompt} is above the teacher's limit of "
                              f"{info.limits.max_answers} answers per request")
    except BaseException:
        client.close()
        raise
    return client, info, attachment


# ---------------------------------------------------------------------------------------------
# One request
# ---------------------------------------------------------------------------------------------


def timed_score(client, messages, answers, images, cfg: TrainConfig) -> tuple[ScoreReply, float]:
    """One prompt's score request -> (reply, latency in ms)."""
    t0 = time.perf_counter()
    reply = client.score(messages, answers, images=images, temperature=cfg.temperature, top_k=cfg.top_k,
                         return_full_logprobs=cfg.full_logprobs,
                         # fp32 when the exact loss is asked for; fp16 (6 bytes an entry) otherwise
                         logprobs_dtype="float32" if cfg.full_logprobs else "float16")
    return reply, (time.perf_counter() - t0) * 1e3

"""The trainer's teacher: parse `--teacher`, connect, check that it can score this student, score.

`attach` is what the recipe calls at set-up; `TeacherScorer` sends a micro-batch's requests and
joins their replies (`timed_score` is one request). The teacher is either a
`protocol.client.TeacherClient` (HTTP or zenoh addresses) or, for `local:DIR`, a
`teacher_server.local.LocalTeacher` (the engine in this process) with the same interface. For
`--teacher self` (OPSD) the teacher is the student itself: `SelfScorer`, with the same
submit/join, and no service at all. A privileged method's teacher prompt (`privileged_record`: the
reference answer added) is built here, for a served teacher and the student-as-teacher alike.

How a failed join ends the step (`StepAborted.reason`), and so the run's exit code:

- "unreachable": no replica answered before `teacher_deadline` (`TeacherUnavailable`), or the
  teacher failed in a way that is not a refusal (a 5xx, busy past the client's retries): exit 3,
  resume once the teacher is back. A busy teacher (503 `overloaded`) is retried by the client,
  after its Retry-After, and never ends a step as refused;
- "refused": the teacher answered with an error it will give again (a 4xx: `invalid_answer_token`,
  `too_long`, `unauthorized`, a bad request), or replies that do not match the answers sent: exit
  2, a usage or version mismatch to fix before resuming;
- "signal": a stop signal arrived while waiting: exit 143.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
import uuid
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from protocol.address import LOCAL_PREFIX
from protocol.auth import TokenError, read_token
from protocol.client import RetryPolicy, TeacherClient
from protocol.errors import ErrorCode, SopdError
from protocol.fingerprint import compare, fingerprint, tokenizer_vocab
from protocol.schema import ScoreGroup, ScoreReply, TeacherInfo
from student_worker import distributed as dist_utils
from student_worker.config import SELF_TEACHER, ConfigError, TrainConfig
from models.distributions import entropy, tempered_logprobs
from student_worker.data import DataError, Record
from student_worker.loss import METHODS, TeacherTargets
from student_worker.metrics import StepTotals
from student_worker.rollout import MicroBatch, answer_logits, build_answer_batch, render_prompt, teacher_messages
from student_worker.teacher_store import TeacherStore

SHOWN_EXTRA_IDS = 8  # a warning names at most this many teacher-only ids
# OPSD's privileged context, after the prompt's last user turn; only the teacher's prompt has it
PRIVILEGED_CONTEXT = "\n\nA correct answer, for reference:\n{reference}\n\nNow give your own answer."


class AttachError(RuntimeError):
    """The teacher cannot score this student's answers (tokenizer, vocabulary, modality, limits)."""


class StepAborted(RuntimeError):
    """The step could not complete on some rank; `reason` is "unreachable", "refused" or "signal"
    (see the module docstring), `message` what to show for the first two."""

    def __init__(self, reason: str, message: str | None = None):
        super().__init__(message or reason)
        self.reason, self.message = reason, message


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
    try:
        return TeacherClient(where, timeout=cfg.teacher_timeout, retry=RetryPolicy(deadline_s=cfg.teacher_deadline), token=token,
                             ca_cert=cfg.ca_cert, allow_insecure=cfg.allow_insecure)
    except ValueError as e:  # a token bound for plain HTTP off this machine, an unreadable --ca-cert
        raise ConfigError(str(e)) from None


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
        if cfg.method == "skd" and cfg.skd_top_k > info.limits.max_top_k:
            raise AttachError(f"skd_top_k {cfg.skd_top_k} is above the teacher's limit {info.limits.max_top_k} (--max-top-k on serve)")
        if cfg.samples_per_prompt > info.limits.max_answers:
            raise AttachError(f"samples_per_prompt {cfg.samples_per_prompt} is above the teacher's limit of "
                              f"{info.limits.max_answers} answers per request")
    except BaseException:
        client.close()
        raise
    return client, info, attachment


def attach_store(cfg: TrainConfig, info: TeacherInfo | None, tokenizer, *, student_rows: int,
                 needs_images: bool) -> tuple[TeacherStore, Attachment | None]:
    """Open `--teacher-store` and check it belongs to this run -> (store, the attachment of a run
    without a live teacher, else None).

    Refused (AttachError naming the difference): a store of another teacher than the attached one
    (`info`: model, revision, architecture, dtype, vocabulary, tokenizer), or of another
    temperature or k than the run's; a damaged shard. Without a live teacher the checks
    `attach_check` makes on one are made on the store's header: the student's tokenizer must be
    the one the store was scored with, its vocabulary no smaller, and the data's images need a
    vision teacher."""
    from student_worker.teacher_store import StoreError

    try:
        store = TeacherStore(cfg.teacher_store)
        store.check(info=info, temperature=cfg.temperature, top_k=cfg.top_k, logprobs_dtype="float16")
    except StoreError as e:
        raise AttachError(str(e)) from None
    if info is not None:
        return store, None
    header = store.header
    vocab, special = tokenizer_vocab(tokenizer)
    mine = fingerprint(vocab, special).sha256
    if mine != header.tokenizer:
        raise AttachError(f"the teacher store {store.root} was scored with another tokenizer (the store's {header.tokenizer[:16]}, "
                          f"the student's {mine[:16]}): its ids would not be the student's tokens. Score a store with this "
                          "student's teacher, or give --teacher to train against a live one")
    if header.vocab_size > student_rows:
        raise AttachError(f"the teacher store's vocabulary ({header.vocab_size} rows) is larger than the student's ({student_rows})")
    if needs_images and not header.is_vision:
        raise AttachError(f"the data has images but the teacher store's teacher {header.model} ({header.model_type}) is text-only")
    return store, Attachment(tuple(range(header.vocab_size, student_rows)))


def store_coverage(scorer: TeacherScorer, records, tokenizer, eos_id: int) -> tuple[int, list]:
    """(references the store holds, the records with a reference whose reply it lacks)."""
    from student_worker.rollout import reference_answer

    held, missing = 0, []
    for record in records:
        if record.reference is None:
            continue
        messages, _ = scorer.messages(record)
        if scorer.store.reply(messages, [reference_answer(record, tokenizer, eos_id)]) is not None:
            held += 1
        else:
            missing.append(record)
    return held, missing


# ---------------------------------------------------------------------------------------------
# One request
# ---------------------------------------------------------------------------------------------


def timed_score(client, messages, answers, images, cfg: TrainConfig, group: ScoreGroup | None = None) -> tuple[ScoreReply, float]:
    """One prompt's score request -> (reply, latency in ms); group: its micro-batch's."""
    t0 = time.perf_counter()
    reply = client.score(messages, answers, images=images, temperature=cfg.temperature, top_k=cfg.top_k, group=group,
                         return_full_logprobs=cfg.full_logprobs,
                         # fp32 when the exact loss is asked for; fp16 (6 bytes an entry) otherwise
                         logprobs_dtype="float32" if cfg.full_logprobs else "float16")
    return reply, (time.perf_counter() - t0) * 1e3


class TeacherScorer:
    """A micro-batch's teacher requests: `submit` sends one per prompt on a thread pool, `join`
    waits for them and returns the targets. Every rank joins in step: all agree before anyone
    goes on, so a failure on one rank aborts the step on all.

    stopping: returns True once a stop signal arrived (the wait gives up, "signal").
    """

    def __init__(self, client, cfg: TrainConfig, stopping: Callable[[], bool], store: TeacherStore | None = None):
        """client: None when every reply comes from `store` (a method trained on stored references
        only): a prompt the store lacks then ends the step as refused."""
        self.client, self.cfg, self.stopping, self.store = client, cfg, stopping, store
        self.pool = ThreadPoolExecutor(max_workers=cfg.teacher_workers, thread_name_prefix="teacher")

    def messages(self, record: Record, image_bytes=()) -> tuple[list, dict[str, bytes]]:
        """What the teacher is asked about `record`: its prompt (OPSD's with the reference added)."""
        privileged = METHODS[self.cfg.method].privileged  # OPSD from a served frozen copy
        return teacher_messages(privileged_record(record) if privileged else record, image_bytes)

    def submit(self, mb: MicroBatch, records) -> None:
        """One request per prompt of `mb` (`records`: the list its prompts index), in flight, as one
        `ScoreGroup`: the teacher batches the micro-batch together. A prompt whose answers the
        store holds (a reference answer, scored before) is not sent: its reply is the stored one."""
        live = []
        for prompt, answers in zip(mb.prompts, mb.answers):
            messages, images = self.messages(records[prompt.index], prompt.image_bytes)
            stored = self.store.reply(messages, answers) if self.store is not None else None
            future: Future = Future()
            if stored is not None:
                future.set_result((stored, None))  # no latency: `join` counts it as stored
            elif self.client is None:
                future.set_exception(SopdError(ErrorCode.INVALID_REQUEST, f"{records[prompt.index].source}: the teacher store "
                                               f"{self.store.root} holds no reply to this answer, and no live teacher was given "
                                               "(--teacher): fill the store with `sopd teacher score-store`, or give --teacher"))
            else:
                live.append((len(mb.futures), messages, answers, images))
            mb.futures.append(future)
        # A group no larger than the requests the pool keeps in flight, or its last members would
        # wait on the client for the first ones, and the teacher for them.
        width = self.cfg.teacher_workers
        for i, (slot, messages, answers, images) in enumerate(live):
            if i % width == 0:
                group = ScoreGroup(id=uuid.uuid4().hex, size=min(width, len(live) - i))
            mb.futures[slot] = self.pool.submit(timed_score, self.client, messages, answers, images, self.cfg, group)

    def join(self, mb: MicroBatch, totals: StepTotals | None = None) -> TeacherTargets:
        """Wait for every reply of the micro-batch -> its targets, in answer order.

        The client retries a missing teacher by itself until `teacher_deadline`. Raises
        StepAborted on every rank when any rank's teacher was unreachable or refused, or a stop
        signal came first; any other exception is a bug and is raised as it is.
        """
        t0 = time.perf_counter()
        pending, error = set(mb.futures), None
        while pending and error is None and not self.stopping():
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_EXCEPTION)
            error = next((f.exception() for f in done if f.exception() is not None), None)
        if error is None and not pending:
            error = _length_mismatch(mb)
        unreachable = isinstance(error, SopdError) and not error.is_refusal  # TeacherUnavailable, or a busy / failed LocalTeacher
        # [unreachable, refused, stopped], the worst of every rank
        flags = dist_utils.all_reduce([float(unreachable), float(error is not None and not unreachable),
                                       float(bool(pending) and error is None)], op="max")
        if any(flags):
            for f in mb.futures:
                f.cancel()
            if error is not None and not isinstance(error, SopdError):
                raise error  # a bug, not a teacher fault: show the traceback
            if flags[0] or flags[1]:
                message = f"teacher error: {error}" if error is not None else "the teacher failed on another rank"
                raise StepAborted("unreachable" if flags[0] else "refused", message)
            raise StepAborted("signal")
        if totals is not None:
            totals.wait_ms += (time.perf_counter() - t0) * 1e3
            for f in mb.futures:
                latency = f.result()[1]
                if latency is None:  # from the store
                    totals.n_stored += 1
                else:
                    totals.teacher_ms += latency
                    totals.n_requests += 1
        return TeacherTargets.from_replies([f.result()[0] for f in mb.futures], full=self.cfg.full_logprobs)

    def vet(self, records, prompts, which: list[int], answers: list[list[list[int]]], k: int) -> list:
        """Speculative KD's check of the drafts (`speculative.Vet`): for prompts[p], p in `which`,
        one score request with its answers so far (top-k at temperature 1, the teacher's own
        distribution) -> per prompt, per answer, (top-k ids [L, k], top-k log-probs [L, k]).
        A teacher that cannot be reached or refuses ends the step as `join` would."""
        futures = []
        for p, prompt_answers in zip(which, answers):
            messages, images = teacher_messages(records[prompts[p].index], prompts[p].image_bytes)
            futures.append(self.pool.submit(self.client.score, messages, prompt_answers, images=images,
                                            temperature=1.0, top_k=k, logprobs_dtype="float16"))
        out = []
        for f in futures:
            try:
                reply = f.result()
            except SopdError as e:
                raise StepAborted("refused" if e.is_refusal else "unreachable", f"teacher error: {e}") from e
            edges = np.cumsum([0, *reply.lengths])
            out.append([(reply.topk_ids[a:b], reply.topk_logprobs[a:b]) for a, b in zip(edges[:-1], edges[1:])])
        return out

    def close(self) -> None:
        """Cancel what is queued; the client's close ends retry loops still running on the pool."""
        self.pool.shutdown(wait=False, cancel_futures=True)
        if self.client is not None:
            self.client.close()


# ---------------------------------------------------------------------------------------------
# OPSD: the privileged prompt, and the student as its own teacher
# ---------------------------------------------------------------------------------------------


def privileged_record(record: Record) -> Record:
    """The record as OPSD's teacher sees it: its reference answer appended to the last user turn
    (`PRIVILEGED_CONTEXT`); the student's own prompt never holds it."""
    if record.reference is None:
        raise DataError(f"{record.source}: no reference answer, which an OPSD teacher needs in its prompt")
    last = max(i for i, m in enumerate(record.prompt) if m["role"] == "user")
    hint = {"type": "text", "text": PRIVILEGED_CONTEXT.format(reference=record.reference)}
    prompt = [{**m, "content": [*m["content"], hint]} if i == last else m for i, m in enumerate(record.prompt)]
    return dataclasses.replace(record, prompt=prompt)


class SelfScorer:
    """`--teacher self`: the student is its own teacher (OPSD), with `TeacherScorer`'s submit/join.

    The teacher's prompt is the record's with its reference answer (`privileged_record`), rendered
    by the student's processor; its forward is the student's current weights on that prompt and
    the student's answers, under `torch.no_grad`: the targets are constants of the loss, and every
    gradient comes from the student's own forward on the plain prompt. The targets are the full
    tempered log-probs (one vocabulary: the divergence is exact, no top-k). `submit` only renders:
    `join` runs the forward after the student's (the same weights on the same device; running
    both at once gains nothing). One extra forward per micro-batch, no second model in memory.

    model: the unwrapped student (FSDP refused by the config: its shards are not whole weights).
    privileged=False: the teacher gets the student's very prompt: self-distillation on identical
    inputs, where every divergence is zero (the tests' check).
    """

    endpoints = (SELF_TEACHER,)

    def __init__(self, model, processor, cfg: TrainConfig, *, pad_id: int, device: torch.device,
                 autocast: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext, privileged: bool = True):
        self.model, self.processor, self.cfg = model, processor, cfg
        self.pad_id, self.device, self.autocast, self.privileged = pad_id, device, autocast, privileged
        self._prompts: dict[int, list] = {}  # id(micro-batch) -> the teacher's prompts, from submit to join

    def submit(self, mb: MicroBatch, records) -> None:
        self._prompts[id(mb)] = ([render_prompt(privileged_record(records[p.index]), self.processor, p.image_bytes) for p in mb.prompts]
                                 if self.privileged else list(mb.prompts))  # the student's own prompts, as rendered

    def join(self, mb: MicroBatch, totals: StepTotals | None = None) -> TeacherTargets:
        """The teacher's targets for the answers of `mb`, in answer order."""
        t0 = time.perf_counter()
        batch = build_answer_batch(self._prompts.pop(id(mb)), mb.answers, self.pad_id, self.device)
        with torch.no_grad(), self.autocast():
            logp = tempered_logprobs(answer_logits(self.model, batch), self.cfg.temperature)
        if totals is not None:
            totals.teacher_ms += (time.perf_counter() - t0) * 1e3
            totals.n_requests += len(mb.prompts)
        return TeacherTargets(logprobs=logp, entropy=entropy(logp), sampled_logprob=logp.gather(1, batch.targets[:, None])[:, 0],
                              temperature=self.cfg.temperature)

    def close(self) -> None:
        self._prompts.clear()


def check_shared(answers: list[list[list[int]]], suppress: set[int]) -> None:
    """AttachError if a sampled answer holds an id of `suppress` (one the teacher does not share):
    the sampler's suppression failed, and the teacher would read that id as another token."""
    for prompt_answers in answers:
        for ans in prompt_answers:
            bad = [t for t in ans if t in suppress]
            if bad:
                raise AttachError(f"a sampled answer holds token {bad[0]}, which the teacher does not share")


def _length_mismatch(mb: MicroBatch) -> SopdError | None:
    """A reply whose lengths differ from the answers sent: a protocol mismatch, not an outage."""
    for f, answers in zip(mb.futures, mb.answers):
        sent = [len(a) for a in answers]
        if f.result()[0].lengths != sent:
            return SopdError(ErrorCode.INVALID_REQUEST, f"teacher reply lengths {f.result()[0].lengths} do not match the answers {sent}")
    return None

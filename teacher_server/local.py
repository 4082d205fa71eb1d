"""`LocalTeacher`: the teacher engine in the caller's own process, behind the client's interface.

What it is for:

- a co-located teacher: one process (or one GPU) holds both models, as in TRL's
  `DistillationTrainer` / `GKDTrainer`, when the teacher is small enough that a service is not
  worth running (`sopd student train --teacher local:DIR`);
- benchmarks: the same teacher with and without the network (`benchmarks/step_time.py`);
- debugging: a breakpoint in `TeacherEngine.prepare` / `score` is reachable from the trainer,
  and tracebacks cross no process boundary.

It bypasses the network (no HTTP, no codec, no batcher, no retries), but **not the engine**: the
request is the very `ScoreRequest` that `protocol.client.TeacherClient` would send (built by
`make_request`, images as `ImageBlob`s only when the engine does not hold them yet), and it goes
through `TeacherEngine.prepare` and `TeacherEngine.score` exactly as on the server. So the replies
are the server's replies, and the attach check (`info()`, `vocab()`) sees the same teacher.

Differences from the HTTP path, all deliberate:

- batching without a batcher: the requests that are waiting while the engine is busy (the
  trainer sends a micro-batch's requests at once, from a thread pool), plus those that arrive
  within `max_wait_ms` of the first, go to the engine as ONE `score` call, within the engine's
  token budget (one forward of 4 prompts took half the time of 4 forwards of one, on 2 CPU
  cores); a batch that fails is retried request by request, so one bad request fails alone;
- errors are raised at once (a local engine does not come back by waiting), as `SopdError`
  with the code the server would have answered with;
- `info().limits.max_body_bytes` is None: there is no transport, hence no body limit.

CPU threads (`threads=`): when the teacher's forward runs on its own thread next to a student
that computes on the main thread, torch (OpenMP) gives each of the two threads a team of intra-op
threads. With more OpenMP threads than cores, libgomp stops spin-waiting and every parallel
region of the *student* pays a futex wake-up (OMP_WAIT_POLICY experiments agree): on 2 cores
the trainer's sampling took 2.5x as long (benchmarks/step_time.py: 530 vs 211 ms a step). `threads=1` runs the engine on one dedicated
thread with a single intra-op thread, so only the student's team exists; the trainer asks for it
when the teacher is on the CPU. Other threads keep their counts, and so does the process's
default for new threads.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from protocol.client import make_request, with_images
from protocol.errors import ErrorCode, SopdError
from protocol.schema import DetokenizeReply, ScoreReply, ScoreRequest, TeacherInfo, TokenizeReply, VocabReply
from teacher_server.engine import EngineConfig, Prepared, TeacherEngine

LOCAL_PREFIX = "local:"


def _set_threads(n: int) -> None:
    """This thread's intra-op thread count. torch.set_num_threads sets the calling thread's own
    count and the default of threads that have not computed yet; get_num_threads first, so this
    thread's lazy initialisation is over and cannot later reset it to that default."""
    torch.get_num_threads()
    torch.set_num_threads(n)


class LocalTeacher:
    """Drop-in for `TeacherClient` (`info`, `vocab`, `score`, `score_request`, `tokenize`,
    `detokenize`, `close`, `with`), backed by a `TeacherEngine` in this process.

    teacher: a model folder, an `EngineConfig`, or an already loaded `TeacherEngine` (shared, not
    owned: `close()` then leaves it alone). `engine_kw` go to `EngineConfig` (e.g. `device=`).
    threads: None = score on the calling thread with torch's thread setting; N = score on one
    dedicated thread limited to N intra-op threads (see the module docstring).
    max_wait_ms: how long the first request of a batch waits for batch-mates (as the server's
    `--max-wait-ms`). Thread-safe: one batch at a time is on the engine.
    """

    def __init__(self, teacher: str | Path | EngineConfig | TeacherEngine, *, threads: int | None = None,
                 max_wait_ms: float = 2.0, **engine_kw):
        if isinstance(teacher, TeacherEngine):
            if engine_kw:
                raise TypeError("engine options apply only when LocalTeacher loads the engine itself")
            self._engine, self._owned = teacher, False
        else:
            config = teacher if isinstance(teacher, EngineConfig) else EngineConfig(model=str(teacher), **engine_kw)
            self._engine, self._owned = TeacherEngine(config), True
        self._lock = threading.Lock()  # held by the caller whose batch is on the engine
        self._pending: list[_Pending] = []  # requests not yet taken into a batch
        self._pending_lock = threading.Lock()
        self._max_wait = max_wait_ms / 1e3
        self._name = LOCAL_PREFIX + self._engine.config.model
        self._worker: ThreadPoolExecutor | None = None
        if threads is not None:
            if threads < 1:
                raise ValueError(f"threads must be >= 1, got {threads}")
            before = torch.get_num_threads()  # (also fixes this thread's own count)
            self._worker = ThreadPoolExecutor(1, thread_name_prefix="local-teacher", initializer=_set_threads, initargs=(threads,))
            self._worker.submit(int).result()  # start the worker: its count is set now ...
            torch.set_num_threads(before)  # ... so the process default can go back (the worker keeps its own)

    @property
    def engine(self) -> TeacherEngine:
        if self._engine is None:
            raise SopdError(ErrorCode.NOT_READY, f"the local teacher {self._name} is closed")
        return self._engine

    @property
    def endpoints(self) -> list[str]:
        """As `TeacherClient.endpoints`: where the teacher is (for log lines)."""
        return [self._name]

    # ---- scoring -----------------------------------------------------------------------------

    def score(self, messages, answers, *, images: Mapping[str, bytes] | None = None, **kw) -> ScoreReply:
        """As `TeacherClient.score`: kw are `temperature`, `top_k`, `return_full_logprobs`, `logprobs_dtype`."""
        return self.score_request(make_request(messages, answers, **kw), images)

    def score_request(self, req: ScoreRequest, images: Mapping[str, bytes] | None = None) -> ScoreReply:
        mine = _Pending(req, images or {})
        with self._pending_lock:
            self._pending.append(mine)
        with self._lock:
            if not mine.done.is_set():  # no earlier caller took it into its batch: lead one
                time.sleep(self._max_wait)  # batch-mates sent at the same moment arrive meanwhile
                with self._pending_lock:
                    batch, self._pending = self._pending, []
                engine, worker = self.engine, self._worker
                if worker is None:
                    self._run(engine, batch)
                else:
                    worker.submit(self._run, engine, batch).result()
        return mine.result()

    @classmethod
    def _run(cls, engine: TeacherEngine, batch: list["_Pending"]) -> None:
        """Prepare each request (its errors are its own), then score them in batches within the
        engine's token budget; a batch that fails is scored again one request at a time."""
        try:
            prepared = []
            for item in batch:
                try:
                    prepared.append((item, cls._prepare_once_more(engine, item.request, item.images)))
                except Exception as e:  # handed to its caller, who raises it
                    item.finish(error=e)
            for group in _within_budget(prepared, engine.config.max_batch_tokens):
                try:
                    replies = engine.score([p for _, p in group])
                except Exception as e:
                    if len(group) == 1:
                        group[0][0].finish(error=e)
                        continue
                    replies = None  # one bad request must not fail its batch-mates
                for i, (item, p) in enumerate(group):
                    try:
                        item.finish(reply=replies[i] if replies is not None else engine.score([p])[0])
                    except Exception as e:
                        item.finish(error=e)
        finally:  # interrupted (KeyboardInterrupt): nobody may wait forever
            for item in batch:
                if not item.done.is_set():
                    item.finish(error=SopdError(ErrorCode.INTERNAL, "the local teacher was interrupted while scoring"))

    @classmethod
    def _prepare_once_more(cls, engine: TeacherEngine, req: ScoreRequest, images: Mapping[str, bytes]) -> Prepared:
        try:
            return cls._prepare(engine, req, images, force_images=False)
        except SopdError as e:
            # Something else scoring on a shared engine evicted an image between our check and
            # its use: send every byte once, as the client does on a 409.
            if e.code != ErrorCode.IMAGE_NOT_FOUND:
                raise
            return cls._prepare(engine, req, images, force_images=True)

    @staticmethod
    def _prepare(engine: TeacherEngine, req: ScoreRequest, images: Mapping[str, bytes], force_images: bool) -> Prepared:
        # As the HTTP client, with "what the teacher holds" read off the engine itself.
        held = {h for h in req.image_hashes() if h in engine.images}
        return engine.prepare(with_images(req, images, held=held, force=force_images))

    # ---- the other endpoints -----------------------------------------------------------------

    def info(self) -> TeacherInfo:
        return self.engine.info()  # limits.max_body_bytes stays None: no transport

    def vocab(self) -> VocabReply:
        vocab, special = self.engine.vocab()
        return VocabReply(vocab=vocab, special_tokens=special)

    def tokenize(self, text: str, add_special_tokens: bool = False) -> TokenizeReply:
        ids, tokens = self.engine.tokenize(text, add_special_tokens)
        return TokenizeReply(ids=ids, tokens=tokens)

    def detokenize(self, ids: Sequence[int]) -> DetokenizeReply:
        text, tokens = self.engine.detokenize(list(ids))
        return DetokenizeReply(text=text, tokens=tokens)

    # ---- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Drop the engine (its weights go with the last reference). Does not wait for a `score`
        in progress on another thread: that one finishes on the engine it holds; later calls
        raise NOT_READY. An engine passed in is not ours to free: it is only let go."""
        self._engine = None
        if self._worker is not None:
            self._worker.shutdown(wait=False)

    def __enter__(self) -> "LocalTeacher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Pending:
    """One caller's request waiting for its reply (set by whichever caller's batch scores it)."""

    def __init__(self, request: ScoreRequest, images: Mapping[str, bytes]):
        self.request, self.images = request, images
        self.done = threading.Event()
        self._reply: ScoreReply | None = None
        self._error: BaseException | None = None

    def finish(self, reply: ScoreReply | None = None, error: BaseException | None = None) -> None:
        self._reply, self._error = reply, error
        self.done.set()

    def result(self) -> ScoreReply:
        self.done.wait()
        if self._error is not None:
            raise self._error
        return self._reply


def _within_budget(items: list[tuple[_Pending, Prepared]], max_tokens: int) -> list[list[tuple[_Pending, Prepared]]]:
    """Consecutive groups of at most max_tokens tokens each (a request alone may fill one)."""
    groups, tokens = [], 0
    for item in items:
        if not groups or tokens + item[1].n_tokens > max_tokens:
            groups.append([])
            tokens = 0
        groups[-1].append(item)
        tokens += item[1].n_tokens
    return groups

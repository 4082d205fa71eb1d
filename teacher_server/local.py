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

- one request per forward: the server's batcher may put concurrent requests into one device
  batch; here a lock serialises `score` calls (the trainer scores from a thread pool), and each
  request is its own forward;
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
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from protocol.client import make_request, with_images
from protocol.errors import ErrorCode, SopdError
from protocol.schema import DetokenizeReply, ScoreReply, ScoreRequest, TeacherInfo, TokenizeReply, VocabReply
from teacher_server.engine import EngineConfig, TeacherEngine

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
    Thread-safe: `score` calls are serialised by one lock around prepare + forward.
    """

    def __init__(self, teacher: str | Path | EngineConfig | TeacherEngine, *, threads: int | None = None, **engine_kw):
        if isinstance(teacher, TeacherEngine):
            if engine_kw:
                raise TypeError("engine options apply only when LocalTeacher loads the engine itself")
            self._engine, self._owned = teacher, False
        else:
            config = teacher if isinstance(teacher, EngineConfig) else EngineConfig(model=str(teacher), **engine_kw)
            self._engine, self._owned = TeacherEngine(config), True
        self._lock = threading.Lock()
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
        images = images or {}
        with self._lock:
            engine, worker = self.engine, self._worker
            if worker is None:
                return self._score_once_more(engine, req, images)
            return worker.submit(self._score_once_more, engine, req, images).result()

    @classmethod
    def _score_once_more(cls, engine: TeacherEngine, req: ScoreRequest, images: Mapping[str, bytes]) -> ScoreReply:
        try:
            return cls._score(engine, req, images, force_images=False)
        except SopdError as e:
            # Something else scoring on a shared engine evicted an image between our check and
            # its use: send every byte once, as the client does on a 409.
            if e.code != ErrorCode.IMAGE_NOT_FOUND:
                raise
            return cls._score(engine, req, images, force_images=True)

    @staticmethod
    def _score(engine: TeacherEngine, req: ScoreRequest, images: Mapping[str, bytes], force_images: bool) -> ScoreReply:
        # As the HTTP client, with "what the teacher holds" read off the engine itself.
        held = {h for h in req.image_hashes() if h in engine.images}
        prepared = engine.prepare(with_images(req, images, held=held, force=force_images))
        return engine.score([prepared])[0]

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

"""`LocalTeacher`: the teacher engine in the caller's own process, behind the client's interface.

What it is for:

- a co-located teacher: one process (or one GPU) holds both models, as in TRL's
  `DistillationTrainer` / `GKDTrainer`, when the teacher is small enough that a service is not
  worth running (`sopd student train --teacher local:DIR`);
- benchmarks: the same teacher with and without the network (`benchmarks/step_time.py`);
- debugging: a breakpoint in `TeacherEngine.prepare` / `score` is reachable from the trainer,
  and tracebacks cross no process boundary.

It bypasses the network (no HTTP, no codec, no retries), but **not the service**: the request is
the very `ScoreRequest` that `protocol.client.TeacherClient` would send (built by
`make_request`, images as `ImageBlob`s only when the engine does not hold them yet), and it goes
to `TeacherService.score` (service.py), the score path of the HTTP and zenoh frontends: the same
engine, the same batcher. So the replies are the server's replies, the requests that the trainer
sends at once (a micro-batch's, from a thread pool) share one forward within the engine's token
budget (one forward of 4 prompts took half the time of 4 forwards of one, on 2 CPU cores), one
bad request fails alone, and the attach check (`info()`, `vocab()`) sees the same teacher.

Differences from the HTTP path, all deliberate:

- the service runs on an event loop of its own, on a daemon thread of this object; the calls
  block until it answers;
- errors are raised at once (a local engine does not come back by waiting), as `SopdError`
  with the code the server would have answered with;
- `info().limits.max_body_bytes` is None: there is no transport, hence no body limit.

CPU threads (`threads=`): when the teacher's forward runs on its own thread next to a student
that computes on the main thread, torch (OpenMP) gives each of the two threads a team of intra-op
threads. With more OpenMP threads than cores, libgomp stops spin-waiting and every parallel
region of the *student* pays a futex wake-up (OMP_WAIT_POLICY experiments agree): on 2 cores
the trainer's sampling took 2.5x as long (benchmarks/step_time.py: 530 vs 211 ms a step). `threads=1` renders and scores on one dedicated
thread with a single intra-op thread (the batcher's device thread), so only the student's team
exists; the trainer asks for it when the teacher is on the CPU. Other threads keep their counts,
and so does the process's default for new threads.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Coroutine, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

import torch

from protocol.address import LOCAL_PREFIX
from protocol.client import make_request, with_images
from protocol.errors import ErrorCode, SopdError
from protocol.schema import (
    DetokenizeReply,
    DetokenizeRequest,
    GenerateReply,
    GenerateRequest,
    ScoreReply,
    ScoreRequest,
    TeacherInfo,
    TokenizeReply,
    TokenizeRequest,
    VocabReply,
)
from teacher_server.engine import EngineConfig, TeacherEngine
from teacher_server.service import ServiceConfig, TeacherService

R = TypeVar("R")


def _set_threads(n: int) -> None:
    """This thread's intra-op thread count. torch.set_num_threads sets the calling thread's own
    count and the default of threads that have not computed yet; get_num_threads first, so this
    thread's lazy initialisation is over and cannot later reset it to that default."""
    torch.get_num_threads()
    torch.set_num_threads(n)


class LocalTeacher:
    """Drop-in for `TeacherClient` (`info`, `vocab`, `score`, `score_request`, `generate`, `tokenize`,
    `detokenize`, `close`, `with`), a caller of a `TeacherService` in this process.

    teacher: a model folder, an `EngineConfig`, or an already loaded `TeacherEngine` (shared, not
    owned: `close()` then leaves it alone). `engine_kw` go to `EngineConfig` (e.g. `device=`).
    threads: None = render and score on the batcher's own thread with torch's thread setting;
    N = on one dedicated thread (`device`) limited to N intra-op threads (see the module docstring).
    max_wait_ms: how long the first request of a batch waits for batch-mates (as the server's
    `--max-wait-ms`); max_group_wait_ms: how long it waits for the rest of a request group
    (`--max-group-wait-ms`). Thread-safe: the service takes one batch at a time to the engine.
    """

    def __init__(self, teacher: str | Path | EngineConfig | TeacherEngine, *, threads: int | None = None,
                 max_wait_ms: float = 2.0, max_group_wait_ms: float = 50.0, **engine_kw):
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if isinstance(teacher, TeacherEngine):
            if engine_kw:
                raise TypeError("engine options apply only when LocalTeacher loads the engine itself")
            engine = teacher
        else:
            config = teacher if isinstance(teacher, EngineConfig) else EngineConfig(model=str(teacher), **engine_kw)
            engine = TeacherEngine(config)  # here, not in the service's load(): a bad folder raises to the caller
        self.name = LOCAL_PREFIX + engine.config.model
        self.device: ThreadPoolExecutor | None = None  # the one thread that renders and scores, for threads=N
        if threads is not None:
            before = torch.get_num_threads()  # (also fixes this thread's own count)
            self.device = ThreadPoolExecutor(1, thread_name_prefix="local-teacher", initializer=_set_threads, initargs=(threads,))
            self.device.submit(int).result()  # start the thread: its count is set now ...
            torch.set_num_threads(before)  # ... so the process default can go back (the thread keeps its own)
        config = ServiceConfig(engine.config, max_body_bytes=None, max_wait_ms=max_wait_ms, max_group_wait_ms=max_group_wait_ms)
        self.service = TeacherService(config, device=self.device)
        self._loop = asyncio.new_event_loop()
        if self.device is not None:
            self._loop.set_default_executor(self.device)  # the service's rendering (asyncio.to_thread) runs there too
        self._thread = threading.Thread(target=self._loop.run_forever, name="local-teacher-loop", daemon=True)
        self._thread.start()
        self._call(self.service.start(engine))

    def _call(self, coro: Coroutine[object, object, R]) -> R:
        """Run `coro` on the service's loop and wait for its result (or its exception)."""
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result()

    @property
    def engine(self) -> TeacherEngine:
        """The engine being served (NOT_READY once closed)."""
        return self.service.ready_engine()

    @property
    def endpoints(self) -> list[str]:
        """As `TeacherClient.endpoints`: where the teacher is (for log lines)."""
        return [self.name]

    # ---- scoring -----------------------------------------------------------------------------

    def score(self, messages, answers, *, images: Mapping[str, bytes] | None = None, **kw) -> ScoreReply:
        """As `TeacherClient.score`: kw are `temperature`, `top_k`, `return_full_logprobs`, `logprobs_dtype`."""
        return self.score_request(make_request(messages, answers, **kw), images)

    def score_request(self, req: ScoreRequest, images: Mapping[str, bytes] | None = None) -> ScoreReply:
        return self._with_images(self.service.score, req, images)

    def generate(self, messages, *, images: Mapping[str, bytes] | None = None, **kw) -> GenerateReply:
        """As `TeacherClient.generate`: kw are `max_new_tokens`, `temperature`, `seed`, `n`."""
        return self.generate_request(GenerateRequest(messages=list(messages), **kw), images)

    def generate_request(self, req: GenerateRequest, images: Mapping[str, bytes] | None = None) -> GenerateReply:
        return self._with_images(self.service.generate, req, images)

    def _with_images(self, call, req: ScoreRequest | GenerateRequest, images: Mapping[str, bytes] | None):
        engine, images = self.engine, images or {}
        # As the HTTP client, with "what the teacher holds" read off the engine itself.
        held = {h for h in req.image_hashes() if h in engine.images}
        try:
            return self._call(call(with_images(req, images, held=held)))
        except SopdError as e:
            # Something else on a shared engine evicted an image between our check and its use:
            # send every byte once, as the client does on a 409.
            if e.code != ErrorCode.IMAGE_NOT_FOUND:
                raise
            return self._call(call(with_images(req, images, held=held, force=True)))

    # ---- the other endpoints -----------------------------------------------------------------

    def info(self) -> TeacherInfo:
        return self.service.info()  # limits.max_body_bytes stays None: no transport

    def vocab(self) -> VocabReply:
        return self.service.vocab()

    def tokenize(self, text: str, add_special_tokens: bool = False) -> TokenizeReply:
        return self.service.tokenize(TokenizeRequest(text=text, add_special_tokens=add_special_tokens))

    def detokenize(self, ids: Sequence[int]) -> DetokenizeReply:
        return self.service.detokenize(DetokenizeRequest(ids=list(ids)))

    # ---- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Let the requests in progress finish, stop the service and its loop; later calls raise
        NOT_READY. The engine goes with the last reference; one passed in is only let go."""
        if self._loop.is_closed():
            return
        self._call(self.service.stop())  # (shuts `device` down too: it is the batcher's thread)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join()
        self._loop.close()

    def __enter__(self) -> "LocalTeacher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

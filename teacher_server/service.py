"""The teacher service: one engine, one batcher, one set of metrics, every reply written once.

Two paths, each in one place: scoring (`score`, `score_frame`) and generation (`generate`,
`generate_json`, `POST /v1/generate`), queued on the same batcher and device thread.

Every frontend is a caller of `TeacherService` and of nothing else: the HTTP routes (http.py), the
zenoh queryables (zenoh_server.py) and the in-process `LocalTeacher` (local.py). It is vLLM's
engine-client seam: the service knows nothing of HTTP or zenoh (requests come in as schema
objects, or for scoring as the codec's bytes; errors go out as `SopdError`, which each transport
encodes its own way), and the transports know nothing of models.

Lifetime, on the serving event loop: `load()` (the model off the loop, so health answers
meanwhile; a failure is kept in `load_error`) or `start(engine)` for an engine already loaded,
then requests, then `stop()`, which lets the queue drain.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, ProcessCollector, generate_latest
from pydantic import ValidationError

from protocol import codec
from protocol.admission import Gate
from protocol.errors import ErrorCode, SopdError, from_validation_error
from protocol.load import load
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
from teacher_server.batcher import Batcher
from teacher_server.engine import EngineConfig, Prepared, PreparedGeneration, TeacherEngine

log = logging.getLogger(__name__)
T = TypeVar("T")


@dataclass
class ServiceConfig:
    """What shapes the service whatever the transport: the engine, the body limit, the batcher."""

    engine: EngineConfig
    max_body_bytes: int | None = 256 << 20  # a request body, on every transport; None: no transport (LocalTeacher)
    max_wait_ms: float = 2.0  # longest a request waits for batch-mates
    max_group_wait_ms: float = 50.0  # longest a batch holding part of a request group waits for the rest (ScoreGroup)
    max_queue: int = 1024  # requests queued or on the device before OVERLOADED (503 + Retry-After)
    max_queue_tokens: int | None = None  # tokens queued or on the device before OVERLOADED; None: no token bound


SECONDS_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 20.0, 30.0, 60.0, 120.0)
"""Latency buckets up to the clients' longest wait for one try (the trainer's --teacher-timeout, 60 s;
TeacherClient's 120 s): prometheus_client's default stops at 10 s, where a loaded 8B teacher's
requests sit, so every slow request would land in +Inf and no quantile could be read."""


async def load_off_loop(factory: Callable[[Any], T], config: Any, on_load_error: Callable[[str], None] | None) -> tuple[T | None, str | None]:
    """`factory(config)` on a thread, so health answers while a model loads -> (what it built,
    None), or (None, why it failed) once logged and told to `on_load_error` (a server exits on it).
    The teacher's service and the student's (sopd/student_serve.py) load this way."""
    try:
        return await asyncio.to_thread(factory, config), None
    except Exception as e:  # noqa: BLE001 - reported by /readyz and every request
        log.exception("model failed to load")
        error = f"{type(e).__name__}: {e}"
        if on_load_error is not None:
            on_load_error(error)
        return None, error


def check_body_size(size: int | str, limit: int | None) -> None:
    """PAYLOAD_TOO_LARGE for a body over `limit` bytes (None: no limit; a declared size may be any header text)."""
    if limit is not None and str(size).isdigit() and int(size) > limit:
        raise SopdError(ErrorCode.PAYLOAD_TOO_LARGE, f"body is {size} bytes, over the limit of {limit}")


async def read_body(body: bytes | AsyncIterable[bytes], declared_size: str | None, limit: int | None) -> bytes:
    """The request body, refused (PAYLOAD_TOO_LARGE) as soon as it is over `limit`: by its declared
    size (Content-Length) before a byte is read, else counted as the chunks arrive."""
    if isinstance(body, bytes):
        check_body_size(len(body), limit)
        return body
    if declared_size is not None:
        check_body_size(declared_size, limit)
    chunks, size = [], 0
    async for chunk in body:  # a chunked upload has no Content-Length: count as it comes
        size += len(chunk)
        if limit is not None and size > limit:
            raise SopdError(ErrorCode.PAYLOAD_TOO_LARGE, f"body is over the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


class Metrics:
    """The Prometheus registry `/metrics` exports and zenoh `stats` reads (protocol/load.py)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        # process_cpu_seconds_total, process_resident_memory_bytes, ... (Linux): what every
        # Prometheus service exports, and how a benchmark sees the CPU a replica spent
        ProcessCollector(registry=r)
        self.requests = Counter("sopd_requests", "Score requests by outcome", ["code"], registry=r)
        self.tokens = Counter("sopd_answer_tokens", "Answer tokens scored", registry=r)
        self.batch_size = Histogram("sopd_batch_requests", "Requests per device batch", buckets=(1, 2, 4, 8, 16, 32, 64), registry=r)
        self.batch_tokens = Histogram("sopd_batch_tokens", "Tokens per device batch", buckets=(256, 1024, 4096, 16384, 65536), registry=r)
        self.batch_seconds = Histogram("sopd_batch_seconds", "Device time per batch", buckets=SECONDS_BUCKETS, registry=r)
        self.queue_depth = Gauge("sopd_queue_depth", "Requests queued or on the device", registry=r)
        self.latency = Histogram("sopd_request_seconds", "End-to-end /v1/score latency", buckets=SECONDS_BUCKETS, registry=r)
        self.image_cache = Gauge("sopd_image_cache_bytes", "Processed images held", registry=r)
        self.generate_requests = Counter("sopd_generate_requests", "Generate requests by outcome", ["code"], registry=r)
        self.generated_tokens = Counter("sopd_generated_tokens", "Tokens generated", registry=r)
        # sopd_model_info{model=...,tokenizer=...} 1 (vLLM's *_info style): which model a scraped replica serves
        self.model_info = Info("sopd_model", "The model this replica serves (its /v1/info identity)", registry=r)
        self.generate_rows = Histogram("sopd_generate_batch_rows", "Rows per decode call (answers decoded together)", buckets=(1, 2, 4, 8, 16, 32, 64, 128), registry=r)
        self.shed = Counter("sopd_shed_requests", "Requests turned away busy or dropped unscored, by reason "
                            "(admission, queue_full, queue_tokens, deadline, client_gone)", ["reason"], registry=r)


@dataclass(frozen=True)
class ScoredFrame:
    """A score reply encoded for the wire."""

    payload: bytes
    media_type: str
    request_id: str


class TeacherService:
    """The engine, its batcher and its metrics, behind the calls every frontend makes.

    engine_factory: builds the engine in `load()` (tests pass one that fails). on_load_error: told
    why loading failed (`sopd teacher serve` exits on it). device: the one thread the batcher runs
    the engine on (default: a new one; `LocalTeacher` passes one with its own torch thread count).
    """

    def __init__(self, config: ServiceConfig, *, engine_factory: Callable[[EngineConfig], TeacherEngine] = TeacherEngine,
                 on_load_error: Callable[[str], None] | None = None, device: ThreadPoolExecutor | None = None):
        self.config = config
        self.metrics = Metrics()
        self.engine: TeacherEngine | None = None  # set once loaded, with the batcher
        self.batcher: Batcher[Prepared | PreparedGeneration, ScoreReply | GenerateReply] | None = None
        self.load_error: str | None = None
        self.stopped = False
        self.engine_factory, self.on_load_error, self.device = engine_factory, on_load_error, device
        # Admission for every transport (HTTP's middleware, zenoh's queryables): at most max_queue
        # score / generate requests inside, from arrival to reply; refused ones told the queue's drain time.
        self.gate = Gate(config.max_queue, retry_after=lambda: self.batcher.retry_after() if self.batcher is not None else 1.0,
                         on_refuse=lambda: self.metrics.shed.labels(reason="admission").inc(), what="this teacher")

    # ---- lifetime ----------------------------------------------------------------------------

    async def load(self) -> None:
        """Load the engine off the event loop (health answers meanwhile), then start the batcher."""
        engine, self.load_error = await load_off_loop(self.engine_factory, self.config.engine, self.on_load_error)
        if engine is None:
            return
        await self.start(engine)
        log.info("ready: %s", engine.name)

    async def start(self, engine: TeacherEngine) -> None:
        """Serve `engine` from now on: its batcher starts on the running loop."""
        m = self.metrics
        # One queue and one device thread for both kinds of request (engine.run takes both), so a
        # generation never runs next to a forward on the same model.
        batcher: Batcher[Prepared | PreparedGeneration, ScoreReply | GenerateReply] = Batcher(
            engine.run, lambda p: p.n_tokens, max_batch_tokens=engine.config.max_batch_tokens, max_wait_ms=self.config.max_wait_ms,
            max_group_wait_ms=self.config.max_group_wait_ms,
            max_queue=self.config.max_queue, max_queue_tokens=self.config.max_queue_tokens, executor=self.device,
            on_batch=lambda n, tok, dt: (m.batch_size.observe(n), m.batch_tokens.observe(tok), m.batch_seconds.observe(dt)),
            on_shed=lambda reason: m.shed.labels(reason=reason).inc(),
        )
        engine.on_generate = m.generate_rows.observe
        batcher.start()
        self.batcher, self.engine = batcher, engine
        info = engine.info()
        m.model_info.info({"model": info.model, "model_type": info.model_type, "revision": info.revision or "", "dtype": info.dtype,
                           "device": info.device, "vocab_size": str(info.vocab_size), "tokenizer": info.tokenizer.sha256})

    async def stop(self) -> None:
        """Let what is queued finish, stop the batcher (SIGTERM drains through this) and let the
        engine go: later calls answer NOT_READY."""
        self.stopped = True
        if self.batcher is not None:
            await self.batcher.stop()
        self.engine = self.batcher = None

    def ready_engine(self) -> TeacherEngine:
        """The loaded engine, or NOT_READY while it loads or after it failed."""
        if self.engine is None:
            if self.stopped:
                raise SopdError(ErrorCode.NOT_READY, "the teacher service has stopped")
            msg = f"model failed to load: {self.load_error}" if self.load_error else "model is still loading"
            raise SopdError(ErrorCode.NOT_READY, msg)
        return self.engine

    # ---- scoring -----------------------------------------------------------------------------

    async def score(self, req: ScoreRequest, deadline: float | None = None) -> ScoreReply:
        """The score path, for every frontend: render off the loop, then the batcher's next forward.
        deadline: a `time.perf_counter()` past which the request is dropped unscored (OVERLOADED)."""
        engine, batcher = self.ready_engine(), self.batcher  # (kept: stop() lets both go)
        return await self._queued(batcher, engine.prepare, req, deadline)

    async def _queued(self, batcher: Batcher, prepare, req, deadline: float | None):
        batcher.check_room()  # busy: refuse before spending CPU on rendering
        prepared = await asyncio.to_thread(prepare, req)  # image decode and rendering: CPU, any thread
        self.metrics.queue_depth.set(batcher.depth + 1)
        group = (req.group.id, req.group.size) if isinstance(req, ScoreRequest) and req.group is not None else None
        reply = await batcher.submit(prepared, deadline, group)
        self.metrics.queue_depth.set(batcher.depth)
        return reply

    async def score_frame(self, content_type: str, body: bytes | AsyncIterable[bytes], reply_type: str | None = None, *,
                          declared_size: str | None = None, timeout: str | None = None) -> ScoredFrame:
        """Score a request as it came off the wire and encode the reply (`reply_type`, default the
        request's), every outcome counted in the metrics. body: the bytes, or chunks as they arrive
        (an HTTP upload, counted against the limit as it comes; `declared_size` its Content-Length).
        timeout: the client's wait in seconds, as sent (header or query parameter): past it, unscored."""
        t0 = time.perf_counter()
        try:
            deadline = _deadline(t0, timeout)
            if content_type not in (codec.BINARY, codec.JSON):
                raise SopdError(ErrorCode.UNSUPPORTED_MEDIA_TYPE, f"content-type {content_type!r}; send {codec.BINARY} or {codec.JSON}")
            body = await self._read_body(body, declared_size)
            self.ready_engine()  # after the body checks, so every outcome is counted below
            req = codec.decode_request(body, content_type)
            reply = await self.score(req, deadline)
            out_type = reply_type or content_type
            payload = await asyncio.to_thread(codec.encode_reply, reply, out_type)
        except SopdError as e:
            self.metrics.requests.labels(code=e.code.value).inc()
            raise
        self.metrics.requests.labels(code="ok").inc()
        self.metrics.tokens.inc(req.n_answer_tokens)
        self.metrics.latency.observe(time.perf_counter() - t0)
        return ScoredFrame(payload, out_type, reply.request_id)

    # ---- generation --------------------------------------------------------------------------

    async def generate(self, req: GenerateRequest, deadline: float | None = None) -> GenerateReply:
        """The generate path, for every frontend: render off the loop, then its turn on the device."""
        engine, batcher = self.ready_engine(), self.batcher
        return await self._queued(batcher, engine.prepare_generation, req, deadline)

    async def generate_json(self, content_type: str, body: bytes | AsyncIterable[bytes], *, declared_size: str | None = None,
                            timeout: str | None = None) -> bytes:
        """A generate request as it came off the wire (JSON only) -> the reply's JSON, every outcome counted."""
        try:
            deadline = _deadline(time.perf_counter(), timeout)
            if content_type != codec.JSON:
                raise SopdError(ErrorCode.UNSUPPORTED_MEDIA_TYPE, f"content-type {content_type!r}; /v1/generate takes {codec.JSON}")
            body = await self._read_body(body, declared_size)
            self.ready_engine()
            try:
                req = GenerateRequest.model_validate_json(body)
            except ValidationError as e:
                raise from_validation_error(e) from None
            reply = await self.generate(req, deadline)
        except SopdError as e:
            self.metrics.generate_requests.labels(code=e.code.value).inc()
            raise
        self.metrics.generate_requests.labels(code="ok").inc()
        self.metrics.generated_tokens.inc(sum(len(a.token_ids) for a in reply.answers))
        return reply.model_dump_json().encode()

    def check_body_size(self, size: int | str) -> None:
        """PAYLOAD_TOO_LARGE for a body over `max_body_bytes` (a declared size may be any header text)."""
        check_body_size(size, self.config.max_body_bytes)

    async def _read_body(self, body: bytes | AsyncIterable[bytes], declared_size: str | None) -> bytes:
        return await read_body(body, declared_size, self.config.max_body_bytes)

    # ---- the other replies -------------------------------------------------------------------

    def info(self) -> TeacherInfo:
        out = self.ready_engine().info()
        # the service's own limits, not the engine's
        out.limits.max_body_bytes = self.config.max_body_bytes
        out.limits.max_queue, out.limits.max_queue_tokens = self.config.max_queue, self.config.max_queue_tokens
        out.limits.max_group_wait_ms = self.config.max_group_wait_ms
        return out

    def vocab(self) -> VocabReply:
        vocab, special = self.ready_engine().vocab()
        return VocabReply(vocab=vocab, special_tokens=special)

    def tokenize(self, req: TokenizeRequest) -> TokenizeReply:
        ids, tokens = self.ready_engine().tokenize(req.text, req.add_special_tokens)
        return TokenizeReply(ids=ids, tokens=tokens)

    def detokenize(self, req: DetokenizeRequest) -> DetokenizeReply:
        text, tokens = self.ready_engine().detokenize(req.ids)
        return DetokenizeReply(text=text, tokens=tokens)

    # ---- load and metrics --------------------------------------------------------------------

    def exposition(self) -> bytes:
        """The Prometheus text of the registry, its gauges read now."""
        if self.batcher is not None:
            self.metrics.queue_depth.set(self.batcher.depth)
        if self.engine is not None:
            self.metrics.image_cache.set(self.engine.images.nbytes)
        return generate_latest(self.metrics.registry)

    def stats(self) -> dict:
        """The replica's load, from the same registry by the same formula as `/metrics` readers (protocol/load.py)."""
        if self.batcher is not None:
            self.metrics.queue_depth.set(self.batcher.depth)
        samples = ((s.name, s.labels, s.value) for fam in self.metrics.registry.collect() for s in fam.samples)
        return {"ready": self.engine is not None, **load(samples)}


def _deadline(arrived: float, timeout: str | None) -> float | None:
    """The `time.perf_counter()` past which nobody waits for the reply, from the client's timeout in
    seconds as it came (header text or query parameter); None when the client sent none."""
    if timeout is None:
        return None
    try:
        seconds = float(timeout)
    except ValueError:
        seconds = float("nan")
    if not seconds > 0 or seconds == float("inf"):
        raise SopdError(ErrorCode.INVALID_REQUEST, f"timeout: {timeout[:40]!r} is not a positive number of seconds", "timeout")
    return arrived + seconds

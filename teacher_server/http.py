"""The HTTP transport: decode, hand to the batcher, encode. Errors map to status codes here only.

`POST /v1/score` takes the binary frame (`application/vnd.sopd.frame`) or JSON by Content-Type
and answers in the encoding the Accept header asks for (default: the request's). The engine is
loaded after the socket is bound, so `/healthz` answers at once and `/readyz` turns 200 when the
model is in memory. With a bearer token configured, every other path (`/metrics` and `/docs`
included) answers 401 without it (`BearerAuth`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated, Callable

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from starlette.concurrency import run_in_threadpool

from protocol import auth, codec
from protocol.errors import ErrorCode, ErrorReply, SopdError, field_path
from protocol.schema import (
    DetokenizeReply,
    ScoreReply,
    ScoreRequest,
    DetokenizeRequest,
    TeacherInfo,
    TokenizeReply,
    TokenizeRequest,
    VocabReply,
)
from teacher_server.batcher import Batcher
from teacher_server.engine import EngineConfig, Prepared, TeacherEngine

log = logging.getLogger(__name__)

STATUS = {
    ErrorCode.INVALID_REQUEST: 400,
    ErrorCode.UNSUPPORTED_VERSION: 400,
    ErrorCode.INVALID_FRAME: 400,
    ErrorCode.INVALID_IMAGE: 400,
    ErrorCode.INVALID_ANSWER_TOKEN: 422,  # well-formed, but holds a token no answer may hold
    ErrorCode.TOO_LONG: 400,
    ErrorCode.IMAGE_NOT_FOUND: 409,  # the server's state lacks it: re-send the bytes
    ErrorCode.PAYLOAD_TOO_LARGE: 413,
    ErrorCode.UNAUTHORIZED: 401,
    ErrorCode.UNSUPPORTED_MEDIA_TYPE: 415,
    ErrorCode.NOT_READY: 503,
    ErrorCode.OVERLOADED: 503,
    ErrorCode.INTERNAL: 500,
}


@dataclass
class ServeConfig:
    """The whole teacher service configuration: the engine's plus the transport's own."""

    engine: EngineConfig
    host: str = "127.0.0.1"
    port: int = 8000
    max_body_bytes: int = 256 << 20
    max_wait_ms: float = 2.0
    max_queue: int = 1024
    token: str | None = field(default=None, repr=False)  # bearer token for HTTP (protocol/auth.py); repr=False: never logged


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("sopd_requests", "Score requests by outcome", ["code"], registry=r)
        self.tokens = Counter("sopd_answer_tokens", "Answer tokens scored", registry=r)
        self.batch_size = Histogram("sopd_batch_requests", "Requests per device batch", buckets=(1, 2, 4, 8, 16, 32, 64), registry=r)
        self.batch_tokens = Histogram("sopd_batch_tokens", "Tokens per device batch", buckets=(256, 1024, 4096, 16384, 65536), registry=r)
        self.batch_seconds = Histogram("sopd_batch_seconds", "Device time per batch", registry=r)
        self.queue_depth = Gauge("sopd_queue_depth", "Requests queued or on the device", registry=r)
        self.latency = Histogram("sopd_request_seconds", "End-to-end /v1/score latency", registry=r)
        self.image_cache = Gauge("sopd_image_cache_bytes", "Processed images held", registry=r)


@dataclass
class _State:
    """What the routes share, kept on `app.state.sopd`: the engine and batcher appear once loaded."""

    config: ServeConfig
    engine: TeacherEngine | None = None
    batcher: Batcher | None = None
    load_error: str | None = None
    metrics: Metrics = field(default_factory=Metrics)

    def ready_engine(self) -> TeacherEngine:
        if self.engine is None:
            msg = f"model failed to load: {self.load_error}" if self.load_error else "model is still loading"
            raise SopdError(ErrorCode.NOT_READY, msg)
        return self.engine


# async, so FastAPI calls them on the event loop rather than in its thread pool
async def server_state(request: Request) -> _State:
    return request.app.state.sopd


State = Annotated[_State, Depends(server_state)]


async def ready_engine(state: State) -> TeacherEngine:
    """The loaded engine, or NOT_READY (503 + Retry-After) while it loads or after it failed."""
    return state.ready_engine()


ReadyEngine = Annotated[TeacherEngine, Depends(ready_engine)]


def _error(e: SopdError, headers: dict[str, str] | None = None) -> JSONResponse:
    if e.code in (ErrorCode.NOT_READY, ErrorCode.OVERLOADED):
        headers = {"Retry-After": "1", **(headers or {})}
    return JSONResponse(ErrorReply(error=e.info).model_dump(mode="json"), status_code=STATUS[e.code], headers=headers)


class BearerAuth:
    """ASGI middleware: 401 + `WWW-Authenticate: Bearer` unless the request carries the token.

    Health and readiness stay open: probes (kubelet, compose, SLURM scripts) carry no secret and
    reveal nothing. `/metrics` is guarded like the API (queue depth and traffic are the
    operator's business; Prometheus sends a bearer token with `authorization.credentials_file`).
    A pure ASGI wrapper, so the score path pays one header lookup, not a BaseHTTPMiddleware hop.
    """

    OPEN = frozenset({"/healthz", "/readyz"})

    def __init__(self, app, token: str):
        self.app, self.token = app, token

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] in self.OPEN:
            return await self.app(scope, receive, send)
        header = next((v for k, v in scope["headers"] if k == b"authorization"), None)
        why = auth.check(header, self.token)
        if why is None:
            return await self.app(scope, receive, send)
        if why:
            message, challenge = "the bearer token is wrong", f'Bearer realm="sopd", error="{why}"'
        else:
            message, challenge = "this teacher needs a bearer token: send Authorization: Bearer <token>", 'Bearer realm="sopd"'
        error = SopdError(ErrorCode.UNAUTHORIZED, message + f" (clients: --teacher-token-file or ${auth.TOKEN_ENV})")
        await _error(error, {"WWW-Authenticate": challenge})(scope, receive, send)


def _reply_type(request: Request, request_type: str) -> str:
    accept = request.headers.get("accept", "")
    if codec.BINARY in accept:
        return codec.BINARY
    if codec.JSON in accept:
        return codec.JSON
    return request_type


async def _read_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise SopdError(ErrorCode.PAYLOAD_TOO_LARGE, f"body is {declared} bytes, over the limit of {limit}")
    chunks, size = [], 0
    async for chunk in request.stream():  # a chunked upload has no Content-Length: count as it comes
        size += len(chunk)
        if size > limit:
            raise SopdError(ErrorCode.PAYLOAD_TOO_LARGE, f"body is over the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _openapi(app: FastAPI) -> dict:
    """FastAPI's schema plus the score models: /v1/score reads its raw body (binary or JSON), so
    FastAPI cannot see them on its own."""
    if app.openapi_schema is None:
        from fastapi.openapi.utils import get_openapi

        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        ref = "#/components/schemas/{model}"
        for model, mode in ((ScoreRequest, "validation"), (ScoreReply, "serialization"), (ErrorReply, "serialization")):
            js = model.model_json_schema(ref_template=ref, mode=mode)
            comps.update(js.pop("$defs", {}))
            comps[model.__name__] = js
        app.openapi_schema = schema
    return app.openapi_schema


# ---------------------------------------------------------------------------------------------
# Routes: decode, call the engine (through the batcher for /v1/score), encode
# ---------------------------------------------------------------------------------------------

router = APIRouter()

_SCORE_DOC = {
    "requestBody": {
        "required": True,
        "content": {
            codec.JSON: {"schema": {"$ref": "#/components/schemas/ScoreRequest"}},
            codec.BINARY: {"schema": {"type": "string", "format": "binary"}, "description": "the sopd frame (see protocol/codec.py)"},
        },
    },
    "responses": {"200": {"content": {codec.JSON: {"schema": {"$ref": "#/components/schemas/ScoreReply"}}, codec.BINARY: {}}}},
}


@router.post("/v1/score", summary="Score answers with the teacher", openapi_extra=_SCORE_DOC)
async def score(request: Request, state: State) -> Response:
    m, t0 = state.metrics, time.perf_counter()
    try:
        content_type = request.headers.get("content-type", codec.JSON).split(";")[0].strip()
        if content_type not in (codec.BINARY, codec.JSON):
            raise SopdError(ErrorCode.UNSUPPORTED_MEDIA_TYPE, f"content-type {content_type!r}; send {codec.BINARY} or {codec.JSON}")
        body = await _read_body(request, state.config.max_body_bytes)
        engine = state.ready_engine()  # after the body checks, so every outcome is counted below
        req = codec.decode_request(body, content_type)
        prepared = await run_in_threadpool(engine.prepare, req)  # image decode/render off the event loop
        m.queue_depth.set(state.batcher.depth + 1)
        reply = await state.batcher.submit(prepared)
        m.queue_depth.set(state.batcher.depth)
        out_type = _reply_type(request, content_type)
        payload = await run_in_threadpool(codec.encode_reply, reply, out_type)
    except SopdError as e:
        m.requests.labels(code=e.code.value).inc()
        return _error(e)
    m.requests.labels(code="ok").inc()
    m.tokens.inc(req.n_answer_tokens)
    m.latency.observe(time.perf_counter() - t0)
    return Response(payload, media_type=out_type, headers={"x-request-id": reply.request_id})


@router.get("/v1/info", response_model=TeacherInfo)
async def info(engine: ReadyEngine, state: State) -> TeacherInfo:
    out = engine.info()
    out.limits.max_body_bytes = state.config.max_body_bytes  # the transport's own limit
    return out


@router.get("/v1/vocab", response_model=VocabReply)
async def vocab(engine: ReadyEngine) -> VocabReply:
    v, special = engine.vocab()
    return VocabReply(vocab=v, special_tokens=special)


@router.post("/v1/tokenize", response_model=TokenizeReply)
async def tokenize(body: TokenizeRequest, engine: ReadyEngine) -> TokenizeReply:
    ids, tokens = engine.tokenize(body.text, body.add_special_tokens)
    return TokenizeReply(ids=ids, tokens=tokens)


@router.post("/v1/detokenize", response_model=DetokenizeReply)
async def detokenize(body: DetokenizeRequest, engine: ReadyEngine) -> DetokenizeReply:
    text, tokens = engine.detokenize(body.ids)
    return DetokenizeReply(text=text, tokens=tokens)


@router.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz")
async def readyz(state: State) -> Response:
    if state.engine is None:
        detail = {"status": "failed" if state.load_error else "loading", "error": state.load_error}
        return JSONResponse(detail, status_code=503)
    return JSONResponse({"status": "ready", "model": state.engine.name})


@router.get("/metrics")
async def metrics(state: State) -> Response:
    m = state.metrics
    if state.batcher is not None:
        m.queue_depth.set(state.batcher.depth)
    if state.engine is not None:
        m.image_cache.set(state.engine.images.nbytes)
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)


# ---------------------------------------------------------------------------------------------
# Errors: every exception becomes the typed error reply, with the status from STATUS
# ---------------------------------------------------------------------------------------------


async def _sopd_error(request: Request, e: SopdError) -> JSONResponse:
    return _error(e)


async def _validation_error(request: Request, e: RequestValidationError) -> JSONResponse:
    err = e.errors()[0]
    param = field_path(tuple(x for x in err["loc"] if x != "body"))
    return _error(SopdError(ErrorCode.INVALID_REQUEST, f"{param}: {err['msg']}", param or None))


async def _internal(request: Request, e: Exception) -> JSONResponse:
    log.exception("internal error")
    return _error(SopdError(ErrorCode.INTERNAL, f"{type(e).__name__}: {e}"))


# ---------------------------------------------------------------------------------------------
# The app: state, the model loaded in the background, the router and the error handlers
# ---------------------------------------------------------------------------------------------


async def _load(state: _State, engine_factory: Callable[[EngineConfig], TeacherEngine], on_load_error: Callable[[str], None] | None) -> None:
    """Load the engine off the event loop (health answers meanwhile), then start the batcher."""
    config, m = state.config, state.metrics
    try:
        engine = await asyncio.to_thread(engine_factory, config.engine)
    except Exception as e:  # noqa: BLE001 - reported by /readyz and every request
        log.exception("model failed to load")
        state.load_error = f"{type(e).__name__}: {e}"
        if on_load_error is not None:
            on_load_error(state.load_error)
        return
    batcher: Batcher[Prepared, object] = Batcher(
        engine.score, lambda p: p.n_tokens, max_batch_tokens=config.engine.max_batch_tokens, max_wait_ms=config.max_wait_ms, max_queue=config.max_queue
    )
    batcher.stats.on_batch = lambda n, tok, dt: (m.batch_size.observe(n), m.batch_tokens.observe(tok), m.batch_seconds.observe(dt))
    batcher.start()
    state.batcher, state.engine = batcher, engine
    log.info("ready: %s", engine.name)


def create_app(
    config: ServeConfig,
    engine_factory: Callable[[EngineConfig], TeacherEngine] = TeacherEngine,
    on_load_error: Callable[[str], None] | None = None,
) -> FastAPI:
    state = _State(config)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loader = asyncio.create_task(_load(state, engine_factory, on_load_error))
        yield
        loader.cancel()
        if state.batcher is not None:
            await state.batcher.stop()  # drain: queued requests finish before exit

    app = FastAPI(
        title="sopd teacher",
        version="1",
        lifespan=lifespan,
        description="Scores student answers with a frozen teacher: per answer token, the tempered top-k, tail mass, exact entropy and sampled-token log-prob.",
    )
    app.state.sopd = state
    app.openapi = lambda: _openapi(app)
    app.include_router(router)
    app.add_exception_handler(SopdError, _sopd_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _internal)
    if config.token:
        app.add_middleware(BearerAuth, token=config.token)
    return app

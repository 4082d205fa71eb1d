"""The HTTP transport: routes over `TeacherService` (service.py); errors become status codes here only (`HTTP_STATUS`).

`POST /v1/score` takes the binary frame (`application/vnd.sopd.frame`) or JSON by Content-Type
and answers in the encoding the Accept header asks for (default: the request's). The engine is
loaded after the socket is bound, so `/healthz` answers at once and `/readyz` turns 200 when the
model is in memory. With a bearer token configured, every other path (`/metrics` and `/docs`
included) answers 401 without it (`BearerAuth`). `POST /v1/generate` takes and answers JSON only
(a prompt to answer: no tensors cross).

Backpressure: a busy replica answers 503 `overloaded` with `Retry-After` (whole seconds; the
body's `retry_after_s` is the precise figure). Score and generate requests pass the service's
admission gate first (protocol/admission.py, `--max-queue` requests inside at once): one more is
refused before its body is read, so a refusal costs microseconds, not a place in line. A client may send `x-sopd-timeout` (seconds it
will wait): a request still queued past it is dropped unscored. A client that disconnects while
its request waits has it dropped too (`_unless_disconnected`).
"""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.requests import ClientDisconnect
from prometheus_client import CONTENT_TYPE_LATEST

from protocol import auth, codec, schema
from protocol.admission import AdmissionLimit, retry_after_header
from protocol.errors import HTTP_STATUS, ErrorCode, ErrorReply, SopdError, field_path
from teacher_server.service import ServiceConfig, TeacherService

log = logging.getLogger(__name__)

@dataclass
class ServeConfig(ServiceConfig):
    """The whole teacher service configuration: the service's (engine, body limit, batcher) plus HTTP's own."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = field(default=None, repr=False)  # bearer token for HTTP (protocol/auth.py); repr=False: never logged
    ssl_certfile: str | None = None  # serve HTTPS with this PEM certificate (chain) ...
    ssl_keyfile: str | None = None  # ... and its private key


# async, so FastAPI calls it on the event loop rather than in its thread pool
async def teacher_service(request: Request) -> TeacherService:
    return request.app.state.service


Service = Annotated[TeacherService, Depends(teacher_service)]


def _error(e: SopdError, headers: dict[str, str] | None = None) -> JSONResponse:
    if e.code in (ErrorCode.NOT_READY, ErrorCode.OVERLOADED):
        headers = {"Retry-After": retry_after_header(e.retry_after), **(headers or {})}
    return JSONResponse(ErrorReply(error=e.info).model_dump(mode="json"), status_code=HTTP_STATUS[e.code], headers=headers)


class BearerAuth:
    """ASGI middleware: 401 + `WWW-Authenticate: Bearer` unless the request carries the token.

    Health and readiness stay open: probes (kubelet, compose, SLURM scripts) carry no secret and
    reveal nothing. `/metrics` is guarded like the API (queue depth and traffic are the
    operator's business; Prometheus sends a bearer token with `authorization.credentials_file`).
    A pure ASGI wrapper, so the score path pays one header lookup, not a BaseHTTPMiddleware hop.
    """

    OPEN = frozenset({"/healthz", "/readyz"})

    def __init__(self, app, token: str, *, who: str = "this teacher",
                 hint: str = f"clients: --teacher-token-file or ${auth.TOKEN_ENV}"):
        # who / hint: the 401's wording, so the student's server (sopd/student_serve.py) reuses this class
        self.app, self.token, self.who, self.hint = app, token, who, hint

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
            message, challenge = f"{self.who} needs a bearer token: send Authorization: Bearer <token>", 'Bearer realm="sopd"'
        error = SopdError(ErrorCode.UNAUTHORIZED, f"{message} ({self.hint})")
        await _error(error, {"WWW-Authenticate": challenge})(scope, receive, send)


BEARER_SCHEME = "bearer"
BEARER_DOC = (f"`Authorization: Bearer <token>` when the replica was started with a token (`sopd teacher serve "
              f"--teacher-token-file`); clients: --teacher-token-file or ${auth.TOKEN_ENV}")


def _reply_type(request: Request, request_type: str) -> str:
    accept = request.headers.get("accept", "")
    if codec.BINARY in accept:
        return codec.BINARY
    if codec.JSON in accept:
        return codec.JSON
    return request_type


def _openapi(app: FastAPI, token_required: bool) -> dict:
    """FastAPI's schema plus the score and generate models: their routes read the raw body (binary
    or JSON; counted against the body limit as it comes), so FastAPI cannot see them on its own.
    The bearer scheme is declared always (a generated client knows how to send a token); with a
    token configured every operation requires it except health and readiness (`BearerAuth.OPEN`)."""
    if app.openapi_schema is None:
        from fastapi.openapi.utils import get_openapi

        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        ref = "#/components/schemas/{model}"
        models = ((schema.ScoreRequest, "validation"), (schema.ScoreReply, "serialization"), (schema.GenerateRequest, "validation"),
                  (schema.GenerateReply, "serialization"), (ErrorReply, "serialization"))
        for model, mode in models:
            js = model.model_json_schema(ref_template=ref, mode=mode)
            comps.update(js.pop("$defs", {}))
            comps[model.__name__] = js
        doc["components"]["securitySchemes"] = {BEARER_SCHEME: {"type": "http", "scheme": "bearer", "description": BEARER_DOC}}
        if token_required:
            for path, ops in doc["paths"].items():
                for op in ops.values():
                    op["security"] = [] if path in BearerAuth.OPEN else [{BEARER_SCHEME: []}]
        app.openapi_schema = doc
    return app.openapi_schema


# ---------------------------------------------------------------------------------------------
# Routes: decode, call the service, encode
# ---------------------------------------------------------------------------------------------

router = APIRouter()


class ClientGone(Exception):
    """The client disconnected before its reply was ready (answered 499, which nobody reads)."""


async def _unless_disconnected(request: Request, call):
    """`await call(body)` with the request's body as it arrives, cancelled if the client
    disconnects first: a queued request whose client has gone is dropped by the batcher before
    it is computed. Raises ClientGone then.

    Once the body has been read, the ASGI `receive` returns only when the client disconnects (or
    the response is sent), so one task waiting on it sees the disconnect, without polling; it
    waits for the body first, or it would take the body's chunks."""
    body_read = asyncio.Event()

    async def body():
        try:
            async for chunk in request.stream():
                yield chunk
        except ClientDisconnect:  # gone mid-upload (or half-closed its socket): not a server error
            raise ClientGone() from None
        body_read.set()

    task = asyncio.ensure_future(call(body()))

    async def watch() -> None:
        await body_read.wait()
        while (await request.receive())["type"] != "http.disconnect":
            pass
        task.cancel()

    watcher = asyncio.create_task(watch())
    try:
        return await task
    except asyncio.CancelledError:
        if task.cancelled() and watcher.done():
            raise ClientGone() from None
        raise  # the server itself is being cancelled
    finally:
        watcher.cancel()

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
async def score(request: Request, service: Service) -> Response:
    content_type = request.headers.get("content-type", codec.JSON).split(";")[0].strip()
    try:
        frame = await _unless_disconnected(request, lambda body: service.score_frame(
            content_type, body, _reply_type(request, content_type), declared_size=request.headers.get("content-length"),
            timeout=request.headers.get(codec.TIMEOUT_HEADER)))
    except SopdError as e:
        return _error(e)
    return Response(frame.payload, media_type=frame.media_type, headers={"x-request-id": frame.request_id})


_GENERATE_DOC = {
    "requestBody": {"required": True, "content": {codec.JSON: {"schema": {"$ref": "#/components/schemas/GenerateRequest"}}}},
    "responses": {"200": {"content": {codec.JSON: {"schema": {"$ref": "#/components/schemas/GenerateReply"}}}}},
}


@router.post("/v1/generate", summary="Answer a prompt with the teacher", openapi_extra=_GENERATE_DOC)
async def generate(request: Request, service: Service) -> Response:
    content_type = request.headers.get("content-type", codec.JSON).split(";")[0].strip()
    try:
        payload = await _unless_disconnected(request, lambda body: service.generate_json(
            content_type, body, declared_size=request.headers.get("content-length"), timeout=request.headers.get(codec.TIMEOUT_HEADER)))
    except SopdError as e:
        return _error(e)
    return Response(payload, media_type=codec.JSON)


@router.get("/v1/info", response_model=schema.TeacherInfo)
async def info(service: Service) -> schema.TeacherInfo:
    return service.info()


@router.get("/v1/vocab", response_model=schema.VocabReply)
async def vocab(service: Service) -> schema.VocabReply:
    return service.vocab()


@router.post("/v1/tokenize", response_model=schema.TokenizeReply)
async def tokenize(body: schema.TokenizeRequest, service: Service) -> schema.TokenizeReply:
    return service.tokenize(body)


@router.post("/v1/detokenize", response_model=schema.DetokenizeReply)
async def detokenize(body: schema.DetokenizeRequest, service: Service) -> schema.DetokenizeReply:
    return service.detokenize(body)


@router.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz")
async def readyz(service: Service) -> Response:
    if service.engine is None:
        detail = {"status": "failed" if service.load_error else "loading", "error": service.load_error}
        return JSONResponse(detail, status_code=503)
    return JSONResponse({"status": "ready", "model": service.engine.name})


@router.get("/metrics")
async def metrics(service: Service) -> Response:
    return Response(service.exposition(), media_type=CONTENT_TYPE_LATEST)


# ---------------------------------------------------------------------------------------------
# Errors: every exception becomes the typed error reply, with the status from STATUS
# ---------------------------------------------------------------------------------------------


async def _sopd_error(request: Request, e: SopdError) -> JSONResponse:
    return _error(e)


async def _validation_error(request: Request, e: RequestValidationError) -> JSONResponse:
    err = e.errors()[0]
    param = field_path(tuple(x for x in err["loc"] if x != "body"))
    return _error(SopdError(ErrorCode.INVALID_REQUEST, f"{param}: {err['msg']}", param or None))


async def _client_gone(request: Request, e: ClientGone) -> Response:
    return Response(status_code=499)  # nginx's "client closed request": the socket is closed, nobody reads it


async def _internal(request: Request, e: Exception) -> JSONResponse:
    log.exception("internal error")
    return _error(SopdError(ErrorCode.INTERNAL, f"{type(e).__name__}: {e}"))


def add_error_handlers(app: FastAPI) -> None:
    """Every exception of `app` as the typed error reply with its status (`HTTP_STATUS`): the
    teacher's app and the student's (sopd/student_serve.py) map errors in this one place."""
    app.add_exception_handler(SopdError, _sopd_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(ClientGone, _client_gone)
    app.add_exception_handler(Exception, _internal)


# ---------------------------------------------------------------------------------------------
# The app: the service (its model loaded in the background), the router and the error handlers
# ---------------------------------------------------------------------------------------------


GATED = ("/v1/score", "/v1/generate")  # the operations that queue for the device: admitted by `TeacherService.gate`


def create_app(service: TeacherService, token: str | None = None) -> FastAPI:
    """The HTTP frontend of `service`; its lifespan loads the model and drains the queue on exit.
    token: require this bearer token on every path but health and readiness."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loader = asyncio.create_task(service.load())
        yield
        loader.cancel()
        await service.stop()  # drain: queued requests finish before exit

    app = FastAPI(
        title="sopd teacher",
        version="1",
        lifespan=lifespan,
        description="Scores student answers with a frozen teacher: per answer token, the tempered top-k, tail mass, exact entropy and sampled-token log-prob.",
    )
    app.state.service = service
    app.openapi = lambda: _openapi(app, token_required=bool(token))
    app.include_router(router)
    add_error_handlers(app)
    app.add_middleware(AdmissionLimit, gate=service.gate, paths=GATED)  # refused before the body is read
    if token:
        app.add_middleware(BearerAuth, token=token)  # outermost: a caller without the token learns nothing of the load
    return app

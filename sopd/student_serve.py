"""`sopd student serve`: the distilled student as a robot's policy over HTTP.

`POST /v1/act` takes one image (+ optional text) as JSON (protocol/act.py) and answers the
student's five-part answer, its parts and the parsed action. Concurrent requests share one greedy
`generate` call: they queue on the teacher's micro-batcher (teacher_server/batcher.py) at a cost of
one per request, so a batch closes at `max_batch` requests or when its first request has waited
`max_wait_ms`, and the batch runs on one device thread. The socket is bound and `/healthz` answers
before the model loads; `/readyz` turns 200 once it is in memory; SIGTERM drains the queue.

Errors are protocol/errors.py's table (`HTTP_STATUS`), mapped by the teacher's handlers
(`teacher_server.http.add_error_handlers`): a request that is not JSON, lacks `image`, holds no
image or one over the limits is a 4xx naming the field, and the server goes on serving. Past
`--max-queue` requests inside, one more is refused at the door (protocol/admission.py): 503
`overloaded` + Retry-After, before its body is read. With a
token (`--student-token-file`, $SOPD_STUDENT_TOKEN_FILE or $SOPD_STUDENT_TOKEN: protocol/auth.py) every
path but health and readiness needs it (the teacher's `BearerAuth`).

It lives in sopd/ because it composes both sides: the teacher's serving parts and the student's
generation (student_worker/policy.py), which never import each other.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import time
from collections.abc import AsyncIterable, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
import torch
from pydantic import ValidationError

from models.loading import resolve_device
from protocol import auth
from protocol.admission import AdmissionLimit, Gate
from protocol.flags import add_tls_server_flags
from protocol.tls import is_loopback
from protocol.act import ActReply, ActRequest
from protocol.errors import ErrorCode, ErrorReply, SopdError, from_validation_error
from sopd import vllm_flags
from student_worker.policy import PolicyConfig, StudentPolicy
from teacher_server.batcher import Batcher
from teacher_server.http import BearerAuth, add_error_handlers
from teacher_server.images import decode_image
from teacher_server.serve import bind, check_tls_files, scheme, uvicorn_server, write_port_file
from teacher_server.service import load_off_loop, read_body

log = logging.getLogger("sopd.student")
JSON = "application/json"


@dataclass
class StudentServeConfig:
    """The student server: its policy, its limits and its batching, and HTTP's own."""

    policy: PolicyConfig
    host: str = "127.0.0.1"
    port: int = 8100
    token: str | None = field(default=None, repr=False)  # never logged
    ssl_certfile: str | None = None  # HTTPS with this PEM certificate and ...
    ssl_keyfile: str | None = None  # ... its key
    max_batch: int = 8  # requests per `generate` call
    max_wait_ms: float = 20.0  # longest the first request of a batch waits for batch-mates
    max_queue: int = 256  # requests queued or generating before OVERLOADED (503)
    max_body_bytes: int = 32 << 20  # a request body (the image is base64: 4/3 of its bytes)
    max_image_bytes: int = 16 << 20  # the image file
    max_image_pixels: int = 16_777_216  # decoded pixels (bomb guard, read from the header)
    threads: int | None = None  # torch intra-op threads of the device thread (None: torch's default)
    engine: str = "hf"  # hf: batches of one `generate` call (max_batch, max_wait_ms); vllm: vLLM's async engine (sopd/student_vllm.py)
    vllm: object = None  # models.vllm_engine.VllmSettings of the vllm engine (None: its defaults)


class Metrics:
    """What `/metrics` exports: requests by outcome, batch sizes, latency."""

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self.requests = Counter("sopd_student_requests", "Act requests by outcome", ["code"], registry=r)
        self.batch_size = Histogram("sopd_student_batch_requests", "Requests per generate call", buckets=(1, 2, 4, 8, 16, 32), registry=r)
        self.batch_seconds = Histogram("sopd_student_batch_seconds", "Generation time per batch", registry=r)
        self.latency = Histogram("sopd_student_request_seconds", "Request in -> action out, on the server", registry=r)


class StudentService:
    """The policy, its batcher and its metrics; knows nothing of HTTP (the routes below call it).

    policy_factory: builds the policy in `load()` (tests may pass their own)."""

    def __init__(self, config: StudentServeConfig, *, policy_factory: Callable[[PolicyConfig], StudentPolicy] = StudentPolicy,
                 on_load_error: Callable[[str], None] | None = None):
        self.config, self.policy_factory, self.on_load_error = config, policy_factory, on_load_error
        self.metrics = Metrics()
        self.policy: StudentPolicy | None = None
        self.batcher: Batcher | None = None
        self.load_error: str | None = None
        # at most max_queue act requests inside, from arrival to reply; one more refused at the door (503 + Retry-After)
        self.gate = Gate(config.max_queue, retry_after=lambda: self.batcher.retry_after() if self.batcher is not None else 1.0,
                         on_refuse=lambda: self.metrics.requests.labels(code=ErrorCode.OVERLOADED.value).inc(), what="this student server")

    async def load(self) -> None:
        """Load the policy off the event loop (health answers meanwhile), then start the batcher
        (the vllm engine batches continuously itself: no batcher)."""
        factory = self.policy_factory if self.config.engine == "hf" else self._vllm_policy
        policy, self.load_error = await load_off_loop(factory, self.config.policy, self.on_load_error)
        if policy is None or self.config.engine == "vllm":
            self.policy = policy
            if policy is not None:
                log.info("ready: %s (vLLM)", policy.name)
            return
        # torch.set_num_threads sets the calling thread's count: run it on the device thread itself
        threads = self.config.threads
        device = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sopd-student",
                                    initializer=torch.set_num_threads if threads else None, initargs=(threads,) if threads else ())
        m = self.metrics
        self.batcher = Batcher(policy.run, lambda prompt: 1, max_batch_tokens=self.config.max_batch, max_wait_ms=self.config.max_wait_ms,
                               max_queue=self.config.max_queue, executor=device,
                               on_batch=lambda n, _, dt: (m.batch_size.observe(n), m.batch_seconds.observe(dt)))
        self.batcher.start()
        self.policy = policy
        log.info("ready: %s", policy.name)

    def _vllm_policy(self, config: PolicyConfig):
        from models.vllm_engine import VllmSettings
        from sopd.student_vllm import VllmStudentPolicy

        return VllmStudentPolicy(config, self.config.vllm or VllmSettings(), max_image_pixels=self.config.max_image_pixels)

    async def stop(self) -> None:
        """Let what is queued finish, then stop (SIGTERM drains through this)."""
        if self.batcher is not None:
            await self.batcher.stop()
        if self.config.engine == "vllm" and self.policy is not None:
            self.policy.shutdown()  # the server has answered what was inside: the engine core's process goes
        self.policy = self.batcher = None

    def ready_policy(self) -> StudentPolicy:
        if self.policy is None:
            raise SopdError(ErrorCode.NOT_READY, f"model failed to load: {self.load_error}" if self.load_error else "model is still loading")
        return self.policy

    async def act(self, content_type: str, body: bytes | AsyncIterable[bytes], *, declared_size: str | None = None) -> ActReply:
        """One request as it came off the wire -> the student's decision, every outcome counted."""
        t0 = time.perf_counter()
        try:
            if content_type != JSON:
                raise SopdError(ErrorCode.UNSUPPORTED_MEDIA_TYPE, f"content-type {content_type!r}; /v1/act takes {JSON}")
            raw = await read_body(body, declared_size, self.config.max_body_bytes)
            policy, batcher = self.ready_policy(), self.batcher
            try:
                req = ActRequest.model_validate_json(raw)
            except ValidationError as e:
                raise from_validation_error(e) from None
            if len(req.image) > self.config.max_image_bytes:
                raise SopdError(ErrorCode.PAYLOAD_TOO_LARGE, f"image: {len(req.image)} bytes, over the limit of {self.config.max_image_bytes}", "image")
            # The bounded decode (header first: a bomb costs nothing) only checks: `prepare` decodes
            # again, a millisecond next to a generation of seconds.
            await asyncio.to_thread(decode_image, req.image, max_pixels=self.config.max_image_pixels, param="image")
            prompt = await asyncio.to_thread(policy.prepare, req.image, req.text)
            queued = time.perf_counter()
            decision = await (batcher.submit(prompt) if batcher is not None else policy.act(prompt))
        except SopdError as e:
            self.metrics.requests.labels(code=e.code.value).inc()
            raise
        waited = time.perf_counter() - queued
        self.metrics.requests.labels(code="ok").inc()
        self.metrics.latency.observe(time.perf_counter() - t0)
        p = decision.parsed
        return ActReply(request_id=req.request_id, text=decision.text, parts=dict(p.parts), action=p.action, problems=list(p.problems),
                        answer_tokens=decision.answer_tokens, batch_size=decision.batch_size,
                        queue_ms=max(0.0, waited - decision.compute_s) * 1e3, compute_ms=decision.compute_s * 1e3)


# ---- HTTP: decode, call the service, encode ---------------------------------------------------


async def student_service(request: Request) -> StudentService:
    return request.app.state.service


Service = Annotated[StudentService, Depends(student_service)]
router = APIRouter()
_ACT_DOC = {"requestBody": {"required": True, "content": {JSON: {"schema": ActRequest.model_json_schema()}}}}


@router.post("/v1/act", summary="The student's answer and action for one image", response_model=ActReply, openapi_extra=_ACT_DOC,
             responses={400: {"model": ErrorReply}, 413: {"model": ErrorReply}, 503: {"model": ErrorReply}})
async def act(request: Request, service: Service) -> ActReply:
    # The raw body, not a typed parameter: FastAPI would read all of it before any limit applied.
    content_type = request.headers.get("content-type", JSON).split(";")[0].strip()
    return await service.act(content_type, request.stream(), declared_size=request.headers.get("content-length"))


@router.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz")
async def readyz(service: Service) -> Response:
    if service.policy is None:
        return JSONResponse({"status": "failed" if service.load_error else "loading", "error": service.load_error}, status_code=503)
    return JSONResponse({"status": "ready", "model": service.policy.name})


@router.get("/metrics")
async def metrics(service: Service) -> Response:
    return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)


def create_app(service: StudentService, token: str | None = None) -> FastAPI:
    """The HTTP frontend of `service`; its lifespan loads the model and drains the queue on exit."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loader = asyncio.create_task(service.load())
        yield
        loader.cancel()
        await service.stop()

    app = FastAPI(title="sopd student", version="1", lifespan=lifespan,
                  description="The distilled student as a policy: one image in, the five-part answer and its action out.")
    app.state.service = service
    app.include_router(router)
    add_error_handlers(app)
    app.add_middleware(AdmissionLimit, gate=service.gate, paths=("/v1/act",))  # refused before the body is read
    if token:
        app.add_middleware(BearerAuth, token=token, who="this student server",
                           hint=f"send the token of --student-token-file, ${auth.STUDENT_TOKEN_FILE_ENV} or ${auth.STUDENT_TOKEN_ENV}")
    return app


def background_server(config: StudentServeConfig, **kwargs):
    """A real student server on `config`'s host and port, run on a thread (tests, benchmarks):
    the teacher's `BackgroundServer` serving this app; `with` stops it, `.url` is its address."""
    from teacher_server.serve import BackgroundServer

    return BackgroundServer(config, app=create_app(StudentService(config), config.token), **kwargs)


# ---- CLI --------------------------------------------------------------------------------------


EXIT_CODES = """exit codes:
  0  stopped cleanly (SIGTERM or Ctrl-C: the queue drained first)
  1  the model failed to load (the socket was up, /readyz never turned 200)
  2  a wrong argument or an unreadable token file (the message says which)"""


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("serve", help="serve a distilled student as a policy over HTTP (image in, action out)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXIT_CODES)
    p.add_argument("--model", required=True, help="the student folder (a checkpoint's model or a preset)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; use 0.0.0.0 in a container)")
    p.add_argument("--port", type=int, default=8100, help="0 = any free port (see --port-file)")
    p.add_argument("--port-file", type=Path, default=None, help="write the bound port here once listening")
    p.add_argument("--device", default="auto", help="auto (cuda when available, else cpu), cpu, cuda, cuda:1, ...")
    p.add_argument("--dtype", default="auto", choices=["auto", "float32", "bfloat16", "float16"])
    p.add_argument("--max-new-tokens", type=int, default=256, help="answer budget; above the five-part answer's length (default 256)")
    p.add_argument("--engine", default="hf", choices=("hf", "vllm"),
                   help="hf (the default): the requests that arrive together share one generate call (--max-batch, --max-wait-ms); "
                        "vllm: vLLM's async engine, each request joining the running batch as it arrives (continuous batching; "
                        "needs vllm: pip install 'sopd[vllm]'; the --vllm-* flags)")
    p.add_argument("--max-batch", type=int, default=8, help="requests per generate call (default 8)")
    p.add_argument("--max-wait-ms", type=float, default=20.0, help="longest a request waits for batch-mates (default 20)")
    p.add_argument("--max-queue", type=int, default=256, metavar="REQUESTS",
                   help="act requests inside the server at once; one more is refused at once, 503 overloaded + Retry-After (default 256)")
    p.add_argument("--max-image-mb", type=float, default=16.0, help="largest image file (default 16)")
    p.add_argument("--max-image-pixels", type=int, default=16_777_216, help="decoded pixels per image (bomb guard)")
    p.add_argument("--threads", type=int, default=None, help="torch threads of the generating thread (default torch's)")
    p.add_argument("--student-token-file", default=None, metavar="FILE",
                   help=f"require this bearer token (all but /healthz, /readyz); default ${auth.STUDENT_TOKEN_FILE_ENV}, "
                        f"else the token in ${auth.STUDENT_TOKEN_ENV}")
    add_tls_server_flags(p)
    vllm_flags.add_flags(p)
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=serve_main)


def serve_main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        token = auth.read_token(args.student_token_file, env=auth.STUDENT_TOKEN_ENV, file_env=auth.STUDENT_TOKEN_FILE_ENV)
    except auth.TokenError as e:
        log.error("%s", e)
        return 2
    if args.max_new_tokens < 1 or args.max_batch < 1 or args.max_queue < 1:
        log.error("--max-new-tokens, --max-batch and --max-queue must be at least 1")
        return 2
    policy = PolicyConfig(model=args.model, device=resolve_device(args.device), dtype=args.dtype, max_new_tokens=args.max_new_tokens)
    config = StudentServeConfig(policy, host=args.host, port=args.port, token=token, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms,
                                max_queue=args.max_queue, max_image_bytes=int(args.max_image_mb * 2**20), max_image_pixels=args.max_image_pixels, threads=args.threads)
    if (why := check_tls_files(args.ssl_certfile, args.ssl_keyfile)) is not None:
        log.error("%s", why)
        return 2
    config.ssl_certfile, config.ssl_keyfile = args.ssl_certfile, args.ssl_keyfile
    if args.engine == "vllm":
        from models.vllm_engine import available

        if not available():
            log.error("--engine vllm needs vllm: pip install 'sopd[vllm]' (GPU machines), or `make vllm-env` for a CPU venv")
            return 2
        try:
            config.engine, config.vllm = "vllm", vllm_flags.settings_from(args)
        except ValueError as e:
            log.error("%s", e)
            return 2
    if not token and not is_loopback(args.host):
        log.warning("serving on %s without a bearer token: anyone who reaches the port can drive the robot's policy", args.host)
    sock = bind(config.host, config.port)
    if args.port_file:
        write_port_file(args.port_file, sock.getsockname()[1])
    log.info("listening on %s://%s:%d (model loads in the background; /readyz says when)", scheme(config.ssl_certfile), config.host,
             sock.getsockname()[1])
    signal.signal(signal.SIGTERM, lambda signum, frame: None)  # a drained shutdown is a clean one (see teacher_server/serve.py)

    def load_failed(error: str) -> None:  # fail fast: the supervisor should see a replica that cannot load
        server.should_exit = True

    service = StudentService(config, on_load_error=load_failed)
    server = uvicorn_server(create_app(service, token), args.log_level, ssl_certfile=config.ssl_certfile, ssl_keyfile=config.ssl_keyfile)
    server.run(sockets=[sock])
    if service.load_error:
        log.error("model %s failed to load: %s", args.model, service.load_error)
        return 1
    return 0

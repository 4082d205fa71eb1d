"""`sopd teacher serve`: bind the socket, answer health, load the model, serve, drain on SIGTERM.

Also two ways to run one from Python (tests, benchmarks, the demo): `BackgroundServer`, the same
server on a thread of the calling process (a real uvicorn on a real socket, not an in-process ASGI
shortcut), and `teacher_process`, the `sopd teacher serve` command as its own process (no shared
GIL or OpenMP pool with the caller, which matters when a student trains beside it).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import httpx
import uvicorn

from protocol.auth import TOKEN_ENV, TOKEN_FILE_ENV, TokenError, read_token
from protocol.flags import TOKEN_FILE_FLAG, DeprecatedAlias, add_tls_server_flags, add_token_file_flag
from protocol.tls import is_loopback
from models.loading import cpu_threads, resolve_device
from teacher_server.engine import EngineConfig
from teacher_server.http import ServeConfig, create_app
from teacher_server.service import TeacherService

log = logging.getLogger("sopd.teacher")


def bind(host: str, port: int) -> socket.socket:
    """Bind before the model loads, so the port is ours and health answers at once (port 0 = any free)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.set_inheritable(True)
    return sock


# An idle keep-alive connection is closed by the client first: httpx (TeacherClient) drops its own
# after 5 s, uvicorn's default is also 5 s, and with both at 5 s a client reusing a connection just
# as the server closes it gets a ReadError (seen under load in benchmarks/reliability.py), retried
# as a failure that benches a healthy replica.
KEEP_ALIVE_S = 65


def uvicorn_server(app, log_level: str = "info", *, ssl_certfile: str | None = None, ssl_keyfile: str | None = None) -> uvicorn.Server:
    """uvicorn around `app` as every sopd server runs it: its lifespan on (the model loads there),
    30 s to drain on SIGTERM, idle connections kept `KEEP_ALIVE_S`, no access log; HTTPS with
    `ssl_certfile` (PEM, the chain after the server's certificate) and `ssl_keyfile`."""
    return uvicorn.Server(
        uvicorn.Config(app, log_level=log_level, timeout_graceful_shutdown=30, timeout_keep_alive=KEEP_ALIVE_S, access_log=False,
                       lifespan="on", ssl_certfile=ssl_certfile, ssl_keyfile=ssl_keyfile)
    )


def check_tls_files(certfile: str | None, keyfile: str | None) -> str | None:
    """Why --ssl-certfile/--ssl-keyfile cannot serve (one line), or None: both or neither, readable,
    a certificate and its key (loaded once here so a bad pair fails at start-up, not per handshake)."""
    if (certfile is None) != (keyfile is None):
        return "--ssl-certfile and --ssl-keyfile go together: give both, or neither for plain HTTP"
    if certfile is None:
        return None
    import ssl

    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(certfile, keyfile)
    except (OSError, ssl.SSLError) as e:
        return f"--ssl-certfile {certfile} / --ssl-keyfile {keyfile}: {getattr(e, 'strerror', None) or e}"
    return None


def scheme(certfile: str | None) -> str:
    return "https" if certfile else "http"


def write_port_file(path: Path, port: int) -> None:
    """The bound port, written whole (a temp file renamed) so a reader never sees half of it."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(str(port))
    tmp.rename(path)


class BackgroundServer:
    """A real teacher server on a free loopback port, run on a thread; `with` stops it.

    app: serve this app instead of the teacher's on `config`'s host and port (the student's server,
    sopd/student_serve.py); it must answer `/readyz` as the teacher's does."""

    def __init__(self, config: ServeConfig, *, ready_timeout: float = 120.0, log_level: str = "warning", app=None):
        self.sock = bind(config.host, config.port)
        self.port = self.sock.getsockname()[1]
        certfile, keyfile = getattr(config, "ssl_certfile", None), getattr(config, "ssl_keyfile", None)
        self.url = f"{scheme(certfile)}://{config.host}:{self.port}"
        self.service = TeacherService(config) if app is None else None
        self.server = uvicorn_server(app or create_app(self.service, config.token), log_level, ssl_certfile=certfile, ssl_keyfile=keyfile)
        self.server.install_signal_handlers = lambda: None  # not the main thread
        self.loop: asyncio.AbstractEventLoop | None = None  # the serving loop (another frontend of `service` runs on it)

        async def serve() -> None:
            self.loop = asyncio.get_running_loop()
            await self.server.serve(sockets=[self.sock])

        self.thread = threading.Thread(target=lambda: asyncio.run(serve()), daemon=True)
        self.thread.start()
        self._wait_ready(ready_timeout)

    def _wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                r = httpx.get(self.url + "/readyz", timeout=2.0, verify=False)  # our own server on loopback: readiness, not trust
                if r.status_code == 200:
                    return
                if r.json().get("status") == "failed":
                    raise RuntimeError(f"teacher failed to load: {r.json().get('error')}")
            except httpx.TransportError:
                pass
            if not self.thread.is_alive():
                raise RuntimeError("teacher server thread exited during start-up")
            time.sleep(0.05)
        raise TimeoutError(f"teacher at {self.url} not ready after {timeout}s")

    @property
    def app(self):
        return self.server.config.app

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)
        self.sock.close()

    def __enter__(self) -> "BackgroundServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def teacher_process(
    model: str | Path, *, args: Sequence[str] = (), env: dict[str, str] | None = None, log: Path | None = None, timeout: float = 120.0,
    on_spawn: Callable[[subprocess.Popen], None] | None = None,
) -> Iterator[str]:
    """`sopd teacher serve --model MODEL --port 0 ARGS...` as a child process; yields its URL once
    /readyz answers 200, and stops it with SIGTERM (it drains, then exits 0) when the block ends,
    or within a second or two of this process dying without ending it (`_end_with_parent`).
    `on_spawn` gets the process as soon as it starts (to signal it, or read its exit code)."""
    if "--no-http" in args:  # it would write no port file: the wait below would last the whole timeout
        raise ValueError("teacher_process waits for the HTTP port; a --no-http replica is ready when its zenoh liveliness token appears")
    with tempfile.TemporaryDirectory(prefix="sopd-teacher-") as tmp:
        port_file = Path(tmp) / "port"
        cmd = [sys.executable, "-m", "sopd.cli", "teacher", "serve", "--model", str(model), "--port", "0",
               "--port-file", str(port_file), "--log-level", "warning", *args]
        out = open(log, "w") if log else subprocess.DEVNULL
        proc = subprocess.Popen(cmd, env={**os.environ, **(env or {}), PARENT_ENV: str(os.getpid())}, stdout=out,
                                stderr=subprocess.STDOUT if log else None)
        if on_spawn is not None:
            on_spawn(proc)
        try:
            deadline = time.monotonic() + timeout
            while True:
                if proc.poll() is not None:
                    tail = log.read_text()[-2000:] if log else ""
                    raise RuntimeError(f"sopd teacher serve exited with {proc.returncode} during start-up\n{tail}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"sopd teacher serve not ready after {timeout:.0f}s")
                if port_file.exists():
                    url = f"{'https' if '--ssl-certfile' in args else 'http'}://127.0.0.1:{port_file.read_text().strip()}"
                    try:  # (readiness of the child we started on loopback, not trust: its certificate is not checked here)
                        if httpx.get(url + "/readyz", timeout=2.0, verify=False).status_code == 200:
                            break
                    except httpx.TransportError:
                        pass
                time.sleep(0.1)
            yield url
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if log:
                out.close()


# ---- CLI --------------------------------------------------------------------------------------


EXIT_CODES = """exit codes:
  0  stopped cleanly (SIGTERM or Ctrl-C: the queue drained first)
  1  the model failed to load (the socket was up, /readyz never turned 200)
  2  a wrong argument, an unreadable token file, or the port already in use (one line says which)"""

LOG_LEVELS = ("critical", "error", "warning", "info", "debug")


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("serve", help="serve a frozen teacher over HTTP", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXIT_CODES)
    p.add_argument("--model", required=True, help="model folder (Hugging Face format) or hub id")
    p.add_argument("--served-model-name", default=None, metavar="NAME",
                   help="the model's name in /v1/info, the zenoh keys and a pool's identity (clients refuse a replica serving "
                        "another name); default: the --model folder's name or the hub id. Name each checkpoint you serve")
    p.add_argument("--revision", default=None)
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; use 0.0.0.0 in a container)")
    p.add_argument("--port", type=int, default=8000, help="0 = any free port (see --port-file)")
    p.add_argument("--port-file", type=Path, default=None, help="write the bound port here once listening")
    p.add_argument("--dtype", default="auto", choices=["auto", "float32", "bfloat16", "float16"])
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    p.add_argument("--threads", type=int, default=0, metavar="N",
                   help="torch intra-op threads on the CPU (0 = $OMP_NUM_THREADS if set, else half the cores: a trainer on "
                        "this machine gets the other half, see README 'Threads')")
    p.add_argument("--max-seq-len", type=int, default=None, help="prompt + answer tokens (default: the model's, capped at 32768)")
    p.add_argument("--max-top-k", type=int, default=256)
    p.add_argument("--max-answers", type=int, default=64, help="answers per request")
    p.add_argument("--max-images", type=int, default=16, help="images per request")
    p.add_argument("--max-image-pixels", type=int, default=16_777_216, help="decoded pixels per image (bomb guard)")
    p.add_argument("--max-batch-tokens", type=int, default=16_384, help="token budget of one device batch")
    p.add_argument("--max-new-tokens", type=int, default=512, help="longest answer of POST /v1/generate (reported in /v1/info limits)")
    p.add_argument("--max-wait-ms", type=float, default=2.0, help="longest a request waits for batch-mates")
    p.add_argument("--max-group-wait-ms", type=float, default=50.0,
                   help="longest a batch holding part of a request group (a trainer's micro-batch) waits for the rest (reported in /v1/info limits)")
    p.add_argument("--max-queue", type=int, default=1024, metavar="REQUESTS",
                   help="requests queued or on the device; past it 503 overloaded + Retry-After (reported in /v1/info limits)")
    p.add_argument("--max-queue-tokens", type=int, default=None, metavar="TOKENS",
                   help="tokens (prompt x answers) queued or on the device; past it 503 overloaded + Retry-After (default: no token bound)")
    p.add_argument("--max-body-mb", type=float, default=256.0)
    p.add_argument("--chunk-positions", type=int, default=256, help="positions per [chunk, V] head+reduction")
    p.add_argument("--image-cache-mb", type=float, default=2048.0)
    p.add_argument("--feature-cache-entries", type=int, default=256, metavar="IMAGES",
                   help="vision-tower outputs kept on the device, by image hash (0: recompute every image; docs/DEPLOY.md sizes it)")
    p.add_argument("--deterministic", action="store_true",
                   help="batch-invariant replies: each request (and image) computed alone, so a reply does not depend on which requests "
                        "shared its batch and two identical training runs through this teacher log identical losses; costs the batching "
                        "(benchmarks/reliability.py measures it)")
    p.add_argument("--share-prompt", default="auto", choices=["auto", "always", "never"],
                   help="compute a prompt once for its n answers (KV cache); auto = when it saves >20%% of tokens")
    add_token_file_flag(p, help=f"require the bearer token in FILE on HTTP (all but /healthz, /readyz); default ${TOKEN_FILE_ENV}, else the token in ${TOKEN_ENV}")
    p.add_argument("--token-file", dest="teacher_token_file", action=DeprecatedAlias, new=TOKEN_FILE_FLAG, metavar="FILE")
    add_tls_server_flags(p)
    p.add_argument("--log-level", default="info", type=str.lower, choices=LOG_LEVELS)
    z = p.add_argument_group("zenoh", "serve over zenoh too (protocol/zenoh_transport.py has the keys); any of these turns it on")
    z.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447 (repeatable)")
    z.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT", help="a router or peer, e.g. tcp/10.0.0.2:7447 (repeatable)")
    z.add_argument("--zenoh-mode", default="peer", choices=["peer", "client"])
    z.add_argument("--zenoh-config", default=None, metavar="FILE", help="a zenoh JSON5 config (auth, TLS, buffers), passed through")
    z.add_argument("--replica-id", default=None, help="this replica's key chunk (default HOSTNAME-PID)")
    z.add_argument("--no-http", action="store_true", help="serve over zenoh only (no HTTP socket)")
    p.set_defaults(func=serve_main)


PARENT_ENV = "SOPD_TEACHER_PARENT_PID"  # set by `teacher_process`: this replica ends with that process


def _end_with_parent() -> None:
    """A replica started by `teacher_process` gets SIGTERM (and drains) once the process that started
    it has died, however it died: a SIGTERM or SIGKILL to a benchmark or the demo runs no `finally`,
    and would otherwise leave the replica holding its port and a core. A thread watches for this
    process being re-parented, once a second (Linux's PR_SET_PDEATHSIG would fire when the starting
    *thread* ends, and pools start replicas from worker threads)."""
    parent = os.environ.pop(PARENT_ENV, None)  # popped: not inherited by anything this replica starts
    if not parent:
        return
    parent_pid = int(parent)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        log.warning("the process that started this replica (%s) has ended: stopping", parent)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="sopd-parent-watch", daemon=True).start()


def serve_main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    _end_with_parent()
    if resolve_device(args.device) == "cpu":
        import torch

        torch.set_num_threads(cpu_threads(args.threads, share=2))
        log.info("%d torch threads of %d cores", torch.get_num_threads(), os.cpu_count() or 1)
    engine = EngineConfig(
        model=args.model,
        dtype=args.dtype,
        device=args.device,
        revision=args.revision,
        max_seq_len=args.max_seq_len,
        max_top_k=args.max_top_k,
        max_answers=args.max_answers,
        max_images=args.max_images,
        max_image_pixels=args.max_image_pixels,
        max_batch_tokens=args.max_batch_tokens,
        chunk_positions=args.chunk_positions,
        image_cache_bytes=int(args.image_cache_mb * 2**20),
        feature_cache_entries=args.feature_cache_entries,
        share_prompt=args.share_prompt,
        max_new_tokens=args.max_new_tokens,
        served_model_name=args.served_model_name,
        deterministic=args.deterministic,
    )
    try:
        token = read_token(args.teacher_token_file)
    except TokenError as e:
        log.error("%s", e)
        return 2
    if args.max_queue < 1 or (args.max_queue_tokens is not None and args.max_queue_tokens < 1):
        log.error("--max-queue and --max-queue-tokens must be at least 1")
        return 2
    if args.feature_cache_entries < 0:
        log.error("--feature-cache-entries must be 0 or more, got %d", args.feature_cache_entries)
        return 2
    config = ServeConfig(engine, host=args.host, port=args.port, max_body_bytes=int(args.max_body_mb * 2**20), max_wait_ms=args.max_wait_ms,
                         max_group_wait_ms=args.max_group_wait_ms, max_queue=args.max_queue, max_queue_tokens=args.max_queue_tokens, token=token)
    if token:
        log.info("HTTP requires a bearer token (all but /healthz and /readyz)")  # never the token itself
    elif not args.no_http and not is_loopback(args.host):
        log.warning("serving on %s without a bearer token: anyone who reaches the port can use it (%s or $%s)", args.host, TOKEN_FILE_FLAG, TOKEN_ENV)
    if (why := check_tls_files(args.ssl_certfile, args.ssl_keyfile)) is not None:
        log.error("%s", why)
        return 2
    config.ssl_certfile, config.ssl_keyfile = args.ssl_certfile, args.ssl_keyfile
    zenoh_on = bool(args.zenoh_listen or args.zenoh_connect or args.zenoh_config)
    if args.no_http and not zenoh_on:
        log.error("--no-http needs zenoh: give --zenoh-listen, --zenoh-connect or --zenoh-config")
        return 2
    if args.no_http:
        return _serve_zenoh(args, TeacherService(config), None)
    try:
        sock = bind(config.host, config.port)
    except OSError as e:  # in use, or not an address of this machine: one line, not a traceback
        why = "is already in use (another teacher?)" if e.errno == errno.EADDRINUSE else f"cannot be bound: {e.strerror or e}"
        log.error("port %d on %s %s; pick another --port, or --port 0 for any free one", config.port, config.host, why)
        return 2
    port = sock.getsockname()[1]
    if args.port_file:
        write_port_file(args.port_file, port)
    log.info("listening on %s://%s:%d (model loads in the background; /readyz says when)", scheme(config.ssl_certfile), config.host, port)
    # uvicorn drains on SIGTERM, restores the previous handler and re-raises the signal; with the
    # default handler that is exit -15. A drained shutdown is a clean one: make the re-raise a no-op.
    signal.signal(signal.SIGTERM, lambda signum, frame: None)

    def load_failed(error: str) -> None:
        # Fail fast: a replica that cannot load its model should exit so its supervisor sees it,
        # not sit there answering 503 forever.
        server.should_exit = True

    service = TeacherService(config, on_load_error=load_failed)
    server = uvicorn_server(create_app(service, config.token), args.log_level, ssl_certfile=config.ssl_certfile, ssl_keyfile=config.ssl_keyfile)
    if zenoh_on:
        return _serve_zenoh(args, service, (server, sock))
    server.run(sockets=[sock])
    if service.load_error:
        log.error("model %s failed to load: %s", args.model, service.load_error)
        return 1
    return 0


def _serve_zenoh(args: argparse.Namespace, service: TeacherService, http: tuple[uvicorn.Server, socket.socket] | None) -> int:
    """Serve `service` over zenoh, beside HTTP (`http` = the server and its socket) or alone: one
    engine, one batcher, one loop. On shutdown the token goes first, then the queue drains, then
    the replies already computed go out, then the session closes."""
    from teacher_server.zenoh_server import ZenohReplica

    try:
        replica = ZenohReplica(service, mode=args.zenoh_mode, listen=args.zenoh_listen, connect=args.zenoh_connect,
                               config_file=args.zenoh_config, replica_id=args.replica_id)
    except (ConnectionError, ValueError) as e:
        log.error("%s", e)
        return 2

    async def main() -> None:
        stopping = asyncio.Event()  # set on SIGTERM / SIGINT (zenoh alone), uvicorn's should_exit or a load failure
        ready = asyncio.create_task(replica.run_when_ready())

        async def watch() -> None:  # uvicorn (or our handler) sets should_exit on SIGTERM / load failure
            while not (http and http[0].should_exit) and not stopping.is_set() and not service.load_error:
                await asyncio.sleep(0.05)
            replica.withdraw()
            stopping.set()

        watcher = asyncio.create_task(watch())
        try:
            if http:
                await http[0].serve(sockets=[http[1]])  # its lifespan loads the model and drains the queue
            else:
                loop = asyncio.get_running_loop()
                for sig in (signal.SIGTERM, signal.SIGINT):
                    loop.add_signal_handler(sig, stopping.set)
                loader = asyncio.create_task(service.load())
                await stopping.wait()
                loader.cancel()
                await service.stop()
        finally:
            ready.cancel()
            watcher.cancel()
            replica.withdraw()
            await replica.drain()
            replica.close()

    asyncio.run(main())
    if service.load_error:
        log.error("model %s failed to load: %s", args.model, service.load_error)
        return 1
    return 0

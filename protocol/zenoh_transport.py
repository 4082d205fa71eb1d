"""The zenoh transport: key layout, session config, and the client's view of a pool of replicas.

Keys (one set per replica, so a client chooses which replica computes; several queryables on one
key would all compute and one reply would be kept):

    sopd/teacher/<model>/<replica>/score|info|vocab|tokenize|detokenize|stats   queryables
    sopd/teacher/<model>/<replica>/live/<vocab_size>/<fingerprint[:16]>         liveliness token

A client opens one session (client mode) to the address it was given, subscribes to the tokens
(with history, so replicas that are already up are reported at once) and adds or drops replicas
as tokens appear and vanish. Score bodies are the same binary frames as over HTTP; info, vocab,
tokenize and detokenize are the same JSON. Errors come back as `reply_err` with the JSON error
body. Queries are sent with congestion control BLOCK (replies inherit the query's QoS, so a large
reply waits for buffers rather than being dropped), an explicit timeout, and the largest reply
this session may receive, which the replica checks before it replies: zenoh drops a message over
`transport/link/rx/max_message_size` silently.

Configuration: a zenoh JSON5 file (`ZENOH_CONFIG`, or `zenoh_config=` / `--zenoh-config`) is
passed through as is (auth with `transport/auth/usrpwd`, TLS with `tls/host:port` endpoints and
`transport/link/tls`); without one, multicast scouting is off and endpoints are explicit.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import re
import socket
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import zenoh

from protocol.errors import TransportFailure

log = logging.getLogger(__name__)
ROOT = "sopd/teacher"
OPS = ("score", "generate", "info", "vocab", "tokenize", "detokenize", "stats")
DEFAULT_MAX_MESSAGE = 1 << 30  # zenoh's default transport/link/rx/max_message_size


def slug(name: str) -> str:
    """A key chunk from a model name or replica id: zenoh chunks cannot hold / * $ ? # or be empty."""
    out = re.sub(r"[^A-Za-z0-9._=-]+", "_", name).strip("_")
    return out or "_"


def replica_prefix(model: str, replica: str) -> str:
    return f"{ROOT}/{slug(model)}/{slug(replica)}"


def token_key(prefix: str, vocab_size: int, fingerprint_sha256: str) -> str:
    return f"{prefix}/live/{vocab_size}/{fingerprint_sha256[:16]}"


@dataclass(frozen=True)
class Announced:
    """What a replica's liveliness token says about it."""

    prefix: str  # sopd/teacher/<model>/<replica>
    model: str
    replica: str
    vocab_size: int
    fingerprint: str  # first 16 hex digits of the tokenizer fingerprint

    @classmethod
    def parse(cls, key: str) -> "Announced | None":
        parts = key.split("/")
        if len(parts) != 7 or "/".join(parts[:2]) != ROOT or parts[4] != "live" or not parts[5].isdigit():
            return None
        return cls("/".join(parts[:4]), parts[2], parts[3], int(parts[5]), parts[6])


# ---- configuration ------------------------------------------------------------------------------


def make_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    file: str | os.PathLike | None = None,
) -> zenoh.Config:
    """A session config: the file as given (or zenoh's defaults with multicast scouting off), then
    the explicit mode and endpoints on top."""
    if file is not None:
        try:
            config = zenoh.Config.from_file(str(file))
        except Exception as e:  # noqa: BLE001 - zenoh raises its own ZError
            raise ValueError(f"zenoh config {file}: {e}") from None
    else:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("mode", json.dumps(mode))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


def open_session(config: zenoh.Config, endpoints: Sequence[str] = ()) -> zenoh.Session:
    """`zenoh.open` with an error that says what failed: unreachable, or refused (authentication)."""
    try:
        return zenoh.open(config)
    except Exception as e:  # noqa: BLE001 - ZError carries only a message
        raise ConnectionError(f"zenoh: could not open a session to {', '.join(endpoints) or 'the network'}: {_why(endpoints)} ({e})") from None


def _why(endpoints: Sequence[str]) -> str:
    """Tell 'nothing listens there' from 'it listens but refused us' for tcp/tls endpoints."""
    for ep in endpoints:
        m = re.match(r"^(?:tcp|tls)/(.+):(\d+)$", ep.split("#")[0])
        if not m:
            continue
        try:
            socket.create_connection((m.group(1).strip("[]"), int(m.group(2))), timeout=2).close()
        except OSError:
            continue
        return (f"{ep} accepts connections but refused the zenoh session: authentication failed "
                "(check transport/auth/usrpwd user and password in the zenoh config) or the TLS settings do not match")
    return "nothing answers there (is the router or replica up, and the endpoint right?)"


def max_message_size(config: zenoh.Config) -> int:
    try:
        return int(json.loads(config.get_json("transport/link/rx/max_message_size")))
    except Exception:  # noqa: BLE001 - absent in some versions: zenoh's default applies
        return DEFAULT_MAX_MESSAGE


# ---- sessions closed at exit --------------------------------------------------------------------
# Close every session this module opened when the interpreter exits, whoever forgot to. (atexit
# runs after non-daemon threads are joined: sessions with Python callbacks, which zenoh runs on
# non-daemon threads, must be closed explicitly, as `sopd teacher serve` does.)

_open_sessions: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    for s in list(_open_sessions):
        try:
            s.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


def track(obj) -> None:
    _open_sessions.add(obj)


# ---- the client's view of a pool ----------------------------------------------------------------


class NoReply(TransportFailure):
    """A query to one replica ended without a reply: it went away, timed out, or the reply was dropped."""


@dataclass
class Reply:
    ok: bool
    content: bytes
    content_type: str


class ZenohPool:
    """One session to a zenoh network; reports replicas as their tokens appear and vanish.

    `on_change(pool, announced, alive)` is called from the pool's reader thread (and from the
    constructor, for the replicas already up); keep it short.
    """

    def __init__(self, endpoint: str, on_change: Callable[["ZenohPool", Announced, bool], None], *, config_file: str | None = None, key: str = f"{ROOT}/**"):
        self.endpoint = endpoint
        file = config_file or os.environ.get(zenoh.Config.DEFAULT_CONFIG_PATH_ENV) or None
        config = make_config(mode="client", connect=[endpoint], file=file)
        self.max_reply = max_message_size(config)
        self.session = open_session(config, [endpoint])
        track(self)
        self.on_change = on_change
        # A channel read by a daemon thread of ours, not a Python callback: zenoh runs callbacks
        # on non-daemon threads of its own, and the interpreter waits for those before atexit
        # handlers run, so a client that never calls close() would never exit.
        self._sub = self.session.liveliness().declare_subscriber(key, history=True)
        self._reader = threading.Thread(target=self._read, name="sopd-zenoh-liveliness", daemon=True)
        self._reader.start()
        # The subscriber's history arrives asynchronously; a liveliness get answers before we return,
        # so replicas that are up now are known to the first request.
        for r in self.session.liveliness().get(key, timeout=2.0):
            if r.ok is not None:
                self._seen(str(r.ok.key_expr), True)

    def _read(self) -> None:
        """Report every token that appears or vanishes, until the session closes. A callback that
        raises is logged and the next sample read: one bad callback must not end discovery."""
        try:
            for sample in self._sub.handler:
                try:
                    self._seen(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                except Exception:  # noqa: BLE001 - the callback's bug, not the pool's: log it and go on
                    log.exception("zenoh: on_change failed for %s; discovery goes on", sample.key_expr)
        except Exception as e:  # noqa: BLE001 - zenoh ends the channel with an error when the session closes
            if not self.session.is_closed():
                log.warning("zenoh: liveliness discovery on %s ended: %s: %s", self.endpoint, type(e).__name__, e)

    def _seen(self, key: str, alive: bool) -> None:
        # A replica that dies has its pending queries ended by zenoh (no reply) as its session goes:
        # they are retried elsewhere. One that withdraws its token to drain still answers them.
        a = Announced.parse(key)
        if a is not None:
            self.on_change(self, a, alive)

    def request(self, prefix: str, op: str, body: bytes, content_type: str, timeout: float) -> Reply:
        """One query to one replica; raises NoReply when none comes."""
        t0 = time.monotonic()
        try:
            replies = self.session.get(
                f"{prefix}/{op}?max_reply={self.max_reply};timeout={timeout:g}",  # past `timeout` the replica drops it unscored
                payload=body,
                encoding=content_type,
                timeout=timeout,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for r in replies:
                if r.ok is not None:
                    return Reply(True, r.ok.payload.to_bytes(), str(r.ok.encoding))
                return Reply(False, r.err.payload.to_bytes(), str(r.err.encoding))
        except zenoh.ZError as e:
            raise NoReply(f"{prefix}/{op}: {e}") from None
        waited = time.monotonic() - t0
        if waited >= timeout * 0.99:
            raise NoReply(f"{prefix}/{op}: no reply within the {timeout:g}s request timeout")
        raise NoReply(f"{prefix}/{op}: the query ended without a reply after {waited:.2f}s (the replica went away, or a "
                      f"reply over transport/link/rx/max_message_size = {self.max_reply} bytes was dropped)")

    def close(self) -> None:
        if not self.session.is_closed():
            self._sub.undeclare()
            self.session.close()


# ---- a router in this process -------------------------------------------------------------------


class Router:
    """A zenoh router in this process (`sopd router`, tests, benchmarks); `with` closes it."""

    def __init__(self, listen: Sequence[str], *, config_file: str | None = None):
        self.listen = list(listen)
        self.session = open_session(make_config(mode="router", listen=self.listen, file=config_file), self.listen)
        track(self)

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> "Router":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def free_endpoint(host: str = "127.0.0.1") -> str:
    """tcp/HOST:PORT on a port free right now (tests and benchmarks)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"

"""Admission at the door: a bound on the requests inside a server, the next one refused at once.

A server that lets every request in holds the excess in its accept backlog and its handlers, and
its refusals wait as long as its answers (measured: 128 clients against `--max-queue 8`, refusals'
p99 1.0 s, answered p99 1.7 s). `Gate` counts the requests of the heavy operations (score,
generate, act) from the moment they arrive until their reply is sent, and refuses one more with
the typed `overloaded` error and its `retry_after_s` before a byte of its body is read, rendered
or decoded. `AdmissionLimit` is the gate as ASGI middleware in front of an app (uvicorn's own
`--limit-concurrency` answers a bare 503 without Retry-After or our error body); the teacher's
zenoh queryables take the same gate, so a replica's bound holds across its transports.

Every server of the project uses it: the teacher (`sopd teacher serve`, sized from `--max-queue`)
and the student's (`sopd student serve`). A gate lives on one event loop: no lock is needed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection

from protocol.errors import HTTP_STATUS, ErrorCode, ErrorReply, SopdError


def retry_after_header(seconds: float | None) -> str:
    """HTTP's Retry-After for a wait of `seconds`: whole seconds (RFC 9110), at least 1; the
    error body's `retry_after_s` carries the precise figure."""
    return str(max(1, math.ceil(seconds)) if seconds is not None else 1)


class Gate:
    """At most `limit` requests inside at once. `retry_after()`: the seconds a refused client is
    told to wait (the server's estimate of its queue's drain time); `on_refuse()`: counts one."""

    def __init__(self, limit: int, *, retry_after: Callable[[], float] = lambda: 1.0, on_refuse: Callable[[], None] | None = None,
                 what: str = "this server"):
        if limit < 1:
            raise ValueError(f"an admission limit must be at least 1, got {limit}")
        self.limit, self.retry_after, self.on_refuse, self.what = limit, retry_after, on_refuse, what
        self.inside = 0
        self.refused = 0

    def enter(self) -> None:
        """Count one request in, or raise the `overloaded` SopdError (with its retry_after)."""
        if self.inside >= self.limit:
            self.refused += 1
            if self.on_refuse is not None:
                self.on_refuse()
            wait = self.retry_after()
            raise SopdError(ErrorCode.OVERLOADED, f"busy: the queue is full ({self.inside} requests inside {self.what}, its limit); "
                            f"retry after {wait:.2f}s or on another replica", retry_after=wait)
        self.inside += 1

    def leave(self) -> None:
        self.inside -= 1


class AdmissionLimit:
    """ASGI middleware: requests to `paths` pass `gate` first; a refused one is answered 503
    `overloaded` + Retry-After before the app (or its body) is touched. Other paths (health,
    metrics, info) are never held back: a busy replica still says how it is."""

    def __init__(self, app, gate: Gate, paths: Collection[str]):
        self.app, self.gate, self.paths = app, gate, frozenset(paths)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] not in self.paths:
            return await self.app(scope, receive, send)
        try:
            self.gate.enter()
        except SopdError as e:
            return await send_error(send, e)
        try:
            await self.app(scope, receive, send)
        finally:
            self.gate.leave()


async def send_error(send, e: SopdError) -> None:
    """The typed error reply of `e` as a raw ASGI response (no framework in the way)."""
    body = ErrorReply(error=e.info).model_dump_json().encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if e.code in (ErrorCode.NOT_READY, ErrorCode.OVERLOADED):
        headers.append((b"retry-after", retry_after_header(e.retry_after).encode()))
    await send({"type": "http.response.start", "status": HTTP_STATUS[e.code], "headers": headers})
    await send({"type": "http.response.body", "body": body})

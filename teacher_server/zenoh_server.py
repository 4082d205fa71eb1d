"""The zenoh transport of a replica: queryables on its own keys and a liveliness token.

A transport over `TeacherService` (service.py), as HTTP is: the same service object, on the
same event loop, with the same binary frames, so one engine, batcher and metrics serve both.
zenoh calls each queryable's callback on one thread of its own, so a callback only hands the
query to the event loop; the service renders and encodes on the loop's thread pool and scores in
its batcher. The keys and the token are declared once the model is ready, and
undeclared first on shutdown, so clients stop choosing this replica before it drains.

Busy: an `overloaded` error reply (the typed ErrorReply, its `retry_after_s` in place of HTTP's
Retry-After header); a query's `timeout` parameter (the seconds its client waits) drops it
unscored once passed, as HTTP's `x-sopd-timeout` header does.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
from collections.abc import Sequence

import zenoh

from protocol import codec
from protocol.errors import ErrorCode, ErrorReply, SopdError, from_validation_error
from protocol.schema import DetokenizeRequest, TokenizeRequest
from protocol.zenoh_transport import OPS, make_config, open_session, replica_prefix, token_key, track
from pydantic import ValidationError
from teacher_server.service import TeacherService

log = logging.getLogger("sopd.teacher.zenoh")
GATED = ("score", "generate")  # the operations that queue for the device (TeacherService.gate)


def default_replica_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


class ZenohReplica:
    """Serve `service` over zenoh until `close()`."""

    def __init__(self, service: TeacherService, *, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: str | None = None, replica_id: str | None = None):
        self.service = service
        self.replica_id = replica_id or default_replica_id()
        self.session = open_session(make_config(mode=mode, listen=listen, connect=connect, file=config_file), [*connect, *listen])
        track(self)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.prefix: str | None = None
        self._declared: list = []
        self._tasks: set[asyncio.Task] = set()

    async def run_when_ready(self) -> None:
        """Wait for the model, then declare the keys and the token (a task on the serving loop)."""
        self.loop = asyncio.get_running_loop()
        while self.service.engine is None:
            if self.service.load_error:
                return
            await asyncio.sleep(0.05)
        info = self.service.info()
        self.prefix = replica_prefix(info.model, self.replica_id)
        for op in OPS:
            self._declared.append(self.session.declare_queryable(f"{self.prefix}/{op}", self._callback(op)))
        key = token_key(self.prefix, info.vocab_size, info.tokenizer.sha256)
        self._declared.append(self.session.liveliness().declare_token(key))
        log.info("zenoh: serving %s on %s/{%s}", info.model, self.prefix, ",".join(OPS))

    def _callback(self, op: str):
        def on_query(query: zenoh.Query) -> None:  # zenoh's thread: hand over, return at once
            self.loop.call_soon_threadsafe(self._start, op, query)

        return on_query

    def _start(self, op: str, query: zenoh.Query) -> None:
        task = self.loop.create_task(self._answer(op, query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(self, op: str, query: zenoh.Query) -> None:
        key = f"{self.prefix}/{op}"  # reply on our own key, not the query's
        gated = False
        try:
            try:
                if op in GATED:  # the HTTP requests' gate: one bound per replica, whatever the transport
                    self.service.gate.enter()
                    gated = True
                payload, content_type = await self._handle(op, query)
                limit = query.parameters.get("max_reply")
                if limit and limit.isdigit() and len(payload) > int(limit):
                    raise SopdError(ErrorCode.PAYLOAD_TOO_LARGE, f"the reply is {len(payload)} bytes, over the client's zenoh "
                                    f"transport/link/rx/max_message_size of {limit}; raise it in the client's zenoh config or ask for less")
                query.reply(key, payload, encoding=content_type)
            except SopdError as e:
                query.reply_err(ErrorReply(error=e.info).model_dump_json().encode(), encoding=codec.JSON)
            except Exception as e:  # noqa: BLE001 - every query gets an answer
                log.exception("zenoh %s failed", op)
                err = SopdError(ErrorCode.INTERNAL, f"{type(e).__name__}: {e}")
                query.reply_err(ErrorReply(error=err.info).model_dump_json().encode(), encoding=codec.JSON)
        finally:
            if gated:
                self.service.gate.leave()
            query.drop()  # keep no reference: the client's get ends when every replica drops it

    async def _handle(self, op: str, query: zenoh.Query) -> tuple[bytes, str]:
        """Decode the query, call the service, encode: (payload, its encoding)."""
        service = self.service
        body = query.payload.to_bytes() if query.payload is not None else b""
        timeout = query.parameters.get("timeout")
        if op == "score":  # the body limit is checked, and every outcome counted, by the service
            content_type = str(query.encoding).split(";")[0].strip() if query.encoding is not None else codec.BINARY
            frame = await service.score_frame(content_type, body, timeout=timeout)
            return frame.payload, frame.media_type
        if op == "generate":  # JSON, as over HTTP; the same checks and counts
            return await service.generate_json(codec.JSON, body, timeout=timeout), codec.JSON
        service.check_body_size(len(body))
        if op == "stats":
            return json.dumps(service.stats()).encode(), codec.JSON
        if op == "info":
            reply = service.info()
        elif op == "vocab":
            reply = service.vocab()
        elif op == "tokenize":
            reply = service.tokenize(_parse(TokenizeRequest, body))
        else:
            reply = service.detokenize(_parse(DetokenizeRequest, body))
        return reply.model_dump_json().encode(), codec.JSON

    def withdraw(self) -> None:
        """Undeclare the token and the keys: clients drop this replica and send nothing new."""
        for d in reversed(self._declared):
            d.undeclare()
        self._declared.clear()

    async def drain(self, timeout: float = 30.0) -> None:
        """Let the queries already handed to the loop send their replies."""
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=timeout)

    def close(self) -> None:
        self.withdraw()
        if not self.session.is_closed():
            self.session.close()


def _parse(model, body: bytes):
    try:
        return model.model_validate_json(body)
    except ValidationError as e:
        raise from_validation_error(e) from None

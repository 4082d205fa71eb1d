"""The zenoh transport of a replica: queryables on its own keys and a liveliness token.

The same service as HTTP, not a second one: it serves the engine, batcher and metrics that the
HTTP app loaded (`app.state.sopd`), on the same event loop, with the same binary frames. zenoh
calls each queryable's callback on one thread of its own, so a callback only hands the query to
the event loop; decoding, rendering and encoding run on the loop's thread pool and scoring in
the batcher, as for HTTP. The keys and the token are declared once the model is ready, and
undeclared first on shutdown, so clients stop choosing this replica before it drains.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import time
from collections.abc import Sequence

import zenoh

from protocol import codec
from protocol.load import load
from protocol.errors import ErrorCode, ErrorReply, SopdError, from_validation_error
from protocol.schema import DetokenizeReply, DetokenizeRequest, TokenizeReply, TokenizeRequest, VocabReply
from protocol.zenoh_transport import OPS, make_config, open_session, replica_prefix, token_key, track
from pydantic import ValidationError

log = logging.getLogger("sopd.teacher.zenoh")


def default_replica_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def load_stats(state) -> dict:
    """The replica's load, from the registry `/metrics` exports, by the same formula (protocol/load.py)."""
    if state.batcher is not None:
        state.metrics.queue_depth.set(state.batcher.depth)
    samples = ((s.name, s.labels, s.value) for fam in state.metrics.registry.collect() for s in fam.samples)
    return {"ready": state.engine is not None, **load(samples)}


class ZenohReplica:
    """Serve `state` (the HTTP app's `_State`) over zenoh until `close()`."""

    def __init__(self, state, *, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: str | None = None, replica_id: str | None = None):
        self.state = state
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
        while self.state.engine is None:
            if self.state.load_error:
                return
            await asyncio.sleep(0.05)
        info = self.state.engine.info()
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
        try:
            try:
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
            query.drop()  # keep no reference: the client's get ends when every replica drops it

    async def _handle(self, op: str, query: zenoh.Query) -> tuple[bytes, str]:
        state = self.state
        body = query.payload.to_bytes() if query.payload is not None else b""
        if len(body) > state.config.max_body_bytes:
            raise SopdError(ErrorCode.PAYLOAD_TOO_LARGE, f"body is {len(body)} bytes, over the limit of {state.config.max_body_bytes}")
        if op == "stats":
            return json.dumps(load_stats(state)).encode(), codec.JSON
        engine = state.ready_engine()
        if op == "score":
            return await self._score(body, str(query.encoding) if query.encoding is not None else codec.BINARY)
        if op == "info":
            out = engine.info()
            out.limits.max_body_bytes = state.config.max_body_bytes
            return out.model_dump_json().encode(), codec.JSON
        if op == "vocab":
            v, special = engine.vocab()
            return VocabReply(vocab=v, special_tokens=special).model_dump_json().encode(), codec.JSON
        if op == "tokenize":
            req = _parse(TokenizeRequest, body)
            ids, tokens = engine.tokenize(req.text, req.add_special_tokens)
            return TokenizeReply(ids=ids, tokens=tokens).model_dump_json().encode(), codec.JSON
        req = _parse(DetokenizeRequest, body)
        text, tokens = engine.detokenize(req.ids)
        return DetokenizeReply(text=text, tokens=tokens).model_dump_json().encode(), codec.JSON

    async def _score(self, body: bytes, content_type: str) -> tuple[bytes, str]:
        """As POST /v1/score: decode, render off the loop, batch, encode; counted in the same metrics."""
        state, m = self.state, self.state.metrics
        t0 = time.perf_counter()
        content_type = content_type.split(";")[0].strip()
        try:
            if content_type not in (codec.BINARY, codec.JSON):
                raise SopdError(ErrorCode.UNSUPPORTED_MEDIA_TYPE, f"encoding {content_type!r}; send {codec.BINARY} or {codec.JSON}")
            req = codec.decode_request(body, content_type)
            prepared = await asyncio.to_thread(state.engine.prepare, req)
            m.queue_depth.set(state.batcher.depth + 1)
            reply = await state.batcher.submit(prepared)
            m.queue_depth.set(state.batcher.depth)
            payload = await asyncio.to_thread(codec.encode_reply, reply, content_type)
        except SopdError as e:
            m.requests.labels(code=e.code.value).inc()
            raise
        m.requests.labels(code="ok").inc()
        m.tokens.inc(req.n_answer_tokens)
        m.latency.observe(time.perf_counter() - t0)
        return payload, content_type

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

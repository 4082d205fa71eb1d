"""Clients of the teacher service over HTTP: sync and async, one or many endpoints.

- Load balancing: each call goes to the endpoint with the fewest requests outstanding from this
  client (ties: round robin); an endpoint that fails is benched for a short back-off.
- Retries: scoring is a pure function, so any request may be retried safely. Connection errors,
  timeouts, 5xx and 503 are retried with exponential back-off until `RetryPolicy.deadline_s`,
  then `TeacherUnavailable` is raised. 4xx errors are raised at once as `SopdError`.
- Images: messages refer to images by sha256. The client remembers which endpoint holds which
  image and sends the bytes only the first time; on IMAGE_NOT_FOUND (evicted, or a restarted
  replica) it re-sends them once.
"""

from __future__ import annotations

import asyncio
import itertools
import random
import threading
import time
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field

import httpx

from protocol import codec
from protocol.errors import ErrorCode, ErrorReply, SopdError
from protocol.schema import (
    DetokenizeReply,
    ImageBlob,
    Message,
    ScoreReply,
    ScoreRequest,
    TeacherInfo,
    TokenizeReply,
    VocabReply,
)


class TeacherUnavailable(SopdError):
    """No endpoint answered before the retry deadline."""

    def __init__(self, message: str):
        super().__init__(ErrorCode.OVERLOADED, message)


@dataclass
class RetryPolicy:
    deadline_s: float = 300.0  # give up after this long without a good reply
    initial_backoff_s: float = 0.25
    max_backoff_s: float = 5.0

    def backoff(self, attempt: int) -> float:
        base = min(self.max_backoff_s, self.initial_backoff_s * 2**attempt)
        return base * (0.5 + random.random() / 2)  # jitter: many students must not retry in step


@dataclass
class _Endpoint:
    url: str
    outstanding: int = 0
    benched_until: float = 0.0
    images: set[str] = field(default_factory=set)  # hashes this endpoint has received from us


def _endpoints(endpoints: str | Sequence[str]) -> list[_Endpoint]:
    urls = [u.strip().rstrip("/") for u in (endpoints.split(",") if isinstance(endpoints, str) else endpoints) if u.strip()]
    if not urls:
        raise ValueError("no teacher endpoint given")
    for u in urls:
        if not u.startswith(("http://", "https://")):
            raise ValueError(f"teacher endpoint {u!r} must start with http:// or https://")
    return [_Endpoint(u) for u in urls]


def _raise_for(resp: httpx.Response) -> None:
    if resp.status_code < 400:
        return
    try:
        info = ErrorReply.model_validate_json(resp.content).error
    except ValueError:
        code = ErrorCode.INTERNAL if resp.status_code >= 500 else ErrorCode.INVALID_REQUEST
        raise SopdError(code, f"HTTP {resp.status_code}: {resp.text[:300]}", status=resp.status_code) from None
    raise SopdError.from_info(info, status=resp.status_code)


def _retryable(e: Exception) -> bool:
    if isinstance(e, httpx.TransportError):
        return True
    return isinstance(e, SopdError) and (e.code.retryable or (e.status or 0) >= 500)


class _Balancer:
    """Endpoint choice and image bookkeeping, shared by the sync and async clients."""

    def __init__(self, endpoints: str | Sequence[str], retry: RetryPolicy | None, encoding: str):
        self.endpoints = _endpoints(endpoints)
        self.retry = retry or RetryPolicy()
        self.content_type = {"binary": codec.BINARY, "json": codec.JSON}[encoding]
        self._rr = itertools.count()
        self._lock = threading.Lock()

    def pick(self) -> _Endpoint:
        with self._lock:
            now = time.monotonic()
            live = [e for e in self.endpoints if e.benched_until <= now] or self.endpoints
            low = min(e.outstanding for e in live)
            cands = [e for e in live if e.outstanding == low]
            ep = cands[next(self._rr) % len(cands)]
            ep.outstanding += 1
            return ep

    def release(self, ep: _Endpoint, failed: bool) -> None:
        with self._lock:
            ep.outstanding -= 1
            if failed:
                ep.benched_until = time.monotonic() + 1.0

    def build(self, ep: _Endpoint, req: ScoreRequest, images: Mapping[str, bytes], force_images: bool) -> bytes:
        return codec.encode_request(with_images(req, images, held=ep.images, force=force_images), self.content_type)

    def headers(self) -> dict[str, str]:
        return {"content-type": self.content_type, "accept": self.content_type}


def with_images(req: ScoreRequest, images: Mapping[str, bytes], held: Collection[str], force: bool = False) -> ScoreRequest:
    """`req` carrying the bytes of each image it refers to that the teacher does not hold yet
    (`held`), or of every image when `force` (after an image_not_found). images: sha256 -> bytes."""
    wanted = list(dict.fromkeys(req.image_hashes()))
    missing = [h for h in wanted if h not in images and h not in held]
    if missing:
        raise SopdError(ErrorCode.INVALID_REQUEST, f"images: no bytes given for image {missing[0]}", "images")
    send = [h for h in wanted if h in images and (force or h not in held)]
    return req.model_copy(update={"images": [ImageBlob(sha256=h, data=images[h]) for h in send]})


def make_request(
    messages: Sequence[Message | dict],
    answers: Sequence[Sequence[int]],
    *,
    temperature: float = 1.0,
    top_k: int = 20,
    return_full_logprobs: bool = False,
    logprobs_dtype: str = "float16",
) -> ScoreRequest:
    return ScoreRequest(
        messages=list(messages),
        answers=[list(a) for a in answers],
        temperature=temperature,
        top_k=top_k,
        return_full_logprobs=return_full_logprobs,
        logprobs_dtype=logprobs_dtype,
    )


class _Attempts:
    """The retry loop without I/O: the sync and async clients drive it with their own transport.

    `next()` gives the endpoint and body of the next try; `done(...)` returns the decoded reply,
    raises a final error, or returns None after which the caller sleeps `wait()` and tries again.
    """

    def __init__(self, b: _Balancer, path: str, req: ScoreRequest | None, images: Mapping[str, bytes] | None, decode):
        self.b, self.path, self.req, self.images, self.decode = b, path, req, images or {}, decode
        self.start, self.attempt, self.resend, self.last = time.monotonic(), 0, False, None
        self.ep: _Endpoint | None = None
        self.immediate = False  # the next try needs no back-off (an image re-send)

    def next(self) -> tuple[str, bytes | None]:
        self.ep = self.b.pick()
        body = None
        if self.req is not None:
            try:
                body = self.b.build(self.ep, self.req, self.images, force_images=self.resend)
            except Exception:
                self.b.release(self.ep, failed=False)
                raise
        return self.ep.url + self.path, body

    def done(self, resp: httpx.Response | None, error: Exception | None):
        ep, failed = self.ep, False
        try:
            if resp is not None:
                _raise_for(resp)
                if self.req is not None:
                    ep.images.update(h for h in self.req.image_hashes() if h in self.images)
                return self.decode(resp)
            raise error
        except SopdError as e:
            if e.code == ErrorCode.IMAGE_NOT_FOUND and self.req is not None and not self.resend:
                ep.images.clear()  # it lost its cache (restart or eviction): send the bytes again
                self.resend = self.immediate = True
                return None
            failed = _retryable(e)
            if not failed:
                raise
            self.last = e
        except httpx.TransportError as e:
            failed, self.last = True, e
            ep.images.clear()  # a replica that went away may come back empty
        finally:
            self.b.release(ep, failed)
        if time.monotonic() - self.start > self.b.retry.deadline_s:
            urls = ", ".join(e.url for e in self.b.endpoints)
            raise TeacherUnavailable(f"no teacher answered {self.path} within {self.b.retry.deadline_s:.0f}s ({urls}); last error: {self.last}")
        return None

    def wait(self) -> float:
        if self.immediate:
            self.immediate = False
            return 0.0
        self.attempt += 1
        return self.b.retry.backoff(self.attempt - 1)


def _score_decoder(default_type: str):
    return lambda resp: codec.decode_reply(resp.content, resp.headers.get("content-type", default_type))


def _model_decoder(model):
    return lambda resp: model.model_validate_json(resp.content)


class TeacherClient:
    """Blocking client. Thread-safe: a trainer may score from a background thread."""

    def __init__(self, endpoints: str | Sequence[str], *, timeout: float = 120.0, retry: RetryPolicy | None = None, encoding: str = "binary"):
        self._b = _Balancer(endpoints, retry, encoding)
        self._http = httpx.Client(timeout=timeout)

    @property
    def endpoints(self) -> list[str]:
        return [e.url for e in self._b.endpoints]

    def score(self, messages, answers, *, images: Mapping[str, bytes] | None = None, **kw) -> ScoreReply:
        return self.score_request(make_request(messages, answers, **kw), images)

    def score_request(self, req: ScoreRequest, images: Mapping[str, bytes] | None = None) -> ScoreReply:
        return self._run(_Attempts(self._b, "/v1/score", req, images, _score_decoder(self._b.content_type)), "POST")

    def _run(self, tries: _Attempts, method: str, json=None):
        while True:
            url, body = tries.next()
            try:
                if body is not None:
                    resp = self._http.post(url, content=body, headers=self._b.headers())
                else:
                    resp = self._http.request(method, url, json=json)
                out = tries.done(resp, None)
            except httpx.TransportError as e:
                out = tries.done(None, e)
            if out is not None:
                return out
            time.sleep(tries.wait())

    def _call(self, method: str, path: str, model, json=None):
        return self._run(_Attempts(self._b, path, None, None, _model_decoder(model)), method, json)

    def info(self) -> TeacherInfo:
        return self._call("GET", "/v1/info", TeacherInfo)

    def vocab(self) -> VocabReply:
        return self._call("GET", "/v1/vocab", VocabReply)

    def tokenize(self, text: str, add_special_tokens: bool = False) -> TokenizeReply:
        return self._call("POST", "/v1/tokenize", TokenizeReply, {"text": text, "add_special_tokens": add_special_tokens})

    def detokenize(self, ids: Sequence[int]) -> DetokenizeReply:
        return self._call("POST", "/v1/detokenize", DetokenizeReply, {"ids": list(ids)})

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "TeacherClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncTeacherClient:
    """The asyncio twin of TeacherClient (same balancing, retries and image bookkeeping)."""

    def __init__(self, endpoints: str | Sequence[str], *, timeout: float = 120.0, retry: RetryPolicy | None = None, encoding: str = "binary"):
        self._b = _Balancer(endpoints, retry, encoding)
        self._http = httpx.AsyncClient(timeout=timeout)

    @property
    def endpoints(self) -> list[str]:
        return [e.url for e in self._b.endpoints]

    async def score(self, messages, answers, *, images: Mapping[str, bytes] | None = None, **kw) -> ScoreReply:
        return await self.score_request(make_request(messages, answers, **kw), images)

    async def score_request(self, req: ScoreRequest, images: Mapping[str, bytes] | None = None) -> ScoreReply:
        return await self._run(_Attempts(self._b, "/v1/score", req, images, _score_decoder(self._b.content_type)), "POST")

    async def _run(self, tries: _Attempts, method: str, json=None):
        while True:
            url, body = tries.next()
            try:
                if body is not None:
                    resp = await self._http.post(url, content=body, headers=self._b.headers())
                else:
                    resp = await self._http.request(method, url, json=json)
                out = tries.done(resp, None)
            except httpx.TransportError as e:
                out = tries.done(None, e)
            if out is not None:
                return out
            await asyncio.sleep(tries.wait())

    async def _call(self, method: str, path: str, model, json=None):
        return await self._run(_Attempts(self._b, path, None, None, _model_decoder(model)), method, json)

    async def info(self) -> TeacherInfo:
        return await self._call("GET", "/v1/info", TeacherInfo)

    async def vocab(self) -> VocabReply:
        return await self._call("GET", "/v1/vocab", VocabReply)

    async def tokenize(self, text: str, add_special_tokens: bool = False) -> TokenizeReply:
        return await self._call("POST", "/v1/tokenize", TokenizeReply, {"text": text, "add_special_tokens": add_special_tokens})

    async def detokenize(self, ids: Sequence[int]) -> DetokenizeReply:
        return await self._call("POST", "/v1/detokenize", DetokenizeReply, {"ids": list(ids)})

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncTeacherClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

"""Clients of the teacher service, sync and async, over HTTP and zenoh, one replica or many.

- Addresses: `http://host:port` or `zenoh:<endpoint>[@<model>]` (e.g. `zenoh:tcp/10.0.0.5:7447`, a
  router or a replica; `@<model>` keeps to the replicas of that model), comma-separated for several. Over zenoh the replicas are discovered through
  their liveliness tokens, picked up when they start and dropped when they vanish
  (protocol/zenoh_transport.py); over HTTP the list is fixed.
- Load balancing: each call goes to the replica with the fewest requests outstanding from this
  client (ties: round robin); a replica that fails is benched for a short back-off, doubled each
  time in a row it answers nothing (a hung replica: up to 30 s), until it answers. The requests
  of one `ScoreGroup` (a trainer's micro-batch) go to the replica the first one went to, which
  batches them together; a replica from before groups gets them without the field.
- Backpressure: a busy replica (503 `overloaded`) is benched for the `retry_after_s` it answered
  with (HTTP: the body's figure, else the Retry-After header), and the try goes at once to
  another replica that is not benched; when every one is, the client sleeps until the first is
  free again, that wait doubling with each busy reply of the same call and jittered upwards
  (`RetryPolicy.busy_wait`: never sooner than the replica asked), so clients refused together
  neither come back together nor hammer a full queue. Each try tells the replica how long it
  will wait (`x-sopd-timeout`, zenoh's `timeout` parameter), so a replica drops what it could not
  reach in time instead of computing it for nobody.
- Identity: before a replica's first request its info is checked against the pool's (the first
  replica admitted): one serving a different model, vocabulary or tokenizer is refused, not mixed in.
- Retries: scoring is a pure function, and so is generation (greedy, or seeded), so any request
  may be retried safely, on any replica.
  Connection errors, timeouts, a replica that vanishes mid-request, 5xx and 503 are retried with
  jittered exponential back-off, on another replica where there is one, until the call's
  deadline or its retry budget (`RetryPolicy.deadline_s`, `max_retries`), then
  `TeacherUnavailable` is raised. A
  refusal (4xx: invalid_request, too_long, invalid_answer_token, unauthorized, ...) is raised at
  once as the `SopdError` the teacher answered with: its `code`, `message`, `param` and `status`
  (the HTTP status; over zenoh the status of the code, `protocol.errors.HTTP_STATUS`), and
  `is_refusal` True. So a caller tells "fix the request" from "the teacher is gone" by class:
  `TeacherUnavailable` first, then any other `SopdError`.
- Access: `token=` sends `Authorization: Bearer <token>` on HTTP (protocol/auth.py reads it from a
  file or the environment), never over plain http:// to another machine unless
  `allow_insecure` (protocol/tls.py); `https://` replicas are verified against `ca_cert`,
  $SSL_CERT_FILE or the system store. zenoh is guarded by the router's user/password and its
  own TLS settings (the zenoh config file) instead.
- Images: messages refer to images by sha256. The client remembers which replica holds which
  image and sends the bytes only the first time; on IMAGE_NOT_FOUND (evicted, or a restarted
  replica) it re-sends them once.
"""

from __future__ import annotations

import asyncio
import itertools
import json as jsonlib
import random
import ssl
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import httpx

from protocol import codec
from protocol.address import ZENOH_PREFIX, client_addresses
from protocol.auth import authorization
from protocol.errors import HTTP_STATUS, ErrorCode, ErrorReply, SopdError, TransportFailure
from protocol.load import load, parse_metrics
from protocol.schema import (
    DetokenizeReply,
    GenerateReply,
    GenerateRequest,
    ImageBlob,
    Message,
    ScoreGroup,
    ScoreReply,
    ScoreRequest,
    TeacherInfo,
    TokenizeReply,
    VocabReply,
)
from protocol.tls import check_token_transport, client_ssl_context

INFO = "/v1/info"
MAX_BENCH_S = 30.0  # the longest a replica that keeps answering nothing is left alone
R = TypeVar("R", ScoreRequest, GenerateRequest)


class TeacherUnavailable(SopdError):
    """No replica answered before the retry deadline (code OVERLOADED, status 503); `last_error`
    is the last try's failure (a transport error, or a 5xx / 503 reply), None if there was none."""

    def __init__(self, message: str, last_error: Exception | None = None):
        super().__init__(ErrorCode.OVERLOADED, message)
        self.last_error = last_error


class NoReplica(TransportFailure):
    """No replica is usable right now (none discovered yet, all gone, or all refused)."""


class ReplicaRefused(TransportFailure):
    """A replica whose info does not match the pool's: it serves another model or tokenizer."""


@dataclass
class RetryPolicy:
    """How one call retries: at most `max_retries` retries (None: no count) and `deadline_s` seconds
    in all, whichever ends first, then `TeacherUnavailable`.

    Between tries, jittered exponential back-off: after a failure `initial_backoff_s` doubling to
    `max_backoff_s`; after a busy reply (503 `overloaded`) the replica's `retry_after_s` doubling
    with each busy reply of the same call, never sooner than the replica said. Jitter spreads the
    clients that a full queue refused together, so they do not come back together."""

    deadline_s: float = 300.0  # give up after this long without a good reply
    initial_backoff_s: float = 0.25
    max_backoff_s: float = 5.0
    max_retries: int | None = None  # the call's retry budget (tries after the first)

    def backoff(self, attempt: int) -> float:
        """The wait after the `attempt`-th failure in a row (0-based): half to all of the doubled base."""
        base = min(self.max_backoff_s, self.initial_backoff_s * 2**attempt)
        return base * (0.5 + random.random() / 2)  # jitter: many students must not retry in step

    def busy_wait(self, attempt: int, retry_after: float) -> float:
        """The wait after the `attempt`-th busy reply in a row (0-based) when no replica is free:
        `retry_after` doubled per busy reply up to `max_backoff_s` (never below `retry_after`),
        then up to half again as jitter (so never sooner than the replica asked)."""
        base = max(retry_after, min(self.max_backoff_s, retry_after * 2**attempt))
        return base * (1 + random.random() / 2)


@dataclass(eq=False)
class _Endpoint:
    """One replica: an HTTP URL, or a zenoh key prefix reached through `pool`."""

    url: str
    pool: object | None = None  # a zenoh_transport.ZenohPool; None for HTTP
    outstanding: int = 0
    benched_until: float = 0.0
    images: set[str] = field(default_factory=set)  # hashes this replica has received from us
    served: int = 0  # replies received from it
    silent: int = 0  # tries in a row that got no reply from it (see `_Balancer.release`)
    admitted: bool = False  # its info matched the pool's
    groups: bool = False  # it batches request groups (its info has limits.max_group_wait_ms); else `group` is left out
    refused: str | None = None  # why it was refused

    @property
    def address(self) -> str:
        return f"{ZENOH_PREFIX}{self.url}" if self.pool is not None else self.url


@dataclass
class _Reply:
    """A transport's answer, whichever transport: ok or an error body, and its content type."""

    ok: bool
    content: bytes
    content_type: str
    status: int | None = None  # HTTP only
    retry_after: float | None = None  # HTTP's Retry-After header, in seconds


def _http_reply(resp: httpx.Response) -> _Reply:
    after = resp.headers.get("retry-after", "")
    return _Reply(resp.status_code < 400, resp.content, resp.headers.get("content-type", ""), resp.status_code,
                  float(after) if after.isdigit() else None)  # (the HTTP-date form is not used by sopd)


def _raise_for(resp: _Reply) -> None:
    if resp.ok:
        return
    try:
        info = ErrorReply.model_validate_json(resp.content).error
    except ValueError:
        code = ErrorCode.INTERNAL if (resp.status or 500) >= 500 else ErrorCode.INVALID_REQUEST
        where = f"HTTP {resp.status}" if resp.status else "zenoh error reply"
        raise SopdError(code, f"{where}: {resp.content[:300].decode(errors='replace')}", status=resp.status) from None
    raise SopdError.from_info(info, status=resp.status, retry_after=resp.retry_after)


def try_outcome(resp: _Reply | None, error: Exception | None) -> str:
    """One try's outcome as `on_try` reports it: "200"; "503" (busy, and it said when to come back:
    HTTP's Retry-After header, zenoh's `retry_after_s`); "503 without Retry-After"; another status
    (over zenoh the status of its code); or "dropped: <exception>" when no reply came."""
    if resp is None:
        return f"dropped: {type(error).__name__}"
    if resp.ok:
        return "200"
    try:
        info = ErrorReply.model_validate_json(resp.content).error
    except ValueError:
        return str(resp.status or "an error reply without the error body")
    if info.code != ErrorCode.OVERLOADED:
        return str(resp.status or HTTP_STATUS[info.code])
    told = info.retry_after_s is not None and (resp.status is None or resp.retry_after is not None)
    return "503" if told else "503 without Retry-After"


OnTry = Callable[[str, str, str, float], None]  # (replica address, path, try_outcome, seconds): every try of a client


_TRANSPORT = (httpx.TransportError, TransportFailure)  # retried on another replica


def _retryable(e: Exception) -> bool:
    if isinstance(e, _TRANSPORT):
        return True
    return isinstance(e, SopdError) and (e.code.retryable or e.status >= 500)


def _identity(info: TeacherInfo) -> tuple:
    return (info.model, info.model_type, info.vocab_size, info.tokenizer.sha256)


class _Balancer:
    """Replica choice, admission and image bookkeeping, shared by the sync and async clients."""

    def __init__(self, endpoints: str | Sequence[str], retry: RetryPolicy | None, encoding: str, zenoh_config: str | None = None):
        self.addresses = client_addresses(endpoints)
        self.retry = retry or RetryPolicy()
        self.content_type = {"binary": codec.BINARY, "json": codec.JSON}[encoding]
        self._rr = itertools.count()
        self._lock = threading.Lock()
        self.reference: TeacherInfo | None = None  # the first admitted replica's info
        # group id -> the replica its first request went to: a group spread over replicas would
        # make each wait for members that never come (bounded, oldest first out)
        self._pins: OrderedDict[str, _Endpoint] = OrderedDict()
        self.endpoints = [_Endpoint(a) for a in self.addresses if not a.startswith(ZENOH_PREFIX)]
        self.pools = []
        try:
            for a in self.addresses:
                if a.startswith(ZENOH_PREFIX):
                    self._open_pool(a[len(ZENOH_PREFIX):], zenoh_config)
        except BaseException:
            self.close()
            raise

    def _open_pool(self, where: str, config_file: str | None) -> None:
        from protocol.zenoh_transport import ROOT, ZenohPool, slug  # zenoh is loaded only for zenoh: addresses

        endpoint, _, model = where.partition("@")  # zenoh:ENDPOINT@MODEL: only that model's replicas
        key = f"{ROOT}/{slug(model)}/**" if model else f"{ROOT}/**"
        self.pools.append(ZenohPool(endpoint, self._on_replica, config_file=config_file, key=key))

    def _on_replica(self, pool, announced, alive: bool) -> None:
        """A replica's token appeared (add it) or vanished (drop it: new requests go elsewhere)."""
        with self._lock:
            if not alive:
                self.endpoints = [e for e in self.endpoints if e.url != announced.prefix]
            elif all(e.url != announced.prefix for e in self.endpoints):
                self.endpoints.append(_Endpoint(announced.prefix, pool=pool))

    def pick(self, group: str | None = None) -> _Endpoint:
        """The replica with the fewest outstanding requests, off the bench; the one a group's
        first request went to for the rest of that group, while it is live."""
        with self._lock:
            usable = [e for e in self.endpoints if e.refused is None]
            if not usable:
                raise NoReplica(self._none_reason())
            now = time.monotonic()
            live = [e for e in usable if e.benched_until <= now] or usable
            ep = self._pins.get(group) if group is not None else None
            if ep not in live:
                low = min(e.outstanding for e in live)
                cands = [e for e in live if e.outstanding == low]
                ep = cands[next(self._rr) % len(cands)]
                if group is not None:
                    self._pins[group] = ep
                    while len(self._pins) > 1024:
                        self._pins.popitem(last=False)
            ep.outstanding += 1
            return ep

    def _none_reason(self) -> str:
        refused = [f"{e.address}: {e.refused}" for e in self.endpoints if e.refused]
        if refused:
            return "every replica was refused: " + "; ".join(refused)
        return f"no replica has announced itself on {', '.join(self.addresses)}"

    def release(self, ep: _Endpoint, failed: bool, counted: bool = True, bench_s: float = 1.0, silent: bool = False) -> None:
        """One try on `ep` is over. `silent`: it got no reply at all (a timeout, a refused or lost
        connection): a replica silent several times in a row is benched twice as long each time, up
        to `MAX_BENCH_S`, so a hung one (alive, answering nothing) is left alone until it answers
        again instead of costing a timeout every second; any reply ends the count."""
        with self._lock:
            ep.outstanding -= 1
            ep.silent = ep.silent + 1 if silent else 0
            if failed:
                ep.benched_until = time.monotonic() + (min(MAX_BENCH_S, bench_s * 2 ** (ep.silent - 1)) if silent else bench_s)
            elif counted:
                ep.served += 1

    def free_in(self) -> float:
        """Seconds until some usable replica is off the bench (0: one is free now)."""
        with self._lock:
            usable = [e.benched_until for e in self.endpoints if e.refused is None]
        return max(0.0, min(usable) - time.monotonic()) if usable else 0.0

    def admit(self, ep: _Endpoint, info: TeacherInfo) -> None:
        """Check a replica's info against the pool's; refuse it (for good) if it differs."""
        with self._lock:
            if self.reference is None:
                self.reference = info
            ref = self.reference
            if _identity(info) != _identity(ref):
                ep.refused = (f"serves {info.model} ({info.model_type}, vocab {info.vocab_size}, tokenizer {info.tokenizer.sha256[:12]}); "
                              f"the pool serves {ref.model} ({ref.model_type}, vocab {ref.vocab_size}, tokenizer {ref.tokenizer.sha256[:12]})")
                raise ReplicaRefused(f"{ep.address} refused: {ep.refused}")
            ep.admitted = True
            ep.groups = info.limits.max_group_wait_ms is not None

    def build(self, ep: _Endpoint, req: ScoreRequest | GenerateRequest, images: Mapping[str, bytes], force_images: bool) -> tuple[bytes | None, dict | None]:
        """(body, json) of one try: a score request in the client's encoding, a generate request as JSON."""
        req = with_images(req, images, held=ep.images, force=force_images)
        if isinstance(req, ScoreRequest) and req.group is not None and not ep.groups:
            req = req.model_copy(update={"group": None})  # a teacher from before groups refuses the field
        if isinstance(req, ScoreRequest):
            return codec.encode_request(req, self.content_type), None
        return None, req.model_dump(mode="json")

    def headers(self) -> dict[str, str]:
        return {"content-type": self.content_type, "accept": self.content_type}

    def replicas(self) -> list[dict]:
        """What this client knows of each replica (for `sopd teacher info` and tests)."""
        with self._lock:
            return [{"address": e.address, "outstanding": e.outstanding, "served": e.served, "refused": e.refused} for e in self.endpoints]

    def close(self) -> None:
        for p in self.pools:
            p.close()


def with_images(req: R, images: Mapping[str, bytes], held: Collection[str], force: bool = False) -> R:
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
    group: ScoreGroup | None = None,
) -> ScoreRequest:
    return ScoreRequest(
        messages=list(messages),
        answers=[list(a) for a in answers],
        temperature=temperature,
        top_k=top_k,
        return_full_logprobs=return_full_logprobs,
        logprobs_dtype=logprobs_dtype,
        group=group,
    )


class _Attempts:
    """The retry loop without I/O: the sync and async clients drive it with their own transport.

    `next()` gives the replica and the call of the next try (first, for a replica not admitted
    yet, a probe of its info); `done(...)` returns the decoded reply, raises a final error, or
    returns None after which the caller sleeps `wait()` and tries again.
    """

    def __init__(self, b: _Balancer, method: str, path: str, decode, *, req: ScoreRequest | GenerateRequest | None = None,
                 images: Mapping[str, bytes] | None = None, json: dict | None = None):
        self.b, self.method, self.path, self.decode = b, method, path, decode
        self.req, self.images, self.json = req, images or {}, json
        self.start, self.attempt, self.resend, self.last = time.monotonic(), 0, False, None
        self.retries = 0  # tries after the first, counted against RetryPolicy.max_retries
        self.busy_replies = 0  # busy replies in a row with no replica free: the exponent of busy_wait
        self.ep: _Endpoint | None = None
        self.probing = False  # this try asks a new replica for its info before it is used
        self.immediate = False  # the next try needs no back-off (an image re-send, an admission)
        self.busy = False  # the last try found its replica busy: wait for a free one, not a back-off

    def next(self) -> tuple[_Endpoint, str, str, bytes | None, dict | None]:
        """(replica, method, path, body, json) of the next try; raises NoReplica when none is usable."""
        self.ep = None
        self.ep = ep = self.b.pick(group=self.req.group.id if isinstance(self.req, ScoreRequest) and self.req.group else None)
        self.probing = not ep.admitted
        if self.probing:
            return ep, "GET", INFO, None, None
        body, json = None, self.json
        if self.req is not None:
            try:
                body, json = self.b.build(ep, self.req, self.images, force_images=self.resend)
            except Exception:
                self.b.release(ep, failed=False)
                raise
        return ep, self.method, self.path, body, json

    def done(self, resp: _Reply | None, error: Exception | None):
        ep, failed, bench_s, silent = self.ep, False, 1.0, False
        self.busy = False
        try:
            if resp is not None:
                _raise_for(resp)
                if self.probing:
                    info = TeacherInfo.model_validate_json(resp.content)
                    self.b.admit(ep, info)  # raises ReplicaRefused if it serves another model
                    if self.path != INFO:
                        self.immediate = True
                        return None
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
            if e.retry_after is not None:  # a busy or loading replica said when to come back: not sooner
                self.busy = e.code == ErrorCode.OVERLOADED
                bench_s = e.retry_after if self.busy else max(bench_s, e.retry_after)
        except _TRANSPORT as e:
            failed, silent, self.last = True, True, e
            if ep is not None:
                ep.images.clear()  # a replica that went away may come back empty
        finally:
            if ep is not None:
                self.b.release(ep, failed, counted=not self.probing, bench_s=bench_s, silent=silent)
        policy, where = self.b.retry, ", ".join(self.b.addresses)
        if time.monotonic() - self.start > policy.deadline_s:
            raise TeacherUnavailable(f"no teacher answered {self.path} within {policy.deadline_s:.0f}s ({where}); last error: {self.last}",
                                     self.last)
        if not self.immediate and policy.max_retries is not None and self.retries >= policy.max_retries:
            raise TeacherUnavailable(f"no teacher answered {self.path} in {self.retries + 1} tries, the retry budget ({where}); "
                                     f"last error: {self.last}", self.last)
        return None

    def wait(self) -> float:
        """Seconds to sleep before the next try (never past the deadline); counts a retry."""
        if self.immediate:
            self.immediate = False
            return 0.0
        self.retries += 1
        left = max(0.0, self.b.retry.deadline_s - (time.monotonic() - self.start))
        if self.busy:
            free_in = self.b.free_in()
            if free_in == 0.0:  # another replica is free now: the retry goes there at once
                return 0.0
            self.busy_replies += 1
            return min(left, self.b.retry.busy_wait(self.busy_replies - 1, free_in))
        self.attempt += 1
        return min(left, self.b.retry.backoff(self.attempt - 1))


def _score_decoder(default_type: str):
    return lambda resp: codec.decode_reply(resp.content, resp.content_type or default_type)


def _model_decoder(model):
    return lambda resp: model.model_validate_json(resp.content)


def _verify(addresses: Sequence[str], ca_cert: str | None) -> ssl.SSLContext | bool:
    """What httpx verifies https:// replicas with (protocol/tls.py); plain True without any."""
    return client_ssl_context(ca_cert) if any(a.startswith("https://") for a in addresses) else True


def _headers(token: str | None, timeout: float) -> dict[str, str]:
    """Sent on every HTTP request: the bearer token, and how long this client waits for a reply."""
    return {codec.TIMEOUT_HEADER: f"{timeout:g}", **({"authorization": authorization(token)} if token else {})}


def _zenoh_exchange(b: _Balancer, ep: _Endpoint, path: str, body: bytes | None, json: dict | None, timeout: float) -> _Reply:
    """One try over zenoh: the operation is the path's last segment (score, info, ...)."""
    content_type = b.content_type if body is not None else codec.JSON
    payload = body if body is not None else (jsonlib.dumps(json).encode() if json is not None else b"")
    r = ep.pool.request(ep.url, path.rsplit("/", 1)[-1], payload, content_type, timeout)
    return _Reply(r.ok, r.content, r.content_type or content_type)


class TeacherClient:
    """Blocking client. Thread-safe: a trainer may score from a background thread.

    `timeout` bounds each try (a slow batch is not a dead replica: a vanished one is seen through
    zenoh liveliness or a refused connection); `retry.deadline_s` bounds the whole call.
    `zenoh_config`: a zenoh JSON5 file for zenoh: addresses (default: $ZENOH_CONFIG).
    `token`: the teacher's bearer token, sent on HTTP (`protocol.auth.read_token()` finds one).
    `on_try`: told of every try (replica, path, `try_outcome`, seconds), from the calling thread.
    `ca_cert`: the PEM file https:// replicas are verified with (default $SSL_CERT_FILE, else the
    system store); with a token, a plain http:// address off this machine is refused
    (`InsecureTransport`) unless `allow_insecure` (protocol/tls.py)."""

    def __init__(self, endpoints: str | Sequence[str], *, timeout: float = 120.0, retry: RetryPolicy | None = None,
                 encoding: str = "binary", zenoh_config: str | None = None, token: str | None = None, on_try: OnTry | None = None,
                 ca_cert: str | None = None, allow_insecure: bool = False):
        check_token_transport(client_addresses(endpoints), token, allow_insecure)  # before any connection is made
        verify = _verify(client_addresses(endpoints), ca_cert)
        self._b = _Balancer(endpoints, retry, encoding, zenoh_config)
        self._timeout, self._on_try = timeout, on_try
        self._http = httpx.Client(timeout=timeout, headers=_headers(token, timeout), verify=verify)

    @property
    def endpoints(self) -> list[str]:
        """The addresses given (zenoh: addresses stand for every replica found through them)."""
        return list(self._b.addresses)

    def replicas(self) -> list[dict]:
        return self._b.replicas()

    def score(self, messages, answers, *, images: Mapping[str, bytes] | None = None, **kw) -> ScoreReply:
        return self.score_request(make_request(messages, answers, **kw), images)

    def score_request(self, req: ScoreRequest, images: Mapping[str, bytes] | None = None) -> ScoreReply:
        return self._run(_Attempts(self._b, "POST", "/v1/score", _score_decoder(self._b.content_type), req=req, images=images))

    def generate(self, messages, *, images: Mapping[str, bytes] | None = None, **kw) -> GenerateReply:
        """The teacher's own answer(s) to a prompt: kw are `max_new_tokens`, `temperature` (0 =
        greedy), `seed`, `n` (GenerateRequest). Retried, balanced and image-cached as `score`."""
        return self.generate_request(GenerateRequest(messages=list(messages), **kw), images)

    def generate_request(self, req: GenerateRequest, images: Mapping[str, bytes] | None = None) -> GenerateReply:
        return self._run(_Attempts(self._b, "POST", "/v1/generate", _model_decoder(GenerateReply), req=req, images=images))

    def survey(self) -> list[dict]:
        """Every replica known now, asked once (no retry): address, info, load, error, and whether
        it matches the first one that answered (`sopd teacher info`)."""
        rows, reference = [], None
        for ep in list(self._b.endpoints):
            row = {"address": ep.address, "answers": False, "info": None, "load": None, "error": None, "matches": None}
            try:
                reply = self._exchange(ep, "GET", INFO, None, None)
                _raise_for(reply)
                info = TeacherInfo.model_validate_json(reply.content)
                stats = self._exchange(ep, "GET", "/stats" if ep.pool is not None else "/metrics", None, None)
                _raise_for(stats)
                row["load"] = jsonlib.loads(stats.content) if ep.pool is not None else load(parse_metrics(stats.content.decode()))
                reference = reference or info
                row.update(answers=True, info=info, matches=_identity(info) == _identity(reference))
            except (*_TRANSPORT, SopdError, ValueError) as e:
                row["error"] = str(e)
            rows.append(row)
        return rows

    def _exchange(self, ep: _Endpoint, method: str, path: str, body: bytes | None, json: dict | None) -> _Reply:
        if ep.pool is not None:
            return _zenoh_exchange(self._b, ep, path, body, json, self._timeout)
        if body is not None:
            return _http_reply(self._http.post(ep.url + path, content=body, headers=self._b.headers()))
        return _http_reply(self._http.request(method, ep.url + path, json=json))

    def _run(self, tries: _Attempts):
        while True:
            resp = error = call = None
            t0 = time.perf_counter()
            try:
                call = tries.next()
                resp = self._exchange(*call)
            except _TRANSPORT as e:
                error = e
            if self._on_try is not None and call is not None:
                self._on_try(call[0].address, call[2], try_outcome(resp, error), time.perf_counter() - t0)
            out = tries.done(resp, error)
            if out is not None:
                return out
            time.sleep(tries.wait())

    def _call(self, method: str, path: str, model, json=None):
        return self._run(_Attempts(self._b, method, path, _model_decoder(model), json=json))

    def info(self) -> TeacherInfo:
        return self._call("GET", INFO, TeacherInfo)

    def vocab(self) -> VocabReply:
        return self._call("GET", "/v1/vocab", VocabReply)

    def tokenize(self, text: str, add_special_tokens: bool = False) -> TokenizeReply:
        return self._call("POST", "/v1/tokenize", TokenizeReply, {"text": text, "add_special_tokens": add_special_tokens})

    def detokenize(self, ids: Sequence[int]) -> DetokenizeReply:
        return self._call("POST", "/v1/detokenize", DetokenizeReply, {"ids": list(ids)})

    def close(self) -> None:
        self._http.close()
        self._b.close()

    def __enter__(self) -> "TeacherClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncTeacherClient:
    """The asyncio twin of TeacherClient (same balancing, retries and image bookkeeping)."""

    def __init__(self, endpoints: str | Sequence[str], *, timeout: float = 120.0, retry: RetryPolicy | None = None,
                 encoding: str = "binary", zenoh_config: str | None = None, token: str | None = None, on_try: OnTry | None = None,
                 ca_cert: str | None = None, allow_insecure: bool = False):
        check_token_transport(client_addresses(endpoints), token, allow_insecure)  # before any connection is made
        verify = _verify(client_addresses(endpoints), ca_cert)
        self._b = _Balancer(endpoints, retry, encoding, zenoh_config)
        self._timeout, self._on_try = timeout, on_try
        self._http = httpx.AsyncClient(timeout=timeout, headers=_headers(token, timeout), verify=verify)

    @property
    def endpoints(self) -> list[str]:
        return list(self._b.addresses)

    def replicas(self) -> list[dict]:
        return self._b.replicas()

    async def score(self, messages, answers, *, images: Mapping[str, bytes] | None = None, **kw) -> ScoreReply:
        return await self.score_request(make_request(messages, answers, **kw), images)

    async def score_request(self, req: ScoreRequest, images: Mapping[str, bytes] | None = None) -> ScoreReply:
        return await self._run(_Attempts(self._b, "POST", "/v1/score", _score_decoder(self._b.content_type), req=req, images=images))

    async def generate(self, messages, *, images: Mapping[str, bytes] | None = None, **kw) -> GenerateReply:
        return await self.generate_request(GenerateRequest(messages=list(messages), **kw), images)

    async def generate_request(self, req: GenerateRequest, images: Mapping[str, bytes] | None = None) -> GenerateReply:
        return await self._run(_Attempts(self._b, "POST", "/v1/generate", _model_decoder(GenerateReply), req=req, images=images))

    async def _exchange(self, ep: _Endpoint, method: str, path: str, body: bytes | None, json: dict | None) -> _Reply:
        if ep.pool is not None:  # zenoh has no asyncio API: its blocking get runs on a thread
            return await asyncio.to_thread(_zenoh_exchange, self._b, ep, path, body, json, self._timeout)
        if body is not None:
            return _http_reply(await self._http.post(ep.url + path, content=body, headers=self._b.headers()))
        return _http_reply(await self._http.request(method, ep.url + path, json=json))

    async def _run(self, tries: _Attempts):
        while True:
            resp = error = call = None
            t0 = time.perf_counter()
            try:
                call = tries.next()
                resp = await self._exchange(*call)
            except _TRANSPORT as e:
                error = e
            if self._on_try is not None and call is not None:
                self._on_try(call[0].address, call[2], try_outcome(resp, error), time.perf_counter() - t0)
            out = tries.done(resp, error)
            if out is not None:
                return out
            await asyncio.sleep(tries.wait())

    async def _call(self, method: str, path: str, model, json=None):
        return await self._run(_Attempts(self._b, method, path, _model_decoder(model), json=json))

    async def info(self) -> TeacherInfo:
        return await self._call("GET", INFO, TeacherInfo)

    async def vocab(self) -> VocabReply:
        return await self._call("GET", "/v1/vocab", VocabReply)

    async def tokenize(self, text: str, add_special_tokens: bool = False) -> TokenizeReply:
        return await self._call("POST", "/v1/tokenize", TokenizeReply, {"text": text, "add_special_tokens": add_special_tokens})

    async def detokenize(self, ids: Sequence[int]) -> DetokenizeReply:
        return await self._call("POST", "/v1/detokenize", DetokenizeReply, {"ids": list(ids)})

    async def aclose(self) -> None:
        await self._http.aclose()
        self._b.close()

    async def __aenter__(self) -> "AsyncTeacherClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

"""Dynamic micro-batching across concurrent requests: a token budget and a short maximum wait.

Knows nothing of models or transports: it takes items with a token cost and a function that
turns a list of items into a list of results, run on one worker thread (the device is serial).
A batch that fails is retried item by item, so one bad request cannot fail its neighbours.

Backpressure: the queue is bounded in requests (`max_queue`, queued or on the device) and
optionally in tokens (`max_queue_tokens`). Past either bound `submit` raises OVERLOADED at once,
with `retry_after` the time the device needs to work off what is queued (from the tokens per
second of recent batches), so a latency that would grow without limit becomes a clear "busy,
retry after". An item whose caller went away (its future cancelled: an HTTP client that
disconnected) or whose deadline passed while it waited is dropped on the device thread just
before its batch runs: no device time goes to an answer nobody will read. `on_shed(reason)` counts
each turned away or dropped item: "queue_full", "queue_tokens", "deadline", "client_gone".

Groups: items submitted with the same `group` (id, size), a trainer's micro-batch, are kept in one
batch: a batch that holds part of a group waits up to `max_group_wait_ms` (instead of
`max_wait_ms`) for the members still to come, within the token budget. A group's members arrive
one request each and are rendered at different speeds, so the 2 ms window alone split them.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from protocol.errors import ErrorCode, SopdError

log = logging.getLogger(__name__)
T = TypeVar("T")
R = TypeVar("R")


@dataclass
class _Queued(Generic[T]):
    item: T
    cost: int
    future: asyncio.Future
    deadline: float | None = None  # time.perf_counter() after which nobody waits for the result
    group: tuple[str, int] | None = None  # (id, size): batched with the rest of its group
    enqueued: float = field(default_factory=time.perf_counter)


class Batcher(Generic[T, R]):
    def __init__(
        self,
        run: Callable[[list[T]], Sequence[R]],
        cost: Callable[[T], int],
        *,
        max_batch_tokens: int,
        max_wait_ms: float = 2.0,
        max_group_wait_ms: float = 50.0,
        max_queue: int = 1024,
        max_queue_tokens: int | None = None,
        executor: ThreadPoolExecutor | None = None,
        on_batch: Callable[[int, int, float], None] | None = None,
        on_shed: Callable[[str], None] | None = None,
    ):
        self.run, self.cost = run, cost
        self.on_batch = on_batch  # (items, tokens, seconds) of each batch, from the device thread: the service's metrics
        self.on_shed = on_shed or (lambda reason: None)  # called on the loop or the device thread
        self.max_batch_tokens = max_batch_tokens
        self.max_wait = max_wait_ms / 1e3
        self.max_group_wait = max_group_wait_ms / 1e3
        # group id -> members not batched yet; a bounded memory (a client may send fewer than it said)
        self._group_left: OrderedDict[str, int] = OrderedDict()
        self.max_queue = max_queue
        self.max_queue_tokens = max_queue_tokens
        self._tokens = 0  # tokens queued or on the device
        self._rate: float | None = None  # device tokens per second, a moving average of recent batches
        self._queue: asyncio.Queue[_Queued[T]] | None = None
        self._worker: asyncio.Task | None = None
        # One thread runs `run`: the device is serial. A caller may pass its own (LocalTeacher: one
        # with its torch thread count set); it must have one worker. `stop()` shuts it down.
        self.executor = executor or ThreadPoolExecutor(max_workers=1, thread_name_prefix="sopd-device")
        self._inflight = 0

    @property
    def depth(self) -> int:
        return (self._queue.qsize() if self._queue else 0) + self._inflight

    def start(self) -> None:
        self._queue = asyncio.Queue()
        self._worker = asyncio.get_running_loop().create_task(self._loop(), name="sopd-batcher")

    async def stop(self) -> None:
        """Finish what is queued, then stop (the transport drains on SIGTERM through this)."""
        if self._queue is not None:
            await self._queue.join()
        if self._worker is not None:
            self._worker.cancel()
            try:
                await self._worker
            except asyncio.CancelledError:
                pass
        self.executor.shutdown(wait=True)

    @property
    def queued_tokens(self) -> int:
        return self._tokens

    def retry_after(self) -> float:
        """Seconds the device needs for what is queued now (1 s before the first batch has run)."""
        if self._rate is None:
            return 1.0
        return min(60.0, max(0.05, self._tokens / self._rate))

    def check_room(self, cost: int = 0) -> None:
        """OVERLOADED (with `retry_after`) unless one more item of `cost` tokens fits in the queue.
        The service calls it before rendering a request too, so a full queue costs no CPU."""
        if self.depth >= self.max_queue:
            reason, what = "queue_full", f"{self.max_queue} requests"
        elif self.max_queue_tokens is not None and self._tokens > 0 and self._tokens + cost > self.max_queue_tokens:
            reason, what = "queue_tokens", f"{self._tokens} of {self.max_queue_tokens} tokens"  # (an empty queue takes any size)
        else:
            return
        self.on_shed(reason)
        wait = self.retry_after()
        raise SopdError(ErrorCode.OVERLOADED, f"busy: the queue is full ({what}); retry after {wait:.2f}s or on another replica",
                        retry_after=wait)

    async def submit(self, item: T, deadline: float | None = None, group: tuple[str, int] | None = None) -> R:
        """The result of `item`; deadline: a `time.perf_counter()` past which it is dropped, not run;
        group: (id, size) of the requests to batch together (see the module docstring)."""
        assert self._queue is not None, "Batcher.start() was not called"
        cost = self.cost(item)
        self.check_room(cost)
        fut = asyncio.get_running_loop().create_future()
        self._tokens += cost
        await self._queue.put(_Queued(item, cost, fut, deadline, group))
        return await fut

    async def _loop(self) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            first = await self._queue.get()
            batch, tokens = [first], first.cost
            # taken off the queue but held here (a group's wait): counted by `depth` all the same,
            # or a forming batch would take requests past max_queue
            self._inflight = 1
            incomplete = self._take_member(first)
            # Gather until the budget is full or the oldest item has waited max_wait (max_group_wait
            # while a group in the batch has members still to come).
            while tokens < self.max_batch_tokens:
                timeout = first.enqueued + (self.max_group_wait if incomplete else self.max_wait) - time.perf_counter()
                if timeout <= 0 and self._queue.empty():
                    break
                try:
                    nxt = self._queue.get_nowait() if timeout <= 0 else await asyncio.wait_for(self._queue.get(), timeout)
                except (asyncio.TimeoutError, asyncio.QueueEmpty):
                    break
                if tokens + nxt.cost > self.max_batch_tokens:
                    self._queue.task_done()
                    await self._requeue_front(nxt)
                    break
                batch.append(nxt)
                self._inflight = len(batch)
                tokens += nxt.cost
                self._take_member(nxt)
                incomplete = any(q.group is not None and q.group[0] in self._group_left for q in batch)
            try:
                await loop.run_in_executor(self.executor, self._run_batch, batch)
            finally:
                self._inflight = 0
                for q in batch:
                    self._tokens -= q.cost
                    self._queue.task_done()

    def _take_member(self, q: _Queued[T]) -> bool:
        """Count `q` out of its group -> whether members of that group are still to come."""
        if q.group is None:
            return False
        gid, size = q.group
        left = self._group_left.pop(gid, size) - 1
        if left > 0:
            self._group_left[gid] = left
            while len(self._group_left) > 4096:
                self._group_left.popitem(last=False)
        return left > 0

    async def _requeue_front(self, q: _Queued[T]) -> None:
        # asyncio.Queue has no push-front: rebuild it with q first so its place in line is kept.
        assert self._queue is not None
        rest = []
        while not self._queue.empty():
            rest.append(self._queue.get_nowait())
            self._queue.task_done()
        for x in [q, *rest]:
            self._queue.put_nowait(x)

    def _live(self, batch: list[_Queued[T]]) -> list[_Queued[T]]:
        """The items someone still waits for, judged on the device thread just before they run."""
        now, live = time.perf_counter(), []
        for q in batch:
            if q.future.cancelled():  # the caller went away (a disconnected HTTP client)
                self.on_shed("client_gone")
            elif q.deadline is not None and now > q.deadline:
                self.on_shed("deadline")
                waited = now - q.enqueued
                error = SopdError(ErrorCode.OVERLOADED, f"busy: dropped unscored after {waited:.2f}s in the queue, past the "
                                  "request's deadline; retry on a less loaded replica", retry_after=self.retry_after())
                q.future.get_loop().call_soon_threadsafe(_settle, q.future, None, error)
            else:
                live.append(q)
        return live

    def _run_batch(self, batch: list[_Queued[T]]) -> None:
        batch = self._live(batch)
        if not batch:
            return
        tokens = sum(q.cost for q in batch)
        t0 = time.perf_counter()
        try:
            results = self.run([q.item for q in batch])
            outcomes: list[tuple[_Queued[T], Any, BaseException | None]] = [(q, r, None) for q, r in zip(batch, results)]
        except Exception as batch_error:  # noqa: BLE001 - isolate the item that broke the batch
            if len(batch) == 1:
                outcomes = [(batch[0], None, batch_error)]
            else:
                log.warning("batch of %d failed (%s); retrying one by one", len(batch), batch_error)
                outcomes = []
                for q in batch:
                    try:
                        outcomes.append((q, self.run([q.item])[0], None))
                    except Exception as e:  # noqa: BLE001
                        outcomes.append((q, None, e))
        dt = time.perf_counter() - t0
        rate = tokens / max(dt, 1e-6)
        self._rate = rate if self._rate is None else 0.8 * self._rate + 0.2 * rate
        if self.on_batch:
            self.on_batch(len(batch), tokens, dt)
        for q, result, error in outcomes:
            loop = q.future.get_loop()
            loop.call_soon_threadsafe(_settle, q.future, result, error)


def _settle(fut: asyncio.Future, result: Any, error: BaseException | None) -> None:
    if fut.done():
        return
    if error is not None:
        fut.set_exception(error)
    else:
        fut.set_result(result)

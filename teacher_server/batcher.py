"""Dynamic micro-batching across concurrent requests: a token budget and a short maximum wait.

Knows nothing of models or transports: it takes items with a token cost and a function that
turns a list of items into a list of results, run on one worker thread (the device is serial).
A batch that fails is retried item by item, so one bad request cannot fail its neighbours.
"""

from __future__ import annotations

import asyncio
import logging
import time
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
    enqueued: float = field(default_factory=time.perf_counter)


class Batcher(Generic[T, R]):
    def __init__(
        self,
        run: Callable[[list[T]], Sequence[R]],
        cost: Callable[[T], int],
        *,
        max_batch_tokens: int,
        max_wait_ms: float = 2.0,
        max_queue: int = 1024,
        executor: ThreadPoolExecutor | None = None,
        on_batch: Callable[[int, int, float], None] | None = None,
    ):
        self.run, self.cost = run, cost
        self.on_batch = on_batch  # (items, tokens, seconds) of each batch, from the device thread: the service's metrics
        self.max_batch_tokens = max_batch_tokens
        self.max_wait = max_wait_ms / 1e3
        self.max_queue = max_queue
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

    async def submit(self, item: T) -> R:
        assert self._queue is not None, "Batcher.start() was not called"
        if self.depth >= self.max_queue:
            raise SopdError(ErrorCode.OVERLOADED, f"queue is full ({self.max_queue} requests); retry later")
        fut = asyncio.get_running_loop().create_future()
        await self._queue.put(_Queued(item, self.cost(item), fut))
        return await fut

    async def _loop(self) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            first = await self._queue.get()
            batch, tokens = [first], first.cost
            deadline = first.enqueued + self.max_wait
            # Gather until the budget is full or the oldest item has waited max_wait.
            while tokens < self.max_batch_tokens:
                timeout = deadline - time.perf_counter()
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
                tokens += nxt.cost
            live = [q for q in batch if not q.future.done()]  # a client that went away
            self._inflight = len(live)
            try:
                if live:
                    await loop.run_in_executor(self.executor, self._run_batch, live, tokens)
            finally:
                self._inflight = 0
                for _ in batch:
                    self._queue.task_done()

    async def _requeue_front(self, q: _Queued[T]) -> None:
        # asyncio.Queue has no push-front: rebuild it with q first so its place in line is kept.
        assert self._queue is not None
        rest = []
        while not self._queue.empty():
            rest.append(self._queue.get_nowait())
            self._queue.task_done()
        for x in [q, *rest]:
            self._queue.put_nowait(x)

    def _run_batch(self, batch: list[_Queued[T]], tokens: int) -> None:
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

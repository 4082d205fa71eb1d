"""The micro-batcher on its own: token budget, waiting, order, failure isolation, overload."""

import asyncio
import threading

import pytest

from protocol.errors import ErrorCode, SopdError
from teacher_server.batcher import Batcher


class Recorder:
    """A run function that records each batch it is given and fails on items marked 'bad'."""

    def __init__(self, delay: float = 0.0):
        self.batches: list[list[str]] = []
        self.delay = delay
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, items):
        self.gate.wait(5)
        self.batches.append(list(items))
        if any(i.startswith("bad") for i in items):
            raise ValueError(f"cannot score {items}")
        return [i.upper() for i in items]


def cost(item: str) -> int:
    return int(item.split(":")[1]) if ":" in item else 1


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 10))


def test_concurrent_items_share_a_batch_within_the_budget():
    rec = Recorder()

    async def main():
        b = Batcher(rec, cost, max_batch_tokens=10, max_wait_ms=50)
        b.start()
        out = await asyncio.gather(*(b.submit(f"x{i}:3") for i in range(5)))
        await b.stop()
        return out

    out = run(main())
    assert out == [f"X{i}:3" for i in range(5)]
    assert [len(batch) for batch in rec.batches] == [3, 2]  # 3 x 3 tokens fit in 10, the 4th does not
    assert all(sum(cost(i) for i in batch) <= 10 for batch in rec.batches)
    assert [i for batch in rec.batches for i in batch] == [f"x{i}:3" for i in range(5)]  # order kept


def test_an_item_over_budget_runs_alone():
    rec = Recorder()

    async def main():
        b = Batcher(rec, cost, max_batch_tokens=4, max_wait_ms=20)
        b.start()
        out = await asyncio.gather(b.submit("big:9"), b.submit("s:1"))
        await b.stop()
        return out

    assert run(main()) == ["BIG:9", "S:1"]
    assert rec.batches == [["big:9"], ["s:1"]]


def test_a_failing_item_fails_alone():
    rec = Recorder()

    async def main():
        b = Batcher(rec, cost, max_batch_tokens=100, max_wait_ms=50)
        b.start()
        res = await asyncio.gather(b.submit("a"), b.submit("bad"), b.submit("c"), return_exceptions=True)
        await b.stop()
        return res

    a, bad, c = run(main())
    assert a == "A" and c == "C"
    assert isinstance(bad, ValueError) and "bad" in str(bad)
    assert rec.batches[0] == ["a", "bad", "c"]  # tried together, then one by one
    assert ["a"] in rec.batches and ["c"] in rec.batches


def test_full_queue_is_overloaded_not_lost():
    rec = Recorder()
    rec.gate.clear()  # the device is stuck: everything queues

    async def main():
        b = Batcher(rec, cost, max_batch_tokens=1, max_wait_ms=0, max_queue=3)
        b.start()
        tasks = [asyncio.create_task(b.submit(f"q{i}")) for i in range(3)]
        await asyncio.sleep(0.05)
        with pytest.raises(SopdError) as e:
            await b.submit("one too many")
        rec.gate.set()
        done = await asyncio.gather(*tasks)
        await b.stop()
        return e.value, done

    err, done = run(main())
    assert err.code == ErrorCode.OVERLOADED
    assert done == ["Q0", "Q1", "Q2"]


def test_stop_drains_what_is_queued():
    rec = Recorder()

    async def main():
        b = Batcher(rec, cost, max_batch_tokens=1, max_wait_ms=0)
        b.start()
        tasks = [asyncio.create_task(b.submit(f"d{i}")) for i in range(4)]
        await asyncio.sleep(0)
        await b.stop()
        return [t.result() for t in tasks]

    assert run(main()) == ["D0", "D1", "D2", "D3"]


def test_a_group_waits_for_its_members_and_others_do_not():
    """A trainer's micro-batch, one request per prompt, arriving 20 ms apart (past the 2 ms window):
    as a group they run as one batch; a group whose other member never comes waits
    max_group_wait once, no more. (Plain items at that spacing go one batch each, on idle cores.)"""
    async def arrivals(b, group):
        async def one(i):
            await asyncio.sleep(0.02 * i)
            return await b.submit(f"x{i}", group=(("g", 3) if group else None))
        return await asyncio.gather(*(one(i) for i in range(3)))

    async def main(group):
        rec = Recorder()
        b = Batcher(rec, cost, max_batch_tokens=100, max_wait_ms=2, max_group_wait_ms=1000)
        b.start()
        out = await arrivals(b, group)
        t0 = asyncio.get_running_loop().time()
        late = await b.submit("y", group=("g2", 2))  # one member of two: the other never comes
        waited = asyncio.get_running_loop().time() - t0
        await b.stop()
        return out, rec.batches, waited

    out, batches, waited = run(main(group=True))
    assert out == ["X0", "X1", "X2"] and batches[0] == ["x0", "x1", "x2"]
    assert batches[1] == ["y"] and 0.9 < waited < 5  # a missing member costs max_group_wait, no more

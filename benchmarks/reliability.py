"""Reliability: load held with a bounded queue, replicas killed under a training run, hostile input.

    .venv/bin/python benchmarks/reliability.py            # the must-hold sizes: 32 and 128 clients x 60 s (~6 min)
    .venv/bin/python benchmarks/reliability.py --quick    # ~1.5 min, small sizes
    .venv/bin/python benchmarks/reliability.py --write docs/RELIABILITY.md

Scenarios (every process on loopback; the tiny xs teacher and student, one torch thread each):

1. *Load*: `--clients` closed-loop clients (threads), each scoring one small request after
   another for `--seconds` through a `TeacherClient` of its own with the client's retry policy,
   against one `sopd teacher serve --max-queue Q` (HTTP). A refused try (503) must carry
   Retry-After. Every try is counted (the client's `on_try` hook): 200, 503 with Retry-After, and
   anything else (another status, a 503 without Retry-After, a dropped connection), which must be
   0. p50/p99 of the answered tries beside the queue's drain time, the refusals' p99; the server's
   resident memory (VmRSS) after `--warmup` seconds and at the end, which must stay within 10%.
2. *The same load behind zenoh*: the largest client count through a router to the same replica
   alone, then to it and a second replica, the clients sharing one `TeacherClient` (least
   outstanding requests first): one replica answers about as many as over HTTP, two nearly twice.
3. *Faults over zenoh*: `sopd student train --teacher zenoh:ROUTER` against two `sopd teacher serve
   --no-http` replicas (the README's two-replica journey); `--kills` times, a replica is SIGKILLed
   (in turn, so one is always alive) and started again. Once every fault has happened the run is
   stopped with SIGTERM (it checkpoints and exits 143), so its length does not depend on how fast
   this machine restarts a replica. Steps lost: steps missing from metrics.jsonl or logged twice,
   plus the checkpoint's step minus the last step logged. `tests/test_reliability.py` runs this
   with 2 kills.
4. *Hostile input*: benchmarks/hostile_input.py's generator over HTTP and zenoh, counts by kind.
5. *A replica that hangs*: the training run of 3 against two replicas, one SIGSTOPped for
   `--hang-seconds` and then SIGCONTed (steps lost, the longest step); then one HTTP teacher
   SIGSTOPped for good (the trainer's exit code, its checkpoint). `tests/test_reliability.py`
   runs both.
6. *`--deterministic`'s cost*: `--det-clients` closed-loop clients for `--det-seconds` against
   `sopd teacher serve`, then the same against `sopd teacher serve --deterministic` (each request
   computed alone): requests answered by each, side by side from one run.

Every wait is bounded (process start-up, liveliness, steps, exits), so a fault that hangs the run
fails the scenario with a message instead of hanging the script.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import hostile_input  # noqa: E402 (benchmarks/ is not a package)
from protocol import codec  # noqa: E402
from protocol.client import RetryPolicy, TeacherClient, TeacherUnavailable, make_request  # noqa: E402
from protocol.zenoh_transport import Router, ZenohPool, free_endpoint  # noqa: E402

MARK_BEGIN, MARK_END = "<!-- reliability:begin -->", "<!-- reliability:end -->"
SOPD = [sys.executable, "-m", "sopd.cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false", "PYTHONUNBUFFERED": "1",
       "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}


def wait_for(cond: Callable[[], bool], timeout: float, what: str, alive: Callable[[], str | None] = lambda: None) -> None:
    """Poll `cond` until true; TimeoutError naming `what` after `timeout` s, RuntimeError when
    `alive()` says a process it depends on has died (its message)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if (dead := alive()) is not None:
            raise RuntimeError(f"{what}: {dead}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout:.0f}s")
        time.sleep(0.05)


def rss_mb(pid: int) -> float:
    """Resident memory of a process (VmRSS), MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


# ---- a router in this process and `sopd teacher serve` replicas ------------------------------


class Replicas:
    """A zenoh router in this process and `sopd teacher serve` replica processes connected to it.

    A replica is ready when its liveliness token appears (it is declared once the model has
    loaded), seen by a `ZenohPool` of our own, so `--no-http` replicas need no port to poll. Each
    replica's output goes to `logs/<name>.log`; `close()` stops every one (SIGTERM, then SIGKILL)."""

    def __init__(self, model: Path, logs: Path, *, args: tuple[str, ...] = (), ready_timeout: float = 600.0):
        self.model, self.logs, self.args, self.ready_timeout = model, logs, args, ready_timeout
        logs.mkdir(parents=True, exist_ok=True)
        self.endpoint = free_endpoint()
        self.address = "zenoh:" + self.endpoint
        self.router = Router([self.endpoint])
        self.procs: dict[str, subprocess.Popen] = {}
        self.urls: dict[str, str] = {}
        self.prefixes: dict[str, str] = {}
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self.watch = ZenohPool(self.endpoint, self._seen)

    def _seen(self, _pool, announced, alive: bool) -> None:
        with self._lock:
            (self._live.add if alive else self._live.discard)(announced.replica)
            self.prefixes[announced.replica] = announced.prefix

    def live(self, name: str) -> bool:
        with self._lock:
            return name in self._live

    def start(self, *names: str, http: bool = False) -> None:
        """Start replicas `names` side by side; return once each is announced (and, with `http`, listening)."""
        for name in names:
            (self.logs / f"{name}.port").unlink(missing_ok=True)
            web = ["--port", "0", "--port-file", str(self.logs / f"{name}.port")] if http else ["--no-http"]
            cmd = [*SOPD, "teacher", "serve", "--model", str(self.model), "--device", "cpu", "--zenoh-connect", self.endpoint,
                   "--replica-id", name, "--log-level", "info", *web, *self.args]
            with open(self.logs / f"{name}.log", "a") as log:
                self.procs[name] = subprocess.Popen(cmd, env=ENV, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        for name in names:
            proc, port_file = self.procs[name], self.logs / f"{name}.port"
            exited = lambda: None if proc.poll() is None else f"replica {name} exited with {proc.returncode}: {self.tail(name)}"  # noqa: E731
            wait_for(lambda: self.live(name) and (not http or port_file.exists()), self.ready_timeout, f"replica {name} announced", exited)
            if http:
                self.urls[name] = f"http://127.0.0.1:{port_file.read_text().strip()}"

    def kill(self, name: str, timeout: float = 10.0) -> None:
        """SIGKILL replica `name`; returns once it has exited and its token is gone."""
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=timeout)
        wait_for(lambda: not self.live(name), timeout, f"replica {name}'s token withdrawn after SIGKILL")

    def tail(self, name: str, n: int = 2000) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")[-n:]

    def close(self, grace: float = 60.0) -> dict[str, int | None]:
        """SIGTERM every replica (each drains, then exits 0), SIGKILL one still there after `grace`
        s; returns the exit codes (None: not gone even after SIGKILL, named on stderr). Never raises."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name, p in self.procs.items():
            try:
                p.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                print(f"replica {name} still running {grace:.0f}s after SIGTERM: SIGKILL (log: {self.logs / name}.log)", file=sys.stderr)
                p.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=grace)
        self.watch.close()
        self.router.close()
        return {name: p.returncode for name, p in self.procs.items()}

    def __enter__(self) -> "Replicas":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- load ------------------------------------------------------------------------------------


@dataclass
class LoadResult:
    target: str  # "HTTP, 1 replica", "zenoh, 2 replicas"
    clients: int
    seconds: float
    max_queue: int
    outcomes: dict[str, int]  # tries: "200", "503" (with Retry-After), anything else by what it was (protocol.client.try_outcome)
    p50_ms: float | None  # answered tries
    p99_ms: float | None
    refusal_p99_ms: float | None  # a refusal should come at once
    requests: int = 0  # calls the clients completed with a reply (each may have taken several tries)
    gave_up: int = 0  # calls that ended TeacherUnavailable (their deadline or retry budget spent)
    rss_warm_mb: float | None = None  # the server's VmRSS after the warm-up (the first replica's)
    rss_end_mb: float | None = None

    @property
    def sent(self) -> int:
        return sum(self.outcomes.values())

    @property
    def other(self) -> int:
        return self.sent - self.outcomes.get("200", 0) - self.outcomes.get("503", 0)

    @property
    def refused_share(self) -> float:
        return self.outcomes.get("503", 0) / max(1, self.sent)

    @property
    def drain_ms(self) -> float | None:
        """How long the replicas take to work off a full queue (`max_queue` requests each) at the
        rate they answered in this run: the wait an accepted request should be held to."""
        answered = self.outcomes.get("200", 0)
        return 1e3 * self.max_queue * self.seconds / answered * self.replicas if answered else None

    @property
    def replicas(self) -> int:
        return 2 if "2 replicas" in self.target else 1

    @property
    def rss_growth(self) -> float | None:
        return None if not self.rss_warm_mb or self.rss_end_mb is None else self.rss_end_mb / self.rss_warm_mb - 1


def score_request(i: int):
    """A small score request (text prompt, 2 answers of 6 tokens, top_k 8), distinct per client."""
    answers = [[(7 * i + 3 * t + a) % 200 + 5 for t in range(6)] for a in range(2)]
    return make_request([{"role": "user", "content": "Where should the robot go?"}], answers, top_k=8, logprobs_dtype="float32")


# The clients are `TeacherClient`s with the client's own retry policy (jittered exponential
# back-off that honours retry_after_s, retries spread over the replicas, a deadline per call);
# every try they make is counted through the client's `on_try` hook.
LOAD_POLICY = dict(deadline_s=60.0)  # RetryPolicy's defaults otherwise: what a student uses


class Tally:
    """Every try of every client (`on_try`), by outcome, and the latency of answered and refused ones."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.outcomes: Counter = Counter()
        self.answered: list[float] = []
        self.refused: list[float] = []

    def on_try(self, _address: str, path: str, outcome: str, took: float) -> None:
        if path != "/v1/score":  # (a replica's info probe before its first request)
            return
        with self.lock:
            self.outcomes[outcome] += 1
            (self.answered if outcome == "200" else self.refused if outcome == "503" else []).append(took)


def http_clients(url: str, clients: int, tally: Tally) -> list[TeacherClient]:
    """A client per closed-loop client, as separate students would be (each its own connection)."""
    return [TeacherClient(url, retry=RetryPolicy(**LOAD_POLICY), on_try=tally.on_try, timeout=60.0) for _ in range(clients)]


def zenoh_clients(address: str, clients: int, tally: Tally) -> list[TeacherClient]:
    """One client (one zenoh session) shared by every closed-loop client: it picks the replica with
    the fewest outstanding requests, as a trainer's client does."""
    shared = TeacherClient(address, retry=RetryPolicy(**LOAD_POLICY), on_try=tally.on_try, timeout=60.0)
    return [shared] * clients


def closed_loop(clients: list[TeacherClient], tally: Tally, stop: threading.Event, first: int = 0) -> tuple[Counter, list[threading.Thread]]:
    """One thread per entry of `clients`, each scoring one request after another through its
    client until `stop`; -> (calls answered / given up, the threads). `first`: the first client's
    number (each client's request is its own)."""
    done = Counter()

    def client(i: int) -> None:
        req = score_request(first + i)
        while not stop.is_set():
            try:
                clients[i].score_request(req)
                outcome = "requests"
            except TeacherUnavailable:
                outcome = "gave_up"
            with tally.lock:
                done[outcome] += 1

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(len(clients))]
    for t in threads:
        t.start()
    return done, threads


def _joined(threads: list[threading.Thread], clients: list[TeacherClient], target: str) -> None:
    for t in threads:
        t.join(timeout=90)  # a call in flight ends within its deadline
    if any(t.is_alive() for t in threads):
        raise TimeoutError(f"{target}: a client did not finish its last call within 90 s")
    for c in {id(c): c for c in clients}.values():
        c.close()


def _pct(xs: list[float], q: int) -> float | None:
    return 1e3 * statistics.quantiles(xs, n=100, method="inclusive")[q - 1] if len(xs) >= 2 else (1e3 * xs[0] if xs else None)


def run_load(clients: list[TeacherClient], tally: Tally, target: str, *, seconds: float, warmup: float, max_queue: int,
             pid: int | None) -> LoadResult:
    """`closed_loop` in this process for `seconds`; `pid`: the server whose VmRSS is read after
    `warmup` seconds and at the end."""
    stop = threading.Event()
    done, threads = closed_loop(clients, tally, stop)
    time.sleep(min(warmup, seconds))
    warm = rss_mb(pid) if pid else None
    time.sleep(max(0.0, seconds - warmup))
    end = rss_mb(pid) if pid else None
    stop.set()
    _joined(threads, clients, target)
    return LoadResult(target, len(clients), seconds, max_queue, dict(tally.outcomes), _pct(tally.answered, 50), _pct(tally.answered, 99),
                      _pct(tally.refused, 99), done["requests"], done["gave_up"], warm, end)


MAKERS = {"http": lambda where, n, tally: http_clients(where, n, tally), "zenoh": lambda where, n, tally: zenoh_clients(where, n, tally)}
CLIENTS_PER_PROCESS = 16  # 128 client threads in one Python process tripled the latencies they measured (the GIL), not the server's


def _load_worker(kind: str, where: str, n: int, first: int, go, results) -> None:
    """A load process: `n` clients (numbered from `first`) that run from `go` until `go` clears."""
    tally = Tally()
    clients = MAKERS[kind](where, n, tally)
    results.put("ready")
    go.wait()
    stop = threading.Event()
    done, threads = closed_loop(clients, tally, stop, first)
    while go.is_set():
        time.sleep(0.05)
    stop.set()
    _joined(threads, clients, "a load process")
    results.put((dict(tally.outcomes), tally.answered, tally.refused, dict(done)))


def run_load_spread(kind: str, where: str, n: int, target: str, *, seconds: float, warmup: float, max_queue: int,
                    pid: int | None) -> LoadResult:
    """`n` closed-loop clients spread over processes of `CLIENTS_PER_PROCESS` (as separate students
    are), `kind` "http" (a client each) or "zenoh" (a client per process), for `seconds`."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    go, results = ctx.Event(), ctx.Queue()
    sizes = [min(CLIENTS_PER_PROCESS, n - i) for i in range(0, n, CLIENTS_PER_PROCESS)]
    procs = [ctx.Process(target=_load_worker, args=(kind, where, k, sum(sizes[:j]), go, results), daemon=True) for j, k in enumerate(sizes)]
    for p in procs:
        p.start()
    for _ in procs:
        if results.get(timeout=120) != "ready":
            raise RuntimeError(f"{target}: a load process failed to start")
    go.set()
    time.sleep(min(warmup, seconds))
    warm = rss_mb(pid) if pid else None
    time.sleep(max(0.0, seconds - warmup))
    end = rss_mb(pid) if pid else None
    go.clear()
    outcomes, answered, refused, done = Counter(), [], [], Counter()
    for _ in procs:
        o, a, r, d = results.get(timeout=180)
        outcomes.update(o)
        answered += a
        refused += r
        done.update(d)
    for p in procs:
        p.join(timeout=30)
    return LoadResult(target, n, seconds, max_queue, dict(outcomes), _pct(answered, 50), _pct(answered, 99), _pct(refused, 99),
                      done["requests"], done["gave_up"], warm, end)


def load_scenarios(teacher: Path, logs: Path, *, clients: list[int], seconds: float, warmup: float, max_queue: int,
                   say: Callable[[str], None] = lambda _: None) -> list[LoadResult]:
    """HTTP to one replica at each client count; then the largest count over zenoh to that replica
    alone, and to it and a second one. RSS is the first replica's throughout."""
    out: list[LoadResult] = []
    with Replicas(teacher, logs, args=("--max-queue", str(max_queue))) as pool:
        pool.start("r0", http=True)

        def measure(kind: str, where: str, target: str, n: int) -> None:
            r = run_load_spread(kind, where, n, target, seconds=seconds, warmup=warmup, max_queue=max_queue, pid=pool.procs["r0"].pid)
            say(f"{target}, {n} clients: {r.outcomes}, p50 {_ms(r.p50_ms)} ms, p99 {_ms(r.p99_ms)} ms, refusal p99 {_ms(r.refusal_p99_ms)} ms, "
                f"drain {_ms(r.drain_ms)} ms, RSS {r.rss_warm_mb:.0f} -> {r.rss_end_mb:.0f} MiB")
            out.append(r)

        for n in clients:
            measure("http", pool.urls["r0"], "HTTP, 1 replica", n)
        # the zenoh runs see only r0 at first: the second replica starts after
        measure("zenoh", pool.address, "zenoh, 1 replica", max(clients))
        pool.start("r1")
        measure("zenoh", pool.address, "zenoh, 2 replicas", max(clients))
        say(f"replicas stopped: exit codes {pool.close()}")
    return out


def determinism_cost(teacher: Path, logs: Path, *, clients: int, seconds: float, say: Callable[[str], None] = lambda _: None) -> list[LoadResult]:
    """The same closed-loop load against `sopd teacher serve` and `sopd teacher serve --deterministic`
    (each request computed alone: no batching), one after the other in this run, a queue large
    enough to refuse nothing: what batch-invariant replies cost in answered requests."""
    from teacher_server.serve import teacher_process

    out = []
    for target, extra in (("HTTP, default", ()), ("HTTP, --deterministic", ("--deterministic",))):
        with teacher_process(teacher, args=("--device", "cpu", "--max-queue", str(4 * clients), *extra), env=ENV,
                             log=logs / f"{target.split()[-1].strip('-')}.log") as url:
            r = run_load_spread("http", url, clients, target, seconds=seconds, warmup=min(2.0, seconds / 2), max_queue=4 * clients, pid=None)
        say(f"{target}, {clients} clients: {r.outcomes.get('200', 0)} answered, p50 {_ms(r.p50_ms)} ms")
        out.append(r)
    return out


# ---- faults over zenoh -----------------------------------------------------------------------


@dataclass
class FaultResult:
    kills: list[dict] = field(default_factory=list)  # {"replica", "after_step", "restarted_s"} per SIGKILL
    steps: list[int] = field(default_factory=list)  # the train steps in metrics.jsonl, in order
    checkpoint_step: int | None = None
    exit_code: int | None = None
    max_teacher_wait_ms: float | None = None
    served: dict[str, int] = field(default_factory=dict)  # score requests each replica answered since it last started
    seconds: float = 0.0
    log_tail: str = ""

    @property
    def lost(self) -> int:
        """Steps missing or logged twice, plus checkpointed steps that were never logged."""
        last = max(self.steps, default=0)
        dup = len(self.steps) - len(set(self.steps))
        return (last - len(set(self.steps))) + dup + max(0, (self.checkpoint_step or 0) - last)


def _train_steps(out: Path) -> list[dict]:
    """The train records of a run's metrics.jsonl so far (whole lines only: it may be mid-write)."""
    path = out / "metrics.jsonl"
    text = path.read_text() if path.exists() else ""
    return [r for r in map(json.loads, text[: text.rfind("\n") + 1].splitlines()) if r.get("kind") == "train"]


def requests_ok(pool: Replicas, name: str) -> int:
    """Score requests replica `name` has answered, from its zenoh `stats` key."""
    r = pool.watch.request(pool.prefixes[name], "stats", b"", codec.JSON, 10.0)
    return int(json.loads(r.content)["requests_ok"])


def fault_run(teacher: Path, student: Path, data: Path, work: Path, *, kills: int = 2, steps_between: int = 2,
              step_timeout: float = 60.0, trainer_args: tuple[str, ...] = (), say: Callable[[str], None] = lambda _: None) -> FaultResult:
    """Train against two `--no-http` replicas behind a router; SIGKILL them in turn `kills` times
    (each restarted before the other is killed), `steps_between` steps apart; then SIGTERM the run."""
    out, result = work / "run", FaultResult()
    t0 = time.monotonic()
    with Replicas(teacher, work / "logs") as pool:
        pool.start("r0", "r1")
        cmd = [*SOPD, "student", "train", "--teacher", pool.address, "--model", str(student), "--data", str(data), "--out", str(out),
               "--max-steps", "100000", "--batch-size", "1", "--samples-per-prompt", "2", "--max-new-tokens", "8", "--lr", "1e-3",
               "--no-progress", "--teacher-timeout", "20", "--teacher-deadline", "60", *trainer_args]
        log_path = work / "logs" / "trainer.log"
        with open(log_path, "w") as log:
            trainer = subprocess.Popen(cmd, env=ENV, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        exited = lambda: None if trainer.poll() is None else f"the trainer exited with {trainer.returncode}"  # noqa: E731
        try:
            def reach(n: int, timeout: float) -> int:
                wait_for(lambda: len(_train_steps(out)) >= n, timeout, f"step {n} logged", exited)
                return len(_train_steps(out))

            say("replicas up; trainer started")
            done = reach(1, 240.0)  # start-up: imports, the student's load, the teacher's attach check
            for k in range(kills):
                victim = ("r0", "r1")[k % 2]
                done = reach(done + steps_between, step_timeout)
                say(f"step {done}: SIGKILL {victim}")
                pool.kill(victim)
                t_kill = time.monotonic()
                pool.start(victim)
                back = time.monotonic() - t_kill
                # the trainer uses it again before the other one is killed: then one is always alive
                wait_for(lambda: requests_ok(pool, victim) > 0, step_timeout, f"a request served by the restarted {victim}", exited)
                say(f"{victim} back after {back:.1f}s and serving; {len(_train_steps(out))} steps logged")
                result.kills.append({"replica": victim, "after_step": done, "restarted_s": round(back, 1)})
                done = len(_train_steps(out))
            reach(done + steps_between, step_timeout)  # the run goes on after the last fault
            result.served = {name: requests_ok(pool, name) for name in ("r0", "r1")}
            trainer.send_signal(signal.SIGTERM)
            result.exit_code = trainer.wait(timeout=120)
        finally:
            if trainer.poll() is None:
                trainer.kill()
                trainer.wait(timeout=30)
            result.log_tail = log_path.read_text(errors="replace")[-3000:]
    records = _train_steps(out)
    result.steps = [r["step"] for r in records]
    result.max_teacher_wait_ms = max((r.get("teacher_wait_ms") or 0.0 for r in records), default=None)
    from student_worker import checkpoint

    with contextlib.suppress(checkpoint.CheckpointError):
        result.checkpoint_step = checkpoint.read_trainer_state(checkpoint.resolve(out))["step"]
    result.seconds = time.monotonic() - t0
    return result


# ---- a replica that hangs ----------------------------------------------------------------------


@dataclass
class HangResult:
    steps: list[int] = field(default_factory=list)  # the train steps in metrics.jsonl, in order
    checkpoint_step: int | None = None
    exit_code: int | None = None
    stopped_after_step: int | None = None  # SIGSTOP
    resumed_after_step: int | None = None  # SIGCONT
    hung_s: float = 0.0
    served_while_hung: int = 0  # score requests the other replica answered while this one hung
    longest_step_ms: float | None = None
    log_tail: str = ""

    @property
    def lost(self) -> int:
        return FaultResult(steps=self.steps, checkpoint_step=self.checkpoint_step).lost


def _trainer(teacher_address: str, student: Path, data: Path, out: Path, log_path: Path, *extra: str) -> subprocess.Popen:
    cmd = [*SOPD, "student", "train", "--teacher", teacher_address, "--model", str(student), "--data", str(data), "--out", str(out),
           "--max-steps", "100000", "--batch-size", "1", "--samples-per-prompt", "2", "--max-new-tokens", "8", "--lr", "1e-3",
           "--no-progress", *extra]
    with open(log_path, "w") as log:
        return subprocess.Popen(cmd, env=ENV, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def hang_run(teacher: Path, student: Path, data: Path, work: Path, *, hung_s: float = 20.0, steps_between: int = 2,
             teacher_timeout: float = 5.0, step_timeout: float = 120.0, say: Callable[[str], None] = lambda _: None) -> HangResult:
    """Train against two `--no-http` replicas behind a router; SIGSTOP one (alive to the OS and,
    until its zenoh lease runs out, to liveliness; silent to requests) for `hung_s` seconds while
    the run goes on, then SIGCONT it and wait until it serves again; then SIGTERM the run. Each try
    waits `teacher_timeout` s (the per-request deadline), then goes to the other replica."""
    out, result = work / "run", HangResult()
    (work / "logs").mkdir(parents=True, exist_ok=True)
    with Replicas(teacher, work / "logs") as pool:
        pool.start("r0", "r1")
        log_path = work / "logs" / "trainer.log"
        trainer = _trainer(pool.address, student, data, out, log_path, "--teacher-timeout", f"{teacher_timeout:g}", "--teacher-deadline", "120")
        exited = lambda: None if trainer.poll() is None else f"the trainer exited with {trainer.returncode}"  # noqa: E731
        hung = pool.procs["r0"]
        try:
            def reach(n: int, timeout: float) -> int:
                wait_for(lambda: len(_train_steps(out)) >= n, timeout, f"step {n} logged", exited)
                return len(_train_steps(out))

            done = reach(1, 240.0)
            done = reach(done + steps_between, step_timeout)
            before = {name: requests_ok(pool, name) for name in ("r0", "r1")}  # (asked while both answer)
            hung.send_signal(signal.SIGSTOP)
            t_stop, result.stopped_after_step = time.monotonic(), done
            say(f"step {done}: SIGSTOP r0")
            done = reach(done + steps_between, step_timeout)  # the run goes on while r0 hangs
            wait_for(lambda: time.monotonic() - t_stop >= hung_s, hung_s + 1, "the hang's length", exited)
            result.served_while_hung = requests_ok(pool, "r1") - before["r1"]
            hung.send_signal(signal.SIGCONT)
            result.hung_s, result.resumed_after_step = time.monotonic() - t_stop, len(_train_steps(out))
            say(f"step {result.resumed_after_step}: SIGCONT r0 after {result.hung_s:.0f} s; r1 served {result.served_while_hung} meanwhile")
            wait_for(lambda: pool.live("r0") and requests_ok(pool, "r0") > before["r0"], step_timeout + 60,
                     "a request served by r0 after SIGCONT", exited)
            reach(len(_train_steps(out)) + steps_between, step_timeout)
            trainer.send_signal(signal.SIGTERM)
            result.exit_code = trainer.wait(timeout=120)
        finally:
            if hung.poll() is None:
                hung.send_signal(signal.SIGCONT)  # (a stopped process cannot act on the SIGTERM that closes the pool)
            if trainer.poll() is None:
                trainer.kill()
                trainer.wait(timeout=30)
            result.log_tail = log_path.read_text(errors="replace")[-3000:]
    records = _train_steps(out)
    result.steps = [r["step"] for r in records]
    result.longest_step_ms = max((r.get("step_ms") or 0.0 for r in records), default=None)
    from student_worker import checkpoint

    with contextlib.suppress(checkpoint.CheckpointError):
        result.checkpoint_step = checkpoint.read_trainer_state(checkpoint.resolve(out))["step"]
    return result


@dataclass
class HungAloneResult:
    exit_code: int | None = None
    waited_s: float = 0.0  # from SIGSTOP to the trainer's exit
    last_step: int = 0
    checkpoint_step: int | None = None
    log_tail: str = ""


def hang_alone_run(teacher: Path, student: Path, data: Path, work: Path, *, teacher_timeout: float = 3.0, deadline: float = 15.0,
                   say: Callable[[str], None] = lambda _: None) -> HungAloneResult:
    """Train against one HTTP teacher and SIGSTOP it for good: the trainer retries within
    `deadline`, then exits with the teacher-unavailable code, a checkpoint of its last step kept."""
    from teacher_server.serve import teacher_process

    out, result, procs = work / "run", HungAloneResult(), []
    (work / "logs").mkdir(parents=True, exist_ok=True)
    log_path = work / "logs" / "trainer.log"
    with teacher_process(teacher, args=("--device", "cpu"), env=ENV, log=work / "logs" / "teacher.log", on_spawn=procs.append) as url:
        trainer = _trainer(url, student, data, out, log_path, "--teacher-timeout", f"{teacher_timeout:g}", "--teacher-deadline", f"{deadline:g}")
        exited = lambda: None if trainer.poll() is None else f"the trainer exited with {trainer.returncode}"  # noqa: E731
        try:
            wait_for(lambda: len(_train_steps(out)) >= 2, 240.0, "step 2 logged", exited)
            procs[0].send_signal(signal.SIGSTOP)
            t_stop = time.monotonic()
            say(f"step {len(_train_steps(out))}: SIGSTOP the only teacher")
            result.exit_code = trainer.wait(timeout=deadline + 4 * teacher_timeout + 120)
            result.waited_s = time.monotonic() - t_stop
        finally:
            procs[0].send_signal(signal.SIGCONT)
            if trainer.poll() is None:
                trainer.kill()
                trainer.wait(timeout=30)
            result.log_tail = log_path.read_text(errors="replace")[-3000:]
    result.last_step = max((r["step"] for r in _train_steps(out)), default=0)
    from student_worker import checkpoint

    with contextlib.suppress(checkpoint.CheckpointError):
        result.checkpoint_step = checkpoint.read_trainer_state(checkpoint.resolve(out))["step"]
    return result


# ---- hostile input ---------------------------------------------------------------------------


def hostile_run(teacher: Path, n_http: int, n_zenoh: int) -> dict:
    """benchmarks/hostile_input.py's inputs against an in-process tiny teacher: the first `n_http`
    over HTTP, the first `n_zenoh` over zenoh; the histograms by kind, the bad ones, and the status
    of a valid request afterwards."""
    from teacher_server.serve import BackgroundServer

    inputs = hostile_input.hostile_inputs(max(n_http, n_zenoh))
    with BackgroundServer(hostile_input.server_config(teacher)) as srv:
        over_http = hostile_input.send_http(srv.url, inputs[:n_http])
        with hostile_input.zenoh_beside(srv) as (pool, prefix):
            over_zenoh = hostile_input.send_zenoh(pool, prefix, inputs[:n_zenoh])
        after = hostile_input.send_http(srv.url, inputs[:1], 1)[0][1]  # input 0 is a valid frame
    return {"http": hostile_input.histogram(over_http), "zenoh": hostile_input.histogram(over_zenoh),
            "bad": [(h.index, h.kind, s) for h, s in hostile_input.bad(over_http) + hostile_input.bad(over_zenoh)], "after": after}


# ---- the report ------------------------------------------------------------------------------


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def load_table(rows: list[LoadResult]) -> list[str]:
    out = ["| target | clients x s | tries | 200 | 503 + Retry-After | anything else | refused | calls gave up | p50 (ms) | p99 (ms) "
           "| queue drain (ms) | refusal p99 (ms) | server RSS after warm-up -> end (MiB) |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        rss = "-" if r.rss_warm_mb is None else f"{r.rss_warm_mb:.0f} -> {r.rss_end_mb:.0f} ({100 * r.rss_growth:+.1f}%)"
        other = ", ".join(f"{k}: {v}" for k, v in r.outcomes.items() if k not in ("200", "503")) or "0"
        out.append(f"| {r.target} | {r.clients} x {r.seconds:g} | {r.sent:,} | {r.outcomes.get('200', 0):,} | {r.outcomes.get('503', 0):,} "
                   f"| **{other}** | {100 * r.refused_share:.1f}% | {r.gave_up:,} | {_ms(r.p50_ms)} | {_ms(r.p99_ms)} | {_ms(r.drain_ms)} "
                   f"| {_ms(r.refusal_p99_ms)} | {rss} |")
    return out


def hostile_table(hist: dict[str, Counter]) -> list[str]:
    statuses = sorted({s for c in hist.values() for s in c})
    out = ["| kind | " + " | ".join(statuses) + " |", "|---|" + "---:|" * len(statuses)]
    for kind, c in hist.items():
        out.append(f"| {kind} | " + " | ".join(f"{c.get(s, 0):,}" for s in statuses) + " |")
    total = Counter()
    for c in hist.values():
        total.update(c)
    out.append("| **all** | " + " | ".join(f"**{total.get(s, 0):,}**" for s in statuses) + " |")
    return out


def verdicts(loads: list[LoadResult], fault: FaultResult, hostile: dict, hang: HangResult, alone: HungAloneResult) -> list[tuple[str, bool]]:
    """The must-hold statements and whether this run met them."""
    one = [r for r in loads if r.target.endswith("1 replica")]
    z1 = next(r for r in loads if r.target == "zenoh, 1 replica")
    z2 = next(r for r in loads if r.target == "zenoh, 2 replicas")
    http = [r for r in loads if r.target.startswith("HTTP")]
    top = max(http, key=lambda r: r.clients)
    return [
        ("every request answered 200 or refused 503 + Retry-After, nothing else", all(r.other == 0 for r in loads)),
        (f"HTTP at {top.clients} clients: refusals' p99 <= 250 ms and at most a fifth of accepted requests' p99",
         top.refusal_p99_ms is not None and top.p99_ms is not None and top.refusal_p99_ms <= min(250.0, top.p99_ms / 5)),
        (f"HTTP at {top.clients} clients: accepted requests' p99 within 2x of the queue's drain time",
         top.p99_ms is not None and top.drain_ms is not None and top.p99_ms <= 2 * top.drain_ms),
        (f"zenoh at {z1.clients} clients: one replica answers at least 90% as many requests as HTTP",
         z1.outcomes.get("200", 0) >= 0.9 * top.outcomes.get("200", 0)),
        ("zenoh: two replicas answer at least 1.7x as many requests as one", z2.outcomes.get("200", 0) >= 1.7 * z1.outcomes.get("200", 0)),
        ("the server's RSS at the end within 10% of after warm-up", all(r.rss_growth is not None and abs(r.rss_growth) <= 0.10 for r in one)),
        ("the refusals fall with two replicas behind zenoh", z2.refused_share < z1.refused_share),
        ("the queue bound was reached (some 503s at the largest load)", max(http, key=lambda r: r.clients).outcomes.get("503", 0) > 0),
        ("every fault survived, no step lost", fault.lost == 0 and len(fault.kills) > 0 and fault.exit_code == 143),
        ("a replica hung (SIGSTOP) under a zenoh training run: no step lost, the run went on, the replica used again after SIGCONT",
         hang.lost == 0 and hang.exit_code == 143 and hang.served_while_hung > 0),
        ("the only HTTP teacher hung: the trainer exits with the teacher-unavailable code (3), its last step checkpointed",
         alone.exit_code == 3 and alone.checkpoint_step == alone.last_step >= 2),
        ("hostile input: no 5xx, no dropped connection, a valid request answered afterwards", not hostile["bad"] and hostile["after"] == "200"),
    ]


def deterministic_share(det: list[LoadResult]) -> float:
    """Requests `--deterministic` answered per request the default answered, same load, same run."""
    return det[1].outcomes.get("200", 0) / max(1, det[0].outcomes.get("200", 0))


def report(args: argparse.Namespace, loads: list[LoadResult], fault: FaultResult, hostile: dict, took: float, load_avg: tuple[float, float],
           det: list[LoadResult], hang: HangResult, alone: HungAloneResult) -> str:
    import torch

    n_http, n_zenoh = (sum(sum(c.values()) for c in hostile[k].values()) for k in ("http", "zenoh"))
    steps = sorted(set(fault.steps))
    lines = [
        "## Reliability (`benchmarks/reliability.py`)",
        "",
        f"`{' '.join(['benchmarks/reliability.py', *sys.argv[1:]])}` on {datetime.date.today().isoformat()}: "
        f"{platform.machine()}, {os.cpu_count()} cores (shared with other work: load average {load_avg[0]:.1f} at the start, "
        f"{load_avg[1]:.1f} at the end), Python {platform.python_version()}, torch {torch.__version__}; {took / 60:.1f} minutes in all. "
        "Every process on loopback: the tiny xs teacher (random weights, tiny vocabulary, float32 on CPU, one torch thread per "
        "process), a small score request (text prompt, 2 answers x 6 tokens, top_k 8).",
        "",
        "### Must hold",
        "",
        *[f"- [{'x' if ok else ' '}] {what}" for what, ok in verdicts(loads, fault, hostile, hang, alone)],
        "",
        f"### Load: closed-loop clients against `sopd teacher serve --max-queue {args.max_queue}`",
        "",
        "Each client scores one request after another through a `TeacherClient` with the client's own retry policy "
        "(jittered exponential back-off that honours `retry_after_s`, retries spread over replicas, a 60 s deadline per "
        f"call); every try is counted through its `on_try` hook. The clients run {CLIENTS_PER_PROCESS} to a process, as "
        "separate students would. Over HTTP each client has its own connection; over zenoh those of a process share one "
        "client (one session), which sends each try to the replica with the fewest outstanding requests. "
        "\"Anything else\" is another status, a 503 without Retry-After or a try that got no reply: it must be 0. "
        "p50/p99: answered tries, client side; queue drain: the time the replica takes to work off a full queue at the "
        f"rate it answered in that run ({args.max_queue} requests). RSS: the first replica's VmRSS after {args.warmup:g} s "
        "of the run and at its end.",
        "",
        *load_table(loads),
        "",
        "### Faults over zenoh: replicas SIGKILLed under a training run",
        "",
        "`sopd student train --teacher zenoh:ROUTER` (xs student, batch 1, 2 samples, 8 new tokens) against two "
        "`sopd teacher serve --no-http` replicas; each SIGKILL is followed by a restart of that replica before the other "
        "is killed, so one is always alive; once every fault has happened the run is stopped with SIGTERM (it checkpoints "
        "and exits 143).",
        "",
        f"- faults survived: **{len(fault.kills)}** SIGKILL(s) (" + "; ".join(
            f"{k['replica']} after step {k['after_step']}, back in {k['restarted_s']:.0f} s" for k in fault.kills) + ")",
        f"- steps logged: {len(fault.steps)} ({steps[0] if steps else '-'}..{steps[-1] if steps else '-'}), each once: "
        f"{len(steps) == len(fault.steps) == (steps[-1] if steps else 0)}; checkpoint at step {fault.checkpoint_step}; exit code {fault.exit_code}",
        f"- **steps lost: {fault.lost}**; the longest wait for the teacher in one step: {_ms(fault.max_teacher_wait_ms)} ms; "
        f"{fault.seconds:.0f} s in all",
        "",
        "### A replica that hangs: SIGSTOP under a training run",
        "",
        f"`sopd student train --teacher zenoh:ROUTER --teacher-timeout 5` against two `--no-http` replicas; one is SIGSTOPped "
        f"(alive to the OS and, until its lease runs out, to zenoh liveliness; silent to requests) for {hang.hung_s:.0f} s, then "
        "SIGCONTed; the run is stopped with SIGTERM once the replica has served again.",
        "",
        f"- stopped after step {hang.stopped_after_step}, resumed after step {hang.resumed_after_step}; the other replica answered "
        f"{hang.served_while_hung} score requests meanwhile",
        f"- **steps lost: {hang.lost}**; {len(hang.steps)} steps logged; the longest step {_ms(hang.longest_step_ms)} ms; exit code {hang.exit_code}",
        f"- one HTTP teacher SIGSTOPped for good (`--teacher-timeout 3 --teacher-deadline 15`): the trainer exited with "
        f"**{alone.exit_code}** after {alone.waited_s:.0f} s, its last step {alone.last_step} checkpointed (checkpoint at step "
        f"{alone.checkpoint_step})",
        "",
        f"### `--deterministic`: what batch-invariant replies cost ({args.det_clients} closed-loop clients x {args.det_seconds:g} s each)",
        "",
        "The same load against `sopd teacher serve` and then `sopd teacher serve --deterministic` (each request computed alone, "
        "in shapes of its own: a reply does not depend on its batch-mates), a queue that refuses nothing.",
        "",
        "| teacher | answered | per second | p50 (ms) | p99 (ms) |",
        "|---|---:|---:|---:|---:|",
        *[f"| {r.target} | {r.outcomes.get('200', 0):,} | {r.outcomes.get('200', 0) / r.seconds:.1f} | {_ms(r.p50_ms)} | {_ms(r.p99_ms)} |" for r in det],
        "",
        f"`--deterministic` answered **{deterministic_share(det):.2f}x** the default's requests.",
        "",
        f"### Hostile input: {n_http:,} inputs over HTTP, {n_zenoh:,} over zenoh (`benchmarks/hostile_input.py`'s generator)",
        "",
        "Only 4xx, or 200 where a mutation stays valid; never a 5xx or a dropped connection. "
        f"Bad: {len(hostile['bad'])}; a valid request afterwards: {hostile['after']}.",
        "",
        "HTTP:",
        "",
        *hostile_table(hostile["http"]),
        "",
        "zenoh:",
        "",
        *hostile_table(hostile["zenoh"]),
    ]
    return "\n".join(lines)


QUICK = dict(clients=[4, 16], seconds=5.0, warmup=2.0, kills=1, hostile=130, hostile_zenoh=52, det_clients=8, det_seconds=5.0, hang_seconds=10.0)
FULL = dict(clients=[32, 128], seconds=60.0, warmup=10.0, kills=2, hostile=2600, hostile_zenoh=390, det_clients=16, det_seconds=30.0, hang_seconds=30.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help=f"a short run: {QUICK}")
    p.add_argument("--clients", type=int, nargs="+", default=None, help=f"client counts of the HTTP load (default {FULL['clients']})")
    p.add_argument("--seconds", type=float, default=None, help=f"seconds per load point (default {FULL['seconds']:g})")
    p.add_argument("--warmup", type=float, default=None, help=f"seconds into a load point at which RSS is first read (default {FULL['warmup']:g})")
    p.add_argument("--max-queue", type=int, default=8, help="the teacher's --max-queue (requests)")
    p.add_argument("--kills", type=int, default=None, help=f"replicas SIGKILLed under the training run (default {FULL['kills']})")
    p.add_argument("--hostile", type=int, default=None, help=f"hostile inputs over HTTP (default {FULL['hostile']})")
    p.add_argument("--hostile-zenoh", type=int, default=None, help=f"... and over zenoh (default {FULL['hostile_zenoh']})")
    p.add_argument("--hang-seconds", type=float, default=None, help=f"how long a replica stays SIGSTOPped (default {FULL['hang_seconds']:g})")
    p.add_argument("--det-clients", type=int, default=None, help=f"clients of the --deterministic cost run (default {FULL['det_clients']})")
    p.add_argument("--det-seconds", type=float, default=None, help=f"seconds of each side of it (default {FULL['det_seconds']:g})")
    p.add_argument("--cache-dir", default=None, help="tiny models' cache (models.tiny.cached_tiny; 'tmp' = a fresh folder)")
    p.add_argument("--write", type=Path, default=None, help="write the report between the markers of this file (docs/RELIABILITY.md)")
    args = p.parse_args(argv)
    for k, v in (QUICK if args.quick else FULL).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    from models.tiny import cached_tiny
    from task.synth import synthesize

    def say(text: str) -> None:
        print(f"[{time.monotonic() - t0:6.0f}s] {text}", file=sys.stderr, flush=True)

    t0, load_avg = time.monotonic(), os.getloadavg()[0]
    teacher, student = cached_tiny("teacher", "xs", cache_dir=args.cache_dir), cached_tiny("student", "xs", cache_dir=args.cache_dir)
    work = Path(tempfile.mkdtemp(prefix="sopd-reliability-"))  # kept when a scenario fails: the processes' logs are there
    say(f"work folder {work}")
    say(f"load: clients {args.clients} x {args.seconds:g} s, --max-queue {args.max_queue}")
    loads = load_scenarios(teacher, work / "load", clients=args.clients, seconds=args.seconds, warmup=args.warmup,
                           max_queue=args.max_queue, say=say)
    say(f"faults: {args.kills} SIGKILLs under a training run")
    synthesize(work / "data", n=16, seed=0, size=112)
    fault = fault_run(teacher, student, work / "data" / "train.jsonl", work / "fault", kills=args.kills, say=say)
    say(f"faults: {len(fault.kills)} survived, {fault.lost} steps lost, exit {fault.exit_code}")
    say(f"hang: SIGSTOP one of two replicas for {args.hang_seconds:g} s under a training run, then one HTTP teacher for good")
    hang = hang_run(teacher, student, work / "data" / "train.jsonl", work / "hang", hung_s=args.hang_seconds, say=say)
    alone = hang_alone_run(teacher, student, work / "data" / "train.jsonl", work / "hang-alone", say=say)
    say(f"hang: {hang.lost} steps lost, longest step {_ms(hang.longest_step_ms)} ms; alone: exit {alone.exit_code} after {alone.waited_s:.0f} s")
    say(f"hostile input: {args.hostile} over HTTP, {args.hostile_zenoh} over zenoh")
    hostile = hostile_run(teacher, args.hostile, args.hostile_zenoh)
    say(f"--deterministic's cost: {args.det_clients} clients x {args.det_seconds:g} s, default then --deterministic")
    (work / "determinism").mkdir(parents=True, exist_ok=True)
    det = determinism_cost(teacher, work / "determinism", clients=args.det_clients, seconds=args.det_seconds, say=say)
    text = report(args, loads, fault, hostile, time.monotonic() - t0, (load_avg, os.getloadavg()[0]), det, hang, alone)
    print(text)
    held = verdicts(loads, fault, hostile, hang, alone)
    print("SUMMARY reliability " + "; ".join(f"{r.target} x{r.clients}: {r.outcomes.get('200', 0)} ok, {r.outcomes.get('503', 0)} refused, "
                                             f"{r.other} other" for r in loads)
          + f"; faults {len(fault.kills)}, steps lost {fault.lost}; hostile bad {len(hostile['bad'])}; --deterministic answers "
            f"{deterministic_share(det):.2f}x the default's; must-hold {sum(ok for _, ok in held)}/{len(held)}")
    if args.write:
        from compare_methods import write_section

        write_section(args.write, text, MARK_BEGIN, MARK_END)
        print(f"-> {args.write}", file=sys.stderr)
    if not all(ok for _, ok in held):
        print(f"a must-hold line failed: the processes' logs are in {work}", file=sys.stderr)
        return 1
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

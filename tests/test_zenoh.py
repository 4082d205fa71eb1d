"""Teacher pools over zenoh, with real sessions on 127.0.0.1 (multicast scouting off): a router in
this process and real `sopd teacher serve` replica processes (tiny xs teacher) connected to it.

Load spread over 3 replicas from 4 clients, a replica killed with SIGKILL mid-stream, a replica
that starts late (zenoh only, --no-http) and exits 0 on SIGTERM, a wrong password refused by the
router, a 20 MB reply equal byte for byte to the HTTP one, a reply over the client's message size
refused clearly, a replica serving another model refused, `sopd teacher info`, a student
trained over zenoh with the losses it gets over HTTP, and processes that exit by themselves.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh

from protocol import codec
from protocol.client import RetryPolicy, TeacherClient, make_request
from protocol.errors import ErrorCode, SopdError
from protocol.load import load, parse_metrics
from protocol.zenoh_transport import Router, ZenohPool, free_endpoint, replica_prefix, slug, token_key
from protocol.zenoh_transport import make_config as zenoh_config
from student_fixtures import data_dir, make_config, start_teacher, train_records  # noqa: F401 (fixtures)
from sopd.info import survey
from teacher_server.serve import teacher_process

REPO = Path(__file__).resolve().parents[1]
ANSWERS = [[10 + i, 20 + 2 * i, 30 + i, 40, 50 + i][: 2 + i % 4] for i in range(10)]  # 10 distinct answers
MESSAGES = [{"role": "user", "content": "Where should the robot go?"}]


def request(i: int, **kw):
    return make_request(MESSAGES, [ANSWERS[i % len(ANSWERS)]], temperature=2.0, top_k=8, logprobs_dtype="float32", **kw)


class Pool:
    """A router and named replica processes connected to it; stopped (and checked: exit 0) at the end."""

    def __init__(self, model: Path):
        self.model = model
        self.endpoint = free_endpoint()
        self.address = "zenoh:" + self.endpoint
        self.router = Router([self.endpoint])
        self.urls: dict[str, str] = {}
        self.procs: dict[str, subprocess.Popen] = {}
        self._cms: dict[str, object] = {}

    def start(self, *names: str) -> None:
        def one(name):
            cm = teacher_process(self.model, args=["--zenoh-connect", self.endpoint, "--replica-id", name], timeout=600,
                                 on_spawn=lambda p: self.procs.__setitem__(name, p))
            return name, cm, cm.__enter__()

        with ThreadPoolExecutor(len(names)) as ex:  # the processes start side by side
            for name, cm, url in ex.map(one, names):
                self._cms[name], self.urls[name] = cm, url

    def prefix(self, name: str) -> str:
        return f"zenoh:sopd/teacher/{slug(self.model.name)}/{name}"

    def served_ok(self, name: str) -> int:
        return load(parse_metrics(httpx.get(self.urls[name] + "/metrics").text))["requests_ok"]

    def close(self) -> dict[str, int]:
        for cm in self._cms.values():
            cm.__exit__(None, None, None)
        self.router.close()
        return {name: p.returncode for name, p in self.procs.items()}


@pytest.fixture(scope="module")
def pool(tiny_teacher):
    p = Pool(tiny_teacher)
    try:
        p.start("r1", "r2", "r3")
        yield p
    finally:
        codes = p.close()
    killed = getattr(p, "killed", set())
    assert all(code == 0 for name, code in codes.items() if name not in killed), f"replicas did not exit 0 on SIGTERM: {codes}"


@pytest.fixture(scope="module")
def expected(pool):
    """The reply to each distinct answer, over HTTP from r1."""
    with TeacherClient(pool.urls["r1"]) as c:
        return [c.score_request(request(i)) for i in range(len(ANSWERS))]


def assert_same(reply, want) -> None:
    np.testing.assert_array_equal(reply.topk_ids, want.topk_ids)
    for name in ("topk_logprobs", "entropy", "tail_logprob", "sampled_logprob"):
        np.testing.assert_allclose(getattr(reply, name), getattr(want, name), atol=1e-5, rtol=0, err_msg=name)


def served(clients) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in clients:
        for r in c.replicas():
            out[r["address"]] = out.get(r["address"], 0) + r["served"]
    return out


# ---------------------------------------------------------------------------------------------


def test_three_replicas_share_300_requests_from_4_clients(pool, expected):
    before = {n: pool.served_ok(n) for n in ("r1", "r2", "r3")}
    clients = [TeacherClient(pool.address, retry=RetryPolicy(deadline_s=60)) for _ in range(4)]
    try:
        def stream(ci: int) -> list[tuple[int, object]]:
            return [(i, clients[ci].score_request(request(i))) for i in range(ci * 75, ci * 75 + 75)]

        with ThreadPoolExecutor(4) as ex:
            results = [r for part in ex.map(stream, range(4)) for r in part]
        counts = served(clients)
    finally:
        for c in clients:
            c.close()
    assert sorted(i for i, _ in results) == list(range(300))  # every request answered, once
    for i, reply in results:
        assert_same(reply, expected[i % len(ANSWERS)])
    assert sum(counts.values()) == 300
    shares = {a: n / 300 for a, n in counts.items()}
    assert set(shares) == {pool.prefix(n) for n in ("r1", "r2", "r3")}
    assert all(0.20 <= s <= 0.47 for s in shares.values()), shares
    # The replicas computed each request once: their own counters rose by 300 in all.
    assert sum(pool.served_ok(n) - before[n] for n in before) == 300


def test_a_20mb_reply_over_zenoh_equals_the_http_reply_byte_for_byte(pool):
    answers = [[(7 * a + t) % 900 + 5 for t in range(128)] for a in range(32)]  # 4096 positions x 1216 fp32 = 20 MB
    req = make_request(MESSAGES, answers, temperature=2.0, top_k=8, return_full_logprobs=True, logprobs_dtype="float32")
    with TeacherClient(pool.address) as z:
        over_zenoh = z.score_request(req)
        who = next(r["address"] for r in z.replicas() if r["served"])
    name = who.rsplit("/", 1)[-1]
    with TeacherClient(pool.urls[name]) as h:
        over_http = h.score_request(req)
    untimed = {"queue_ms": 0.0, "compute_ms": 0.0}  # the only fields that may differ: how long it took
    frame = codec.encode_reply(over_zenoh.model_copy(update=untimed))
    assert len(frame) > 20e6
    assert frame == codec.encode_reply(over_http.model_copy(update=untimed))


def test_generate_over_zenoh_equals_http_and_refuses_alike(pool):
    with TeacherClient(pool.address) as z:
        over_zenoh = z.generate(MESSAGES, max_new_tokens=6, temperature=1.0, seed=5, n=2)
        with pytest.raises(SopdError) as e:
            z.generate(MESSAGES, max_new_tokens=z.info().limits.max_new_tokens + 1)
    assert (e.value.status, e.value.code, e.value.param) == (400, ErrorCode.INVALID_REQUEST, "max_new_tokens")
    with TeacherClient(pool.urls["r1"]) as h:
        over_http = h.generate(MESSAGES, max_new_tokens=6, temperature=1.0, seed=5, n=2)
    assert [a.token_ids for a in over_zenoh.answers] == [a.token_ids for a in over_http.answers]


def test_a_reply_over_the_clients_message_size_is_a_clear_error(pool, tmp_path):
    config = tmp_path / "small.json5"
    config.write_text(json.dumps({"scouting": {"multicast": {"enabled": False}}, "transport": {"link": {"rx": {"max_message_size": 1_000_000}}}}))
    req = make_request(MESSAGES, [[5] * 128] * 4, return_full_logprobs=True, logprobs_dtype="float32")  # ~2.5 MB
    with TeacherClient(pool.address, zenoh_config=str(config), retry=RetryPolicy(deadline_s=10)) as c:
        with pytest.raises(SopdError) as e:
            c.score_request(req)
    assert e.value.code == ErrorCode.PAYLOAD_TOO_LARGE and "max_message_size" in e.value.message
    assert e.value.status == 413 and e.value.is_refusal  # zenoh has no status: the code's, as over HTTP


def test_a_late_replica_is_picked_up_and_a_zenoh_only_replica_exits_cleanly(pool, expected):
    with TeacherClient(pool.address, retry=RetryPolicy(deadline_s=60)) as c:
        assert len(c.replicas()) == 3
        cmd = [sys.executable, "-m", "sopd.cli", "teacher", "serve", "--model", str(pool.model), "--no-http",
               "--zenoh-connect", pool.endpoint, "--replica-id", "late", "--log-level", "warning"]
        late = subprocess.Popen(cmd)
        try:
            deadline = time.monotonic() + 600  # start-up on a busy 2-core machine
            while len(c.replicas()) < 4:  # no restart: the client sees its token appear
                assert late.poll() is None and time.monotonic() < deadline, "the late replica did not come up"
                time.sleep(0.1)
            for i in range(16):
                assert_same(c.score_request(request(i)), expected[i % len(ANSWERS)])
            by = {r["address"]: r["served"] for r in c.replicas()}
            assert by[pool.prefix("late")] >= 2, by
        finally:
            late.send_signal(signal.SIGTERM)
            assert late.wait(timeout=60) == 0
        deadline = time.monotonic() + 5
        while len(c.replicas()) > 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pool.prefix("late") not in {r["address"] for r in c.replicas()}
        assert_same(c.score_request(request(3)), expected[3])


def test_a_replica_serving_another_model_is_refused(pool, tiny_student, expected):
    """The first replica admitted defines the pool (r1, first in the list); the other one, a
    Qwen2.5-VL with another tokenizer, is refused when first chosen and never used."""
    with start_teacher(tiny_student) as other, TeacherClient([pool.urls["r1"], other.url]) as c:
        replies = [c.score_request(request(i)) for i in range(6)]
        rows = {r["address"]: r for r in c.replicas()}
        info = {r["address"]: r for r in survey(f"{pool.urls['r1']},{other.url}")}  # `sopd teacher info` over HTTP
    assert info[pool.urls["r1"]]["matches"] and not info[other.url]["matches"] and info[other.url]["answers"]
    assert info[pool.urls["r1"]]["load"]["requests_ok"] == pool.served_ok("r1")
    assert rows[pool.urls["r1"]]["refused"] is None and rows[pool.urls["r1"]]["served"] == 6
    assert "serves" in rows[other.url]["refused"] and rows[other.url]["served"] == 0, rows
    for i, reply in enumerate(replies):
        assert_same(reply, expected[i % len(ANSWERS)])


def test_teacher_info_lists_every_replica_with_the_metrics_numbers(pool):
    code = ("import json, sys; from sopd.cli import main; rc = main(['teacher', 'info', '--teacher', sys.argv[1], '--json']); "
            "assert 'torch' not in sys.modules, 'teacher info imported torch'; sys.exit(rc)")
    out = subprocess.run([sys.executable, "-c", code, pool.address], capture_output=True, text=True, timeout=60, cwd=REPO, env=os.environ)
    assert out.returncode == 0, out.stderr
    rows = {r["address"]: r for r in json.loads(out.stdout)}
    assert set(rows) >= {pool.prefix(n) for n in ("r1", "r2", "r3")}
    fingerprints = {r["fingerprint"] for r in rows.values()}
    assert len(fingerprints) == 1 and all(r["answers"] and r["matches"] and r["model"] == pool.model.name for r in rows.values())
    for n in ("r1", "r2", "r3"):
        assert rows[pool.prefix(n)]["load"]["requests_ok"] == pool.served_ok(n)


def test_router_with_user_and_password_refuses_a_wrong_password(tmp_path):
    (tmp_path / "users").write_text("alice:secret\n")
    endpoint = free_endpoint()

    def config(name: str, auth: dict) -> str:
        path = tmp_path / name
        path.write_text(json.dumps({"scouting": {"multicast": {"enabled": False}}, "transport": {"auth": {"usrpwd": auth}}}))
        return str(path)

    router_cfg = config("router.json5", {"user": "router", "password": "router-pw", "dictionary_file": str(tmp_path / "users")})
    with Router([endpoint], config_file=router_cfg):
        with TeacherClient("zenoh:" + endpoint, zenoh_config=config("good.json5", {"user": "alice", "password": "secret"})) as ok:
            assert ok.replicas() == []  # connected; nothing serves here
        with pytest.raises(ConnectionError) as e:
            TeacherClient("zenoh:" + endpoint, zenoh_config=config("bad.json5", {"user": "alice", "password": "wrong"}))
    assert "authentication failed" in str(e.value) and endpoint in str(e.value)


def test_a_client_that_never_closes_still_exits(pool):
    code = ("import sys; from protocol.client import TeacherClient; c = TeacherClient(sys.argv[1]); "
            "print(c.info().model); c.score([{'role': 'user', 'content': 'hi'}], [[5, 6]])")
    out = subprocess.run([sys.executable, "-c", code, pool.address], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == pool.model.name


def test_a_student_trains_over_zenoh_with_the_losses_of_http(pool, tiny_student, data_dir, tmp_path):  # noqa: F811
    from student_worker.train import train

    runs = {}
    for name, address in (("http", pool.urls["r1"]), ("zenoh", pool.address)):
        cfg = make_config(tiny_student, address, data_dir, tmp_path / name, max_steps=3, seed=0)
        assert train(cfg) == 0
        runs[name] = [r["loss"] for r in train_records(tmp_path / name)]
    assert len(runs["zenoh"]) == 3
    assert runs["zenoh"] == pytest.approx(runs["http"], rel=1e-5)


def test_a_replica_killed_mid_stream_loses_no_request(pool, expected):
    """SIGKILL r3 while 2 clients stream 80 requests: each completes once, correctly; the dead
    replica is dropped from both clients within 1 s."""
    clients = [TeacherClient(pool.address, retry=RetryPolicy(deadline_s=60)) for _ in range(2)]
    dead = pool.prefix("r3")
    done = threading.Event()
    gone_after: list[float] = []
    try:
        assert all(dead in {r["address"] for r in c.replicas()} for c in clients)
        progress = [0]

        def stream(ci: int):
            out = []
            for i in range(ci * 40, ci * 40 + 40):
                out.append((i, clients[ci].score_request(request(i))))
                progress[0] += 1
            return out

        def killer():
            while progress[0] < 20:
                time.sleep(0.005)
            pool.killed = {"r3"}
            pool.procs["r3"].send_signal(signal.SIGKILL)
            t0 = time.monotonic()
            while any(dead in {r["address"] for r in c.replicas()} for c in clients) and time.monotonic() - t0 < 10:
                time.sleep(0.005)
            gone_after.append(time.monotonic() - t0)
            done.set()

        k = threading.Thread(target=killer)
        k.start()
        with ThreadPoolExecutor(2) as ex:
            results = [r for part in ex.map(stream, range(2)) for r in part]
        k.join(timeout=30)
        counts = served(clients)
    finally:
        for c in clients:
            c.close()
    assert sorted(i for i, _ in results) == list(range(80))
    for i, reply in results:
        assert_same(reply, expected[i % len(ANSWERS)])
    assert dead not in counts  # dropped
    assert done.is_set() and gone_after[0] < 1.0, gone_after


def test_discovery_survives_a_callback_that_raises(caplog):
    """A pool's on_change that raises once is logged, and later tokens are still reported."""
    endpoint = free_endpoint()
    seen: list[str] = []

    def on_change(pool, announced, alive):
        seen.append(announced.replica)
        if len(seen) == 1:
            raise RuntimeError("a bug in the caller's callback")

    with Router([endpoint]):
        replica = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
        pool = ZenohPool(endpoint, on_change)
        try:
            tokens = [replica.liveliness().declare_token(token_key(replica_prefix("m", name), 10, "ab" * 8)) for name in ("r1", "r2")]
            deadline = time.monotonic() + 10
            while "r2" not in seen and time.monotonic() < deadline:
                time.sleep(0.01)
            for t in tokens:
                t.undeclare()
        finally:
            pool.close()
            replica.close()
    assert seen[:2] == ["r1", "r2"]
    assert "a bug in the caller's callback" in caplog.text and "discovery goes on" in caplog.text


def test_bad_addresses_say_what_is_wrong():
    with pytest.raises(ValueError, match="zenoh:tcp/127.0.0.1:7447"):
        TeacherClient("zenoh:")
    with pytest.raises(ValueError, match="must start with http://, https:// or zenoh:"):
        TeacherClient("http://127.0.0.1:1,ftp://x")
    endpoint = free_endpoint()  # nothing listens there
    with pytest.raises(ConnectionError, match="nothing answers there"):
        TeacherClient("zenoh:" + endpoint)

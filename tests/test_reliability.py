"""benchmarks/reliability.py's scenarios as tests: the load scenario at its smallest size against an
in-process tiny teacher with a queue bound of 1 (every try answered 200 or refused 503 +
Retry-After, over HTTP and zenoh), and, marked slow, the fault scenario: a `sopd student train`
run over zenoh whose two `--no-http` replicas are SIGKILLed in turn (one always alive, the
killed one restarted) completes every step exactly once.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from student_fixtures import data_dir  # noqa: F401 (fixture)

from teacher_server.engine import EngineConfig
from teacher_server.serve import BackgroundServer, ServeConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import hostile_input  # noqa: E402 (benchmarks/ is not a package)
import reliability  # noqa: E402


@pytest.fixture(scope="module")
def busy_server(tiny_teacher):
    """A teacher that takes one request at a time: 8 clients must find it full."""
    with BackgroundServer(ServeConfig(EngineConfig(model=str(tiny_teacher), max_seq_len=128), port=0, max_queue=1, max_wait_ms=0)) as s:
        yield s


def assert_answered_or_refused(r: reliability.LoadResult) -> None:
    assert set(r.outcomes) <= {"200", "503"}, r.outcomes  # nothing else: no 5xx, no 503 without Retry-After, no drop
    assert r.outcomes.get("200", 0) > 0 and r.outcomes.get("503", 0) > 0, r.outcomes  # served, and the bound was met
    assert r.other == 0 and r.p50_ms is not None and r.p50_ms <= r.p99_ms


def test_a_full_queue_under_load_answers_or_refuses_with_retry_after_over_http_and_zenoh(busy_server):
    tally = reliability.Tally()
    clients = reliability.http_clients(busy_server.url, 8, tally)
    over_http = reliability.run_load(clients, tally, "HTTP, 1 replica", seconds=1.5, warmup=0.5, max_queue=1, pid=None)
    assert_answered_or_refused(over_http)
    assert over_http.requests == over_http.outcomes["200"] and over_http.gave_up == 0  # every call ended with its reply
    with hostile_input.zenoh_beside(busy_server) as (pool, _prefix):
        tally = reliability.Tally()
        clients = reliability.zenoh_clients("zenoh:" + pool.endpoint, 8, tally)
        over_zenoh = reliability.run_load(clients, tally, "zenoh, 1 replica", seconds=1.5, warmup=0.5, max_queue=1, pid=None)
    assert_answered_or_refused(over_zenoh)
    table = reliability.load_table([over_http, over_zenoh])
    assert len(table) == 4 and f"| {over_http.sent:,} | {over_http.outcomes['200']:,} |" in table[2]
    assert over_http.drain_ms == pytest.approx(1e3 * 1.5 / over_http.outcomes["200"])  # one request's share of the run


@pytest.mark.slow
def test_replicas_killed_in_turn_under_a_zenoh_training_run_lose_no_step(tiny_teacher, tiny_student, data_dir, tmp_path):  # noqa: F811
    result = reliability.fault_run(tiny_teacher, tiny_student, data_dir / "train.jsonl", tmp_path, kills=2, steps_between=2)
    assert [k["replica"] for k in result.kills] == ["r0", "r1"], result.log_tail  # each killed once, the other alive
    assert result.exit_code == 143, result.log_tail  # stopped by our SIGTERM after the faults, not by an error
    assert result.steps == list(range(1, len(result.steps) + 1)), result.steps  # every step once, none skipped
    assert result.steps[-1] > result.kills[-1]["after_step"] and result.checkpoint_step == result.steps[-1]
    assert result.lost == 0
    assert result.served["r0"] > 0 and result.served["r1"] > 0, result.served  # the restarted replicas are used again
    assert "Traceback" not in result.log_tail and "ERROR" not in result.log_tail, result.log_tail


@pytest.mark.slow
def test_a_replica_that_hangs_under_a_zenoh_training_run_is_avoided_until_it_answers_and_no_step_is_lost(tiny_teacher, tiny_student, data_dir, tmp_path):  # noqa: F811
    r = reliability.hang_run(tiny_teacher, tiny_student, data_dir / "train.jsonl", tmp_path, hung_s=15.0)
    assert r.exit_code == 143, r.log_tail  # stopped by our SIGTERM, not by an error
    assert r.steps == list(range(1, len(r.steps) + 1)) and r.lost == 0, r.steps  # every step once, none skipped
    assert r.resumed_after_step > r.stopped_after_step and r.served_while_hung > 0  # the run went on through the other replica
    assert r.steps[-1] > r.resumed_after_step and r.checkpoint_step == r.steps[-1]


@pytest.mark.slow
def test_a_trainer_whose_only_teacher_hangs_retries_within_its_deadline_then_exits_unavailable_with_a_checkpoint(tiny_teacher, tiny_student, data_dir, tmp_path):  # noqa: F811
    from student_worker.exits import EXIT_TEACHER

    r = reliability.hang_alone_run(tiny_teacher, tiny_student, data_dir / "train.jsonl", tmp_path, teacher_timeout=3.0, deadline=15.0)
    assert r.exit_code == EXIT_TEACHER, r.log_tail
    assert 15.0 <= r.waited_s <= 15.0 + 2 * 3.0 + 60, r.waited_s  # it waited its deadline, not forever (slack: a step in flight, start-up)
    assert r.checkpoint_step == r.last_step >= 2, (r.checkpoint_step, r.last_step)  # the last completed step kept
    assert "teacher" in r.log_tail.lower()

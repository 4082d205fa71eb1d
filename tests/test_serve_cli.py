"""`sopd teacher serve` start-up failures: the process exits non-zero with a message saying why;
`teacher_process` refuses at once what it could never see come up, and its replica does not
outlive the process that started it."""

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_serve_exits_nonzero_when_the_model_cannot_load(tmp_path):
    missing = tmp_path / "no-such-model"
    proc = subprocess.run(
        [sys.executable, "-m", "sopd.cli", "teacher", "serve", "--model", str(missing), "--port", "0"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 1
    assert f"model folder {missing} does not exist" in proc.stderr



def test_serve_on_a_port_in_use_says_so_in_one_line_and_exits_2(caplog, monkeypatch):
    """In this process (the model is never loaded: the socket is bound first); an exception would propagate here."""
    import logging
    import socket

    from sopd import cli

    monkeypatch.setattr(sys, "argv", list(sys.argv))  # cli.main sets sys.argv: put it back after the test
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with caplog.at_level(logging.INFO):
            rc = cli.main(["teacher", "serve", "--model", "no-such-model", "--port", str(port)])
    assert rc == 2
    errors = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(errors) == 1 and errors[0].exc_info is None, [r.getMessage() for r in errors]
    line = errors[0].getMessage()
    assert "\n" not in line and f"port {port}" in line and "in use" in line and "--port" in line, line


def test_serve_refuses_a_negative_feature_cache(caplog, monkeypatch):
    import logging

    from sopd import cli

    monkeypatch.setattr(sys, "argv", list(sys.argv))
    with caplog.at_level(logging.INFO):
        rc = cli.main(["teacher", "serve", "--model", "no-such-model", "--port", "0", "--feature-cache-entries", "-1"])
    assert rc == 2
    assert any("--feature-cache-entries must be 0 or more, got -1" in r.getMessage() for r in caplog.records)


def test_teacher_process_refuses_a_no_http_replica_at_once():
    """A --no-http replica writes no port file: waiting for one would last the whole timeout."""
    import time

    from teacher_server.serve import teacher_process

    t0 = time.monotonic()
    with pytest.raises(ValueError, match="liveliness token"):
        with teacher_process("no-such-model", args=["--zenoh-connect", "tcp/127.0.0.1:1", "--no-http"], timeout=600):
            pass
    assert time.monotonic() - t0 < 5


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's reaper may be slow to collect it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_a_replica_from_teacher_process_ends_when_its_parent_is_killed(tiny_teacher, tmp_path):
    """SIGKILL to the process inside a `teacher_process` block runs no `finally`; the replica still
    ends (it drains and exits) instead of holding its port and a core as an orphan."""
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import time
        from teacher_server.serve import teacher_process
        with teacher_process({str(tiny_teacher)!r}, timeout=300, on_spawn=lambda p: print(p.pid, flush=True)):
            print("ready", flush=True)
            time.sleep(600)
    """))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        replica = int(parent.stdout.readline())
        assert parent.stdout.readline().strip() == "ready" and _running(replica)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 60
        while _running(replica) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _running(replica), "the replica outlived the process that started it"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(parent.pid, signal.SIGKILL)  # the group: the parent and, if the test failed, its replica

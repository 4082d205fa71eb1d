"""`sopd cluster up` as the real console command: router + 2 teacher replicas over zenoh + 2 trainer
ranks under torchrun, run to the end, and interrupted with SIGINT mid-run; either way every process
it started (torchrun's workers included) is gone afterwards, checked by pid, by process group and
by an environment marker that every descendant inherits."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import psutil
import pytest

from student_worker.metrics import read_jsonl

REPO = Path(__file__).resolve().parents[1]
MARKER = "SOPD_CLUSTER_TEST_RUN"


class Launch:
    """`sopd cluster up ...` in a child process; its output collected line by line, and every
    descendant seen while it runs."""

    def __init__(self, tmp: Path, *args: str):
        self.marker = uuid.uuid4().hex
        env = {**os.environ, MARKER: self.marker, "PYTHONUNBUFFERED": "1"}
        cmd = [sys.executable, "-m", "sopd.cli", "cluster", "up", "--out", str(tmp), "--stop-timeout", "60", *args]
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self.seen: dict[int, float] = {}  # pid -> create time of every descendant observed
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._reader.start()

    def watch(self) -> None:
        try:
            for p in psutil.Process(self.proc.pid).children(recursive=True):
                self.seen[p.pid] = p.create_time()
        except psutil.NoSuchProcess:
            pass

    def wait_for(self, pattern: str, timeout: float = 600) -> None:
        deadline = time.monotonic() + timeout
        while not any(re.search(pattern, line) for line in self.lines):
            assert self.proc.poll() is None, f"exited with {self.proc.returncode} before {pattern!r}:\n{self.output}"
            assert time.monotonic() < deadline, f"no {pattern!r} after {timeout}s:\n{self.output}"
            self.watch()
            time.sleep(0.1)

    def finish(self, timeout: float = 600) -> int:
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None:
            assert time.monotonic() < deadline, f"still running after {timeout}s:\n{self.output}"
            self.watch()
            time.sleep(0.1)
        self._reader.join(timeout=10)
        return self.proc.returncode

    @property
    def output(self) -> str:
        return "".join(self.lines)[-6000:]

    def started(self) -> dict[str, int]:
        return {m[1]: int(m[2]) for line in self.lines if (m := re.search(r"\[cluster\] started (\S+): pid (\d+) \(process group \2\)", line))}

    def assert_nothing_left(self) -> None:
        started = self.started()
        assert set(started) == {"router", "teacher-0", "teacher-1", "students"}, started
        for name, pid in started.items():
            with pytest.raises(ProcessLookupError):
                os.killpg(pid, 0)  # the whole process group is gone, not only its leader
        assert len(self.seen) >= 6, self.seen  # router, 2 replicas, torchrun and its 2 workers at least
        for pid, created in self.seen.items():
            try:
                alive = psutil.Process(pid).create_time() == created and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
            except psutil.NoSuchProcess:
                alive = False
            assert not alive, f"pid {pid} outlived `sopd cluster up`"
        leftovers = []
        for p in psutil.process_iter():
            try:
                if p.environ().get(MARKER) == self.marker:
                    leftovers.append((p.pid, p.cmdline()))
            except (psutil.AccessDenied, psutil.NoSuchProcess, psutil.ZombieProcess):
                pass
        assert not leftovers, leftovers


@pytest.mark.slow
def test_cluster_up_runs_to_the_end_and_leaves_nothing(tmp_path):
    run = Launch(tmp_path, "--teachers", "2", "--students", "2", "--steps", "3")
    try:
        assert run.finish() == 0, run.output
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    assert "2 teacher replicas ready" in run.output and "the trainers exited with code 0" in run.output
    steps = [r["step"] for r in read_jsonl(tmp_path / "train" / "metrics.jsonl") if r["kind"] == "train"]
    assert steps == [1, 2, 3]
    assert all(f"[cluster] step {s}/3" in run.output for s in steps)
    assert (tmp_path / "train" / "step_000003").is_dir()
    assert re.search(r"2 rank\(s\) on cpu", run.output), run.output  # one torchrun job of 2 ranks
    run.assert_nothing_left()


@pytest.mark.slow
def test_cluster_up_stops_everything_on_ctrl_c_mid_run(tiny_teacher, tiny_student, tmp_path):
    # The session's xs models (the presets `cluster up` would pick): the launcher then never
    # imports torch to name its cache folder (~5 s); the test above runs the default path.
    run = Launch(tmp_path, "--teachers", "2", "--students", "2", "--steps", "200",
                 "--teacher-model", str(tiny_teacher), "--student-model", str(tiny_student))
    try:
        run.wait_for(r"\[cluster\] step 1/200")  # replicas up, training started
        run.watch()
        run.proc.send_signal(signal.SIGINT)
        assert run.finish(timeout=180) == 130, run.output
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    out = run.output
    assert "SIGINT: stopping every part" in out and "did not stop within" not in out  # all stopped on SIGTERM
    assert "stopped by signal" in out, out  # the trainers checkpointed on their SIGTERM
    steps = [r["step"] for r in read_jsonl(tmp_path / "train" / "metrics.jsonl") if r["kind"] == "train"]
    assert 1 <= len(steps) < 200 and (tmp_path / "train" / f"step_{steps[-1]:06d}").is_dir()
    run.assert_nothing_left()


def test_cluster_up_stops_everything_when_a_part_fails(tmp_path):
    """A replica that cannot load its model exits 1: the launcher stops the router and exits 1,
    before any trainer starts."""
    run = Launch(tmp_path, "--teachers", "1", "--students", "1", "--teacher-model", str(tmp_path / "no-such-model"),
                 "--data", str(tmp_path / "unused.jsonl"), "--student-model", str(tmp_path))
    try:
        assert run.finish(timeout=300) == 1, run.output
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    assert "teacher-0 exited with code 1 before the run ended" in run.output, run.output
    started = run.started()
    assert set(started) == {"router", "teacher-0"}, started  # the trainers never started
    for pid in started.values():
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)

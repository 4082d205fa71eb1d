"""The README's one-machine journeys after the teacher's, run as written: its teacher block, then
the two students under torchrun against it, then the two-replica zenoh pool beside it, every line
a real process in README order, in one folder laid out as `make demo` leaves it. The blocks are
read from the README (tests/test_readme.py extracts them); only what the tables below name is
swapped: the demo's checkpoints for the session's tiny models, the ports for free loopback ones,
the sizes for tiny ones. `&` lines are the servers, stopped at the end as `kill $(jobs -p)` would;
every wait has a deadline. tests/test_demo.py runs the teacher and query blocks on a real quick
demo's folder."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path, PurePosixPath

import pytest
from test_deploy import REPO, parse_sopd, shell_commands
from test_readme import DEMO, flag, journeys, sopd_argv

from sopd.demo import QUICK, prepare_data
from sopd.info import survey
from student_worker.config import from_args
from student_worker.metrics import read_jsonl

BLOCKS = ("teacher", "torchrun", "pool")  # README order: the students use the teacher; the pool runs beside it
SIZES = {"--max-steps": "2", "--max-new-tokens": "12", "--limit": "4"}  # the README's sizes -> tiny ones
STANDINS = {"teacher": "tiny_teacher", "warm": "tiny_student"}  # runs/demo/runs/NAME/step_*/model -> a session fixture
PROGRAMS = {"sopd": [sys.executable, "-m", "sopd.cli"], "torchrun": [sys.executable, "-m", "torch.distributed.run"], "curl": ["curl"]}
LINE_TIMEOUT = 300  # seconds for one foreground line (`sopd teacher info --wait-for` waits inside it)


def lines(name: str) -> list[tuple[list[str], bool]]:
    """The block's commands in order, each with whether its line sends it to the background (`&`)."""
    out = []
    for line in re.sub(r"\\\n", " ", journeys()[name]).splitlines():
        out += [(argv, line.rstrip().endswith("&")) for argv in shell_commands(line, {}, programs=None)]
    return out


def readme_ports() -> list[str]:
    """The ports the README's servers take: the teacher's --port, the router's --listen."""
    found = []
    for name in BLOCKS:
        for argv, _ in lines(name):
            if argv[:3] == ["sopd", "teacher", "serve"] and flag(argv, "--port"):
                found.append(flag(argv, "--port"))
            if argv[:2] == ["sopd", "router"]:
                found.append(flag(argv, "--listen").rsplit(":", 1)[1])
    return found


def free_port() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def substitute(argv: list[str], ports: dict[str, str]) -> list[str]:
    """argv with SIZES' values, `ports`' ports (`:8000`, `--port 8000`), and a checkpoint step of a
    run written here (`runs/X/step_000020`, not under runs/demo) as the tiny --max-steps'."""
    out = []
    for i, word in enumerate(argv):
        previous = argv[i - 1] if i else None
        if previous in SIZES:
            word = SIZES[previous]
        elif previous == "--port" and word in ports:
            word = ports[word]
        word = re.sub(r":(\d+)\b", lambda m: f":{ports.get(m[1], m[1])}", word)
        if word.startswith("runs/") and not PurePosixPath(word).is_relative_to(DEMO):
            word = re.sub(r"step_\d{6}", f"step_{int(SIZES['--max-steps']):06d}", word)
        out.append(word)
    return out


class Shell:
    """The README's "one shell": a foreground line runs to its end (within LINE_TIMEOUT, exit 0);
    a background line stays up, in its own process group, until `close`."""

    def __init__(self, cwd: Path):
        self.cwd, self.jobs = cwd, []
        self.env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
                    "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}

    def run(self, argv: list[str], background: bool) -> str:
        for job_argv, job, log in self.jobs:
            assert job.poll() is None, f"{' '.join(job_argv)} exited with {job.returncode}:\n{log.read_text()[-3000:]}"
        cmd = PROGRAMS[argv[0]] + argv[1:]
        if background:
            log = self.cwd / f"job{len(self.jobs)}.log"
            with log.open("w") as fh:
                proc = subprocess.Popen(cmd, cwd=self.cwd, env=self.env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
            self.jobs.append((argv, proc, log))
            return ""
        # its own process group too: torchrun's workers go with it if the line is cut short
        proc = subprocess.Popen(cmd, cwd=self.cwd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
        try:
            out = proc.communicate(timeout=LINE_TIMEOUT)[0]
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        assert proc.returncode == 0, f"{' '.join(argv)} exited with {proc.returncode}:\n{out[-5000:]}"
        return out

    def close(self) -> None:
        for _, proc, _ in self.jobs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for _, proc, _ in self.jobs:
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


@pytest.mark.slow
@pytest.mark.timeout(1500)  # about 12 process starts; minutes each when other jobs share the 2 cores
def test_the_torchrun_and_pool_journeys_run_as_written(request, tmp_path, monkeypatch):
    # `make demo`'s folder: its data (at --quick's size), its checkpoints as links to the tiny models
    prepare_data(QUICK, tmp_path / DEMO)
    for name in BLOCKS:
        for argv, _ in lines(name):
            for word in argv:
                parts = PurePosixPath(word).parts
                if PurePosixPath(word).is_relative_to(DEMO / "runs") and parts[3] in STANDINS:
                    (tmp_path / word).parent.mkdir(parents=True, exist_ok=True)
                    (tmp_path / word).unlink(missing_ok=True)
                    (tmp_path / word).symlink_to(request.getfixturevalue(STANDINS[parts[3]]), target_is_directory=True)
    ports = {port: free_port() for port in readme_ports()}
    assert len(ports) == 2, ports
    shell, outputs = Shell(tmp_path), {}
    try:
        for name in BLOCKS:
            for argv, background in lines(name):
                argv = substitute(argv, ports)
                outputs.setdefault(name, []).append((argv, shell.run(argv, background)))
        # the pool, asked after the training: both replicas answer, and both served it
        (info,) = [a for a, _ in outputs["pool"] if a[:3] == ["sopd", "teacher", "info"]]
        rows = survey(flag(info, "--teacher"))
    finally:
        shell.close()

    # the torchrun block: every step of both ranks (the global counts hold both ranks' prompts)
    (students, run_out) = [(a, out) for a, out in outputs["torchrun"] if a[0] == "torchrun"][0]
    nproc = int(flag(students, "--nproc-per-node"))
    cfg = from_args(parse_sopd(sopd_argv(students)[1:], monkeypatch))
    out = tmp_path / cfg.out
    steps = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in steps] == list(range(1, int(SIZES["--max-steps"]) + 1)), steps
    sampled_per_step = nproc * cfg.batch_size * cfg.grad_accum * cfg.samples_per_prompt
    assert all(round(r["sampled_frac"] * r["n_tokens"] / r["answer_len"]) == sampled_per_step for r in steps), steps
    assert f"{nproc} rank(s)" in run_out, run_out[-3000:]
    last = out / f"step_{int(SIZES['--max-steps']):06d}"
    assert sorted(p.name for p in last.glob("rng_rank*.pt")) == [f"rng_rank{r}.pt" for r in range(nproc)]
    assert list(out.rglob("events.out.tfevents.*")), "--report-to tensorboard wrote no event file"
    (evaluate,) = [(a, o) for a, o in outputs["torchrun"] if a[:2] == ["sopd", "eval"]]
    assert re.search(rf"^{SIZES['--limit']} examples: Action accuracy", evaluate[1], re.M), evaluate[1][-3000:]

    # the pool block: two replicas with the README's ids, each answered, each served the student
    replicas = [a for a, _ in outputs["pool"] if a[:3] == ["sopd", "teacher", "serve"]]
    assert len(rows) == len(replicas) == 2 and all(r["answers"] for r in rows), rows
    assert sorted(r["address"].rsplit("/", 1)[1] for r in rows) == sorted(flag(a, "--replica-id") for a in replicas), rows
    assert all(r["load"]["answer_tokens"] > 0 for r in rows), rows  # each scored some of the student's answers
    (pool_train,) = [a for a, _ in outputs["pool"] if a[:3] == ["sopd", "student", "train"]]
    pool_steps = [r["step"] for r in read_jsonl(tmp_path / flag(pool_train, "--out") / "metrics.jsonl") if r["kind"] == "train"]
    assert pool_steps == list(range(1, int(SIZES["--max-steps"]) + 1))

"""`sopd cluster up`: the deployment's topology as local processes, on the tiny models.

    sopd cluster up --teachers 2 --students 2 --steps 3

starts what docker-compose.yml and deploy/k8s run on a cluster, on this machine:

1. a zenoh router (`sopd router`) on a free loopback port;
2. N teacher replicas (`sopd teacher serve --zenoh-connect ROUTER`, HTTP on a free port too), and
   waits until all N have announced themselves over zenoh (their liveliness token means "model
   loaded");
3. M trainers as ONE torchrun job (`python -m torch.distributed.run --nproc-per-node M -m sopd.cli
   student train --teacher zenoh:ROUTER`, the command line the images run; gloo on the CPU), and
   prints each step from the run's metrics.jsonl.

Every child runs in its own session (process group) with its output prefixed by its name
(`[router]`, `[teacher-0]` ... `[teacher-N-1]` for N replicas, `[students]` for the torchrun job;
the launcher's own lines `[cluster]`). Everything stops when the trainers finish, when any part exits early, and on
Ctrl-C / SIGTERM: SIGTERM first (trainers write a checkpoint, replicas drain, the router closes),
in that order, then SIGKILL to whatever is left of each process group after `--stop-timeout`.
The launcher is a child subreaper (Linux), so a worker orphaned by torchrun is still ours to stop.
Exit code: the trainers' (0 when the run completed), 130 / 143 when interrupted, 1 when a part
failed. Children get OMP_NUM_THREADS=1: on a small machine N + M processes each running an
OpenMP team oversubscribe the cores (2-3x slower here).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol.flags import DeprecatedAlias

EXIT_FAILED = 1
PR_SET_CHILD_SUBREAPER = 36


@dataclass
class Child:
    """One started part: its name (the output prefix), command and process (leader of its own group)."""

    name: str
    cmd: list[str]
    proc: subprocess.Popen
    reader: threading.Thread | None = None

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None


@dataclass
class Cluster:
    """The children of one `cluster up`, in start order, and how to stop them."""

    stop_timeout: float = 30.0
    children: list[Child] = field(default_factory=list)
    descendants: dict = field(default_factory=dict)  # pid -> psutil.Process of every process seen under a part
    _print_lock: threading.Lock = field(default_factory=threading.Lock)

    def say(self, name: str, text: str) -> None:
        with self._print_lock:
            print(f"[{name}] {text}", flush=True)

    def start(self, name: str, cmd: list[str], env: dict[str, str], cwd: Path | None = None) -> Child:
        # start_new_session: a terminal's Ctrl-C reaches only the launcher, which stops the parts
        # in order; and each part is a process group that can be killed as one.
        proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, text=True, errors="replace", bufsize=1)
        child = Child(name, cmd, proc)
        child.reader = threading.Thread(target=self._stream, args=(child,), daemon=True)
        child.reader.start()
        self.children.append(child)
        self.say("cluster", f"started {name}: pid {proc.pid} (process group {proc.pid}): {shlex.join(cmd)}")
        return child

    def _stream(self, child: Child) -> None:
        for line in child.proc.stdout:
            text = line.rstrip("\n").split("\r")[-1]  # a progress bar's last state
            if text.strip():
                self.say(child.name, text)

    def track(self) -> None:
        """Remember every process under each part now (torchrun's workers live in sessions of
        their own, so their group is not the part's: they are stopped by pid)."""
        import psutil

        for c in self.children:
            try:
                for p in psutil.Process(c.proc.pid).children(recursive=True):
                    self.descendants.setdefault(p.pid, p)
            except psutil.NoSuchProcess:
                pass

    def failed(self, but: Child | None = None) -> Child | None:
        """The first part (other than `but`) that has exited on its own: a router or replica must
        outlive the run."""
        return next((c for c in self.children if c is not but and not c.alive), None)

    def stop(self, parts: list[Child] | None = None) -> None:
        """SIGTERM to each part's leader, latest started first (trainers, then replicas, then the
        router), waiting for each tier; then SIGKILL to every process group still there, and to
        any descendant left over (a torchrun worker lives in a session of its own)."""
        self.track()
        parts = list(reversed(parts if parts is not None else self.children))
        tiers: dict[str, list[Child]] = {}
        for c in parts:
            tiers.setdefault(c.name.split("-")[0], []).append(c)
        for tier in tiers.values():
            for c in tier:
                if c.alive:
                    _signal(c.proc.pid, signal.SIGTERM, group=False)
            t0 = time.monotonic()
            while any(c.alive for c in tier) and time.monotonic() - t0 < self.stop_timeout:  # re-read: a 2nd Ctrl-C sets it to 0
                time.sleep(0.05)
            for c in tier:
                if c.alive:
                    self.say("cluster", f"{c.name} did not stop within {time.monotonic() - t0:.0f}s of SIGTERM: SIGKILL")
        for c in parts:
            _signal(c.proc.pid, signal.SIGKILL, group=True)  # stragglers of its group, leader included
            c.proc.wait()
        _kill(self.descendants.values())
        for c in parts:
            if c.reader is not None:
                c.reader.join(timeout=5)


def _signal(pid: int, sig: int, *, group: bool) -> None:
    try:
        os.killpg(pid, sig) if group else os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass  # already gone


def _become_subreaper() -> None:
    """Orphans of our children (torchrun's workers, started in sessions of their own) are re-parented
    to us instead of init, so they are reaped here, not left as zombies. Linux only; elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
        except (OSError, AttributeError):
            pass


def _kill(procs) -> None:
    """SIGKILL each process still running (psutil checks it is the same process, not a reused
    pid), wait for it, and reap the orphans that were re-parented to us."""
    import psutil

    procs = list(procs)
    for p in procs:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(procs, timeout=10)
    for p in procs:
        try:
            os.waitpid(p.pid, os.WNOHANG)  # a zombie of ours (subreaper), if it is one
        except ChildProcessError:
            pass


def _port_open(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return True
    except OSError:
        return False


class _Interrupt:
    """Ctrl-C / SIGTERM: the first asks for a clean stop, a second one for SIGKILL at once."""

    def __init__(self, cluster: Cluster) -> None:
        self.cluster = cluster
        self.signum: int | None = None
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            self.cluster.stop_timeout = 0.0
        self.signum = signum

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def _follow(metrics: Path, pos: int, cluster: Cluster, total: int) -> int:
    """Print the train lines metrics.jsonl gained since byte `pos`; returns the new position."""
    if not metrics.exists():
        return pos
    with metrics.open() as fh:
        fh.seek(pos)
        chunk = fh.read()
    done = chunk[: chunk.rfind("\n") + 1]  # whole lines only
    for line in done.splitlines():
        r = json.loads(line)
        if r.get("kind") == "train":
            latency = f", teacher latency {r['teacher_ms']:.0f} ms" if r.get("teacher_ms") is not None else ""
            cluster.say("cluster", f"step {r['step']}/{total}: loss {r['loss']:.4f}, selected {r.get('selected_frac', 1.0):.2f}{latency}")
    return pos + len(done.encode())


def up(args: argparse.Namespace) -> int:
    from models.tiny import cached_tiny
    from protocol.zenoh_transport import free_endpoint

    work = Path(args.out).resolve()
    work.mkdir(parents=True, exist_ok=True)
    teacher_model = Path(args.teacher_model or cached_tiny("teacher", args.size))
    student_model = Path(args.student_model or cached_tiny("student", args.size))
    data = Path(args.data) if args.data else _synth_data(work / "data")
    endpoint = args.router or free_endpoint()
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "TOKENIZERS_PARALLELISM": "false", "PYTHONUNBUFFERED": "1"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH")) if p)
    out = work / "train"

    _become_subreaper()
    cluster = Cluster(stop_timeout=args.stop_timeout)
    interrupt = _Interrupt(cluster)
    code = EXIT_FAILED
    try:
        code = _run(args, cluster, interrupt, env, endpoint, (teacher_model, student_model), data, out)
    finally:
        cluster.stop()
        interrupt.restore()
    cluster.say("cluster", f"stopped every part; exit code {code}")
    return code


def _run(args, cluster: Cluster, interrupt: _Interrupt, env: dict[str, str], endpoint: str, models: tuple[Path, Path],
         data: Path, out: Path) -> int:
    """Start the parts in order and watch them; returns the exit code (`up` stops everything)."""
    from protocol.address import ZENOH_PREFIX
    from protocol.client import TeacherClient

    sopd = [sys.executable, "-m", "sopd.cli"]
    teacher_model, student_model = models
    students: Child | None = None

    def check() -> int | None:
        if interrupt.signum is not None:
            name = signal.Signals(interrupt.signum).name
            cluster.say("cluster", f"{name}: stopping every part (trainers checkpoint, replicas drain)")
            return 128 + interrupt.signum
        dead = cluster.failed(but=students)
        if dead is not None:
            cluster.say("cluster", f"{dead.name} exited with code {dead.proc.returncode} before the run ended: stopping every part")
            return EXIT_FAILED
        return None

    deadline = time.monotonic() + args.ready_timeout  # one budget for the router and the replicas

    def wait_until(ready, late: str) -> int | None:
        """Poll `ready()` while every part lives; an exit code when it never comes (`late()` says why)."""
        while not ready():
            if (code := check()) is not None:
                return code
            if time.monotonic() > deadline:
                cluster.say("cluster", late())
                return EXIT_FAILED
            time.sleep(0.1)
        return None

    # 1. the router, then wait until it accepts connections (replicas connect to it at start-up)
    cluster.start("router", [*sopd, "router", "--listen", endpoint], env)
    if (code := wait_until(lambda: _port_open(endpoint),
                           lambda: f"the router did not listen on {endpoint} within {args.ready_timeout:.0f}s")) is not None:
        return code

    # 2. the replicas, all loading side by side; ready = announced over zenoh
    for i in range(args.teachers):
        cluster.start(f"teacher-{i}", [*sopd, "teacher", "serve", "--model", str(teacher_model), "--port", "0", "--zenoh-connect", endpoint,
                                       "--replica-id", f"cluster-{i}", "--log-level", "warning", *shlex.split(args.teacher_args)], env)
    with TeacherClient(ZENOH_PREFIX + endpoint) as pool:
        code = wait_until(lambda: len(pool.replicas()) >= args.teachers,
                          lambda: f"{len(pool.replicas())} of {args.teachers} replicas ready after {args.ready_timeout:.0f}s")
    if code is not None:
        return code
    cluster.say("cluster", f"{args.teachers} teacher replicas ready behind zenoh:{endpoint}")

    # 3. the trainers: one torchrun job of M local ranks; DIR is a scratch folder, so each
    #    `cluster up` trains afresh (--overwrite: the run folder's own refusal would stop a second one)
    trainer = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={args.students}", "-m", "sopd.cli", "student", "train",
               "--teacher", ZENOH_PREFIX + endpoint, "--model", str(student_model), "--data", str(data), "--out", str(out), "--overwrite",
               "--max-steps", str(args.steps), "--method", args.method, "--batch-size", "1", "--samples-per-prompt", "2",
               "--max-new-tokens", "16", "--lr", "1e-3", "--no-progress", *shlex.split(args.trainer_args)]
    students = cluster.start("students", trainer, env)
    pos = 0
    while students.alive:
        cluster.track()
        pos = _follow(out / "metrics.jsonl", pos, cluster, args.steps)
        if (code := check()) is not None:
            return code
        time.sleep(0.2)
    _follow(out / "metrics.jsonl", pos, cluster, args.steps)
    code = students.proc.returncode
    cluster.say("cluster", f"the trainers exited with code {code}" + (f"; checkpoints in {out}" if code == 0 else ""))
    return code


def _synth_data(folder: Path) -> Path:
    """A few synthetic corridor scenes (task/synth.py), written once."""
    if not (folder / "train.jsonl").exists():
        from task.synth import synthesize

        synthesize(folder, n=16, seed=0, size=112)
    return folder / "train.jsonl"


def add_cli(groups) -> None:
    cluster = groups.add_parser("cluster", help="run the deployment's topology as local processes").add_subparsers(dest="cmd", required=True)
    p = cluster.add_parser("up", help="router + N teacher replicas over zenoh + M trainers under torchrun, on the tiny models",
                           description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, epilog="""exit codes:
  0      the trainers finished
  1      a part exited before the run ended, or never came up within --ready-timeout
  2      a wrong argument
  128+N  stopped by signal N (143: SIGTERM, 130: Ctrl-C); the trainers checkpoint first
  other  the trainers' own exit code (see `sopd student train --help`)""")
    p.add_argument("--teachers", type=int, default=2, help="teacher replicas (one process each)")
    p.add_argument("--students", type=int, default=2, help="trainer ranks (torchrun --nproc-per-node)")
    p.add_argument("--steps", type=int, default=3, help="optimizer steps the trainers run")
    p.add_argument("--method", default="sopd", help="the trainers' --method")
    p.add_argument("--size", default="xs", choices=["xs", "s", "m"], help="tiny model preset (models/tiny.py), built once and cached")
    p.add_argument("--teacher-model", default=None, metavar="DIR", help="a teacher model folder instead of the tiny preset")
    p.add_argument("--student-model", default=None, metavar="DIR", help="a student model folder instead of the tiny preset")
    p.add_argument("--data", default=None, metavar="DATA", help="training JSONL (default: 16 synthetic scenes in DIR/data)")
    p.add_argument("--out", default="runs/cluster", metavar="DIR", help="working folder: data, the trainers' --out (DIR/train)")
    p.add_argument("--dir", dest="out", action=DeprecatedAlias, new="--out", metavar="DIR")
    p.add_argument("--router", default=None, metavar="ENDPOINT", help="the router's endpoint (default a free tcp/127.0.0.1 port)")
    p.add_argument("--teacher-args", default="", metavar="ARGS", help="more `sopd teacher serve` flags, one string")
    p.add_argument("--trainer-args", default="", metavar="ARGS", help="more trainer flags, one string (they override the defaults)")
    p.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of every child")
    p.add_argument("--ready-timeout", type=float, default=600.0, help="seconds for the router and every replica to come up")
    p.add_argument("--stop-timeout", type=float, default=30.0, help="seconds each tier gets after SIGTERM before SIGKILL")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    for name in ("teachers", "students", "steps"):
        if getattr(args, name) < 1:
            print(f"error: --{name} must be >= 1, got {getattr(args, name)}", file=sys.stderr)
            return 2
    return up(args)

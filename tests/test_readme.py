"""The README's journeys (the ```bash blocks marked `<!-- journey: NAME -->`), read from the README
itself, never copied here: every `sopd` / `torchrun` line parses with the real CLI (a student run
is also built into a validated TrainConfig); `make install` installs and runs nothing else; each
path a command reads is written by an earlier command, or by `make demo` (tests/test_demo.py checks
those paths in a real quick demo's folder); the clients, the teacher and the pool agree on ports,
endpoints, devices and names; the compose commands name services, volumes and folders that
docker-compose.yml has. Nothing is started here: tests/test_demo.py runs the teacher and query
journeys as written (`run_teacher_and_query`) on its quick demo's folder; tests/test_cluster.py runs
the same pool topology."""

from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path, PurePosixPath

import pytest
import yaml
from test_deploy import REPO, check_command, compose_expand, shell_commands

from sopd.demo import DemoConfig

README = REPO / "README.md"
JOURNEYS = {"install", "teacher", "query", "torchrun", "pool", "compose"}  # what issue 19 asks the README to walk through
DEMO = PurePosixPath("runs/demo")  # `make demo`'s folder (`sopd demo` without --out)
READS = ("--model", "--data", "--image", "--eval-data")  # the flags whose value a command reads


def journeys() -> dict[str, str]:
    """NAME -> the script of the ```bash block after its marker."""
    return dict(re.findall(r"<!-- journey: (\w+) -->\n```bash\n(.*?)```", README.read_text(), re.S))


def commands(name: str, programs=("sopd", "torchrun")) -> list[list[str]]:
    return shell_commands(journeys()[name], {}, programs)


def flag(argv: list[str], name: str, default=None):
    """The value of `name` in argv (its last occurrence), else default."""
    values = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == name]
    return values[-1] if values else default


def sopd_argv(argv: list[str]) -> list[str]:
    """`torchrun ... -m sopd.cli ARGS` -> `sopd ARGS`."""
    return ["sopd", *argv[argv.index("sopd.cli") + 1:]] if argv[0] == "torchrun" else argv


def demo_path(word: str, cfg: DemoConfig) -> PurePosixPath | None:
    """A README path under runs/demo, relative to the demo's folder, with the checkpoint steps of
    `cfg` (the README names the full demo's: `DemoConfig()`); None for any other word."""
    if not word.startswith(f"{DEMO}/"):
        return None
    full, parts = DemoConfig(), list(PurePosixPath(word).relative_to(DEMO).parts)
    if parts[0] == "runs" and len(parts) > 2 and parts[2].startswith("step_"):
        steps = f"{parts[1]}_steps"  # runs/teacher -> teacher_steps
        assert parts[2] == f"step_{getattr(full, steps):06d}", f"{word}: the demo's {parts[1]} run ends at step {getattr(full, steps)}"
        parts[2] = f"step_{getattr(cfg, steps):06d}"
    return PurePosixPath(*parts)


def demo_paths(cfg: DemoConfig) -> list[PurePosixPath]:
    """Every path under runs/demo a journey reads (`demo_path`)."""
    words = (w for name in journeys() for argv in commands(name, programs=None) for w in argv)
    return [p for p in map(lambda w: demo_path(w, cfg), words) if p is not None]


def run_teacher_and_query(root: Path, cfg: DemoConfig, monkeypatch, capsys) -> str:
    """The teacher and query journeys as written, on a demo's folder `root` (made with `cfg`): the
    serve line as a real `sopd teacher serve` process on a free port, its curl lines, then the query
    line in this process. Returns the query's output."""
    import httpx

    from sopd import cli
    from teacher_server.serve import teacher_process

    def here(word: str) -> str:
        rel = demo_path(word, cfg)
        return str(root / rel) if rel is not None else word

    (serve,) = [a for a in commands("teacher") if a[:3] == ["sopd", "teacher", "serve"]]
    port = flag(serve, "--port", "8000")
    args = [here(w) for w in serve[3:]]
    args[args.index("--port") + 1] = "0"  # teacher_process reads the port it got from --port-file
    with teacher_process(here(flag(serve, "--model")), args=args, timeout=300) as url:
        for curl in commands("teacher", programs=("curl",)):
            (address,) = [w for w in curl if w.startswith(f"localhost:{port}/")]
            assert httpx.get(url + address.removeprefix(f"localhost:{port}"), timeout=10).status_code == 200, address
        (query,) = commands("query")
        argv = [here(w) for w in query[1:]]
        argv[argv.index("--teacher") + 1] = url
        monkeypatch.setattr("sys.argv", ["sopd"])
        capsys.readouterr()
        assert cli.main(argv) == 0
    return capsys.readouterr().out


def test_the_readme_walks_through_every_journey():
    assert set(journeys()) == JOURNEYS, sorted(journeys())
    assert all(commands(name, programs=None) for name in JOURNEYS)


@pytest.mark.parametrize("name", sorted(JOURNEYS - {"install", "compose"}))
def test_every_sopd_line_of_a_journey_parses_with_the_real_cli(name, monkeypatch):
    found = commands(name)
    assert found, name
    for argv in found:
        check_command(argv, monkeypatch)  # no old spelling either (test_deploy.parse_sopd)


def test_install_installs_the_project_and_runs_nothing_else(tmp_path):
    install = commands("install", programs=None)
    targets = [argv[1:] for argv in install if argv[0] == "make"]
    assert targets and ["sopd", "--version"] in install
    for target in targets:
        dry = subprocess.run(["make", "-n", *target, f"VENV={tmp_path / 'venv'}"], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert dry.returncode == 0, dry.stderr
        assert "pip install" in dry.stdout and "-e '.[dev]'" in dry.stdout, dry.stdout
        assert not re.search(r"-m pytest|sopd\.cli|benchmarks/", dry.stdout), dry.stdout  # no tests, demo or benchmarks


def test_each_path_a_journey_reads_is_written_before_it():
    """In README order: a path is read only after a command wrote it (`--out`, `--served-model-name`
    aside), or when `make demo` writes it; a checkpoint read from an earlier run is its last step."""
    written: dict[PurePosixPath, list[str]] = {}
    for name in ("install", "teacher", "query", "torchrun", "pool"):
        for argv in commands(name):
            argv = sopd_argv(argv)
            for f in READS:
                value = flag(argv, f)
                if value is None:
                    continue
                path = PurePosixPath(value)
                if path.is_relative_to(DEMO):
                    continue  # tests/test_demo.py: it exists after a quick demo
                run = next((r for r in written if path.is_relative_to(r)), None)
                assert run is not None, f"journey {name}: {shlex.join(argv)} reads {value}, which no earlier command writes"
                step = next((p for p in path.relative_to(run).parts if p.startswith("step_")), None)
                assert step is None or step == f"step_{int(flag(written[run], '--max-steps')):06d}", (name, value)
            if flag(argv, "--out"):
                written[PurePosixPath(flag(argv, "--out"))] = argv
    assert demo_paths(DemoConfig()), "the journeys use what make demo leaves"


def test_the_teacher_the_clients_and_the_pool_agree():
    (serve,) = [a for a in commands("teacher") if a[:3] == ["sopd", "teacher", "serve"]]
    url = f"http://127.0.0.1:{flag(serve, '--port', '8000')}"
    curls = [a for a in commands("teacher", programs=("curl",))]
    assert curls and all(any(w.startswith(f"localhost:{flag(serve, '--port')}/") for w in a) for a in curls)
    for name in ("teacher", "query", "torchrun"):  # the teacher block's own `sopd teacher info --wait-for` too
        clients = [sopd_argv(a) for a in commands(name) if flag(sopd_argv(a), "--teacher")]
        assert clients and all(flag(a, "--teacher") == url for a in clients), (name, clients)
    # the pool: one router; every replica connects to it, has its own id, device and HTTP port (or none)
    pool = commands("pool")
    (router,) = [a for a in pool if a[:2] == ["sopd", "router"]]
    endpoint = flag(router, "--listen")
    replicas = [a for a in pool if a[:3] == ["sopd", "teacher", "serve"]]
    assert len(replicas) == 2
    assert all(flag(r, "--zenoh-connect") == endpoint for r in replicas)
    assert len({flag(r, "--replica-id") for r in replicas}) == 2
    devices = [flag(r, "--device", "auto") for r in replicas]
    assert "auto" not in devices and (set(devices) == {"cpu"} or len(set(devices)) == 2), devices
    http = [flag(r, "--port", "8000") for r in replicas if "--no-http" not in r]
    assert len(set(http)) == len(http), http
    assert len({(flag(r, "--model"), flag(r, "--served-model-name")) for r in replicas}) == 1  # one pool: the same identity
    clients = [a for a in pool if flag(a, "--teacher")]
    assert clients and all(flag(a, "--teacher") == f"zenoh:{endpoint}" for a in clients)


def test_the_compose_journey_names_what_docker_compose_yml_has():
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = compose["services"]
    steps = commands("compose", programs=None)
    docker = [a[2:] for a in steps if a[:2] == ["docker", "compose"]]
    for d in docker:
        args = [w for w in d[1:] if not w.startswith("-")]
        if d[0] in ("up", "logs"):
            assert set(args) <= set(services), d
        elif d[0] == "cp":
            assert args[0].split(":")[0] in services, d
    # the data: copied into the folder the trainer mounts at /data, with the file its --data names
    student = services["student"]
    mounts = {parts[1]: parts[0] for parts in (compose_expand(m, {}).split(":") for m in student["volumes"])}  # target -> source
    cp = next(a for a in steps if a[0] == "cp")
    assert PurePosixPath(cp[-1].rstrip("/")) == PurePosixPath(mounts["/data"])
    data = compose_expand(student["command"][student["command"].index("--data") + 1], {})
    assert PurePosixPath(data).name in {PurePosixPath(s).name for s in cp[1:-1]}
    # the checkpoints: copied out from the trainer's --out, which is in its checkpoints volume
    out = compose_expand(student["command"][student["command"].index("--out") + 1], {})
    (copy,) = [d for d in docker if d[0] == "cp"]
    service, source = copy[1].split(":", 1)
    assert service == "student" and source == out and mounts.get("/checkpoints") == "checkpoints", (copy, out, mounts)
    assert "--resume" in student["command"] and student["command"][student["command"].index("--resume") + 1] == "auto"
    assert ["up", "-d", "student"] in docker  # resuming is starting it again

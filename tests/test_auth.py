"""The bearer token of the HTTP transport, on real servers: 401 on every endpoint but health
without the token or with a wrong one; the right one works for the sync and async clients,
`sopd teacher query` / `teacher info`, and a short real training run; the token is never logged."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from protocol.auth import TOKEN_ENV, TOKEN_FILE_ENV, TokenError, read_token
from protocol.client import AsyncTeacherClient, RetryPolicy, TeacherClient
from protocol.errors import ErrorCode, SopdError
from student_fixtures import data_dir, make_config, train_records  # noqa: F401 (fixtures)
from teacher_server.engine import EngineConfig
from teacher_server.serve import BackgroundServer, ServeConfig, teacher_process

TOKEN = "s3cret-token-0123456789"
MESSAGES = [{"role": "user", "content": "Where should the robot go?"}]
OPEN = {"/healthz", "/readyz"}


@pytest.fixture(scope="module")
def server(tiny_teacher):
    with BackgroundServer(ServeConfig(EngineConfig(model=str(tiny_teacher)), port=0, token=TOKEN)) as s:
        yield s


@pytest.fixture
def token_file(tmp_path) -> Path:
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")  # the newline `echo` leaves is stripped
    return path


def endpoints(server) -> list[tuple[str, str]]:
    """Every (method, path) the app serves, read from the app itself so a new route is covered."""
    from teacher_server.http import router  # the app's own routes (FastAPI >= 0.16x wraps included routers)

    out = []
    for route in [*server.app.routes, *router.routes]:
        for method in sorted(getattr(route, "methods", None) or ()):
            if method != "HEAD":
                out.append((method, route.path))
    assert ("POST", "/v1/score") in out and ("GET", "/metrics") in out and ("GET", "/docs") in out
    return out


def test_no_token_and_a_wrong_token_get_401_everywhere_but_health(server):
    for method, path in endpoints(server):
        for headers, challenge in (({}, 'Bearer realm="sopd"'), ({"authorization": "Bearer wrong"}, 'error="invalid_token"'),
                                   ({"authorization": f"Basic {TOKEN}"}, 'Bearer realm="sopd"')):
            r = httpx.request(method, server.url + path, headers=headers, json={})
            if path in OPEN:
                assert r.status_code == 200, (method, path, r.status_code)
                continue
            assert r.status_code == 401, (method, path, headers, r.status_code)
            assert r.headers["www-authenticate"].startswith("Bearer") and challenge in r.headers["www-authenticate"]
            error = r.json()["error"]
            assert set(error) == {"message", "type", "param", "code"}
            assert error["code"] == "unauthorized" and error["type"] == "authentication_error"
            assert TOKEN not in r.text
    # with the token the same requests reach the routes (200, or the route's own 4xx for an empty body)
    ok = {"authorization": f"Bearer {TOKEN}"}
    for method, path in endpoints(server):
        assert httpx.request(method, server.url + path, headers=ok, json={}).status_code != 401, (method, path)
    assert httpx.get(server.url + "/metrics", headers=ok).text.startswith("# HELP")


def test_openapi_requires_the_bearer_scheme_where_the_server_does(server):
    """Every operation the middleware guards declares the bearer scheme; health and readiness declare none."""
    spec = httpx.get(server.url + "/openapi.json", headers={"authorization": f"Bearer {TOKEN}"}).json()
    assert spec["components"]["securitySchemes"]["bearer"]["type"] == "http" and spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    required = {(m.upper(), path): op["security"] for path, ops in spec["paths"].items() for m, op in ops.items()}
    served = set(endpoints(server)) - {("GET", "/openapi.json"), ("GET", "/docs"), ("GET", "/docs/oauth2-redirect"), ("GET", "/redoc")}
    assert served <= set(required), served - set(required)
    for (method, path), security in required.items():
        assert security == ([] if path in OPEN else [{"bearer": []}]), (method, path, security)


def test_the_clients_send_the_token(server):
    with TeacherClient(server.url, token=TOKEN) as c:
        reply = c.score(MESSAGES, [[10, 20, 30]], top_k=4)
        assert reply.lengths == [3] and c.info().model == server.service.engine.name

    async def run():
        async with AsyncTeacherClient(server.url, token=TOKEN) as c:
            return await c.score(MESSAGES, [[10, 20, 30]], top_k=4)

    assert asyncio.run(run()).lengths == [3]
    # without it: raised at once (a 4xx is not retried), saying what to set
    with TeacherClient(server.url, retry=RetryPolicy(deadline_s=30)) as c, pytest.raises(SopdError) as e:
        c.info()
    assert e.value.code == ErrorCode.UNAUTHORIZED and e.value.status == 401 and "--teacher-token-file" in e.value.message
    with TeacherClient(server.url, token="wrong") as c, pytest.raises(SopdError, match="wrong"):
        c.score(MESSAGES, [[10, 20]])


def sopd(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in (TOKEN_ENV, TOKEN_FILE_ENV)}
    return subprocess.run([sys.executable, "-m", "sopd.cli", *args], capture_output=True, text=True, timeout=120, env={**clean, **(env or {})})


def test_query_and_info_commands_take_the_token_file_or_the_environment(server, token_file):
    query = ["teacher", "query", "--teacher", server.url, "--prompt", "hi", "--answer", "Move left.", "--json"]
    r = sopd(*query, "--teacher-token-file", str(token_file))
    assert r.returncode == 0, r.stderr
    assert len(json.loads(r.stdout)["tokens"]) > 0
    r = sopd(*query, env={TOKEN_ENV: TOKEN})
    assert r.returncode == 0, r.stderr
    r = sopd(*query)
    assert r.returncode == 2 and "bearer token" in r.stderr and TOKEN not in r.stderr
    r = sopd("teacher", "info", "--teacher", server.url, "--json", env={TOKEN_FILE_ENV: str(token_file)})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)[0]["answers"] is True


def test_read_token_precedence_and_errors(tmp_path, token_file, monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    monkeypatch.delenv(TOKEN_FILE_ENV, raising=False)
    assert read_token() is None
    monkeypatch.setenv(TOKEN_ENV, "from-env")
    assert read_token() == "from-env"
    other = tmp_path / "other"
    other.write_text("from-env-file")
    monkeypatch.setenv(TOKEN_FILE_ENV, str(other))
    assert read_token() == "from-env-file"  # a file wins over the variable
    assert read_token(token_file) == TOKEN  # the flag wins over both
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(TokenError, match="empty"):
        read_token(tmp_path / "empty")
    with pytest.raises(TokenError, match=str(tmp_path / "missing")):
        read_token(tmp_path / "missing")


@pytest.mark.slow
def test_serve_with_token_file_never_logs_it_and_a_trainer_attaches_with_it(tiny_teacher, tiny_student, data_dir, token_file, tmp_path):  # noqa: F811
    from student_worker.train import train

    log = tmp_path / "serve.log"
    with teacher_process(tiny_teacher, args=["--teacher-token-file", str(token_file), "--log-level", "info"], log=log, timeout=600) as url:
        assert httpx.get(url + "/v1/info").status_code == 401
        cfg = make_config(tiny_student, url, data_dir, tmp_path / "run", max_steps=2, teacher_token_file=str(token_file))
        assert train(cfg) == 0
        assert [r["step"] for r in train_records(tmp_path / "run")] == [1, 2]
        assert TOKEN not in (tmp_path / "run" / "metrics.jsonl").read_text()
        without = make_config(tiny_student, url, data_dir, tmp_path / "denied", max_steps=1, teacher_deadline=10.0)
        with pytest.raises(SopdError) as e:
            train(without)
        assert e.value.code == ErrorCode.UNAUTHORIZED
        from student_worker.train import main as train_cli  # the command line: a usage error, exit 2

        assert train_cli(["--model", str(tiny_student), "--teacher", url, "--data", str(data_dir / "train.jsonl"),
                          "--out", str(tmp_path / "cli"), "--max-steps", "1", "--teacher-deadline", "10",
                          "--no-progress"]) == 2
    text = log.read_text()
    assert "bearer token" in text and TOKEN not in text
    saved = [p.read_text() for p in (tmp_path / "run").rglob("config.yaml")]
    assert saved and all(str(token_file) in s and TOKEN not in s for s in saved)

"""Encrypted traffic: a teacher served over HTTPS (`--ssl-certfile/--ssl-keyfile`) that a trainer
reaches at https:// with `--ca-cert`, and, marked slow, a trainer that reaches its teacher through a
zenoh router on TLS configured by deploy/zenoh's worked example files; a bearer token is never sent
over plain HTTP to another machine unless the user allows it. The certificates (a private CA and a
server certificate for 127.0.0.1 it signed) are made at run time with `openssl`.
"""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import httpx
import pytest
from student_fixtures import data_dir, make_config, train_records  # noqa: F401 (fixtures)

from protocol.client import RetryPolicy, TeacherClient, TeacherUnavailable
from protocol.tls import InsecureTransport, check_token_transport
from sopd import cli
from teacher_server.engine import EngineConfig
from teacher_server.serve import BackgroundServer, ServeConfig, check_tls_files

REPO = Path(__file__).resolve().parents[1]
TOKEN = "tls-secret"


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> dict[str, Path]:
    """ca.pem (a private CA), cert.pem + key.pem (a server certificate for 127.0.0.1 and localhost)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("tls")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=sopd test CA",
        "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "key.pem", "-out", "server.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                               "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "cert.pem", "-days", "2",
        "-extfile", "ext.cnf")
    return {"ca": d / "ca.pem", "cert": d / "cert.pem", "key": d / "key.pem"}


@pytest.fixture(scope="module")
def https_teacher(tiny_teacher, certs):
    config = ServeConfig(EngineConfig(model=str(tiny_teacher)), port=0, token=TOKEN, ssl_certfile=str(certs["cert"]),
                         ssl_keyfile=str(certs["key"]))
    with BackgroundServer(config) as s:
        yield s


def test_a_token_never_goes_over_plain_http_to_another_machine_unless_allowed(monkeypatch, capsys):
    for address in ("http://10.0.0.5:8000", "http://127.0.0.1:8000,http://teacher.internal:8000"):
        with pytest.raises(InsecureTransport, match="--allow-insecure"):
            check_token_transport(address.split(","), TOKEN)
        check_token_transport(address.split(","), TOKEN, allow_insecure=True)
        check_token_transport(address.split(","), None)  # no token: nothing to leak
    check_token_transport(["http://127.0.0.1:8000", "http://localhost:8000", "http://[::1]:8000", "https://10.0.0.5:8000",
                           "zenoh:tcp/10.0.0.5:7447"], TOKEN)
    monkeypatch.setenv("SOPD_TEACHER_TOKEN", TOKEN)
    monkeypatch.setattr("sys.argv", ["sopd", "teacher", "info"])
    # refused before any connection is tried (10.255.255.1 is never reached: the command returns at once)
    t0 = time.monotonic()
    assert cli.main(["teacher", "info", "--teacher", "http://10.255.255.1:8000", "--timeout", "30"]) == 2
    assert time.monotonic() - t0 < 10 and "clear text" in capsys.readouterr().err


def test_a_https_teacher_is_reached_with_its_ca_and_refused_without(https_teacher, certs, monkeypatch):
    assert https_teacher.url.startswith("https://127.0.0.1:")
    with TeacherClient(https_teacher.url, token=TOKEN, ca_cert=str(certs["ca"])) as c:
        assert c.info().vocab_size > 0
        assert c.score([{"role": "user", "content": "hi"}], [[5, 6, 7]], top_k=4).lengths == [3]
    monkeypatch.delenv("SSL_CERT_FILE", raising=False)
    with TeacherClient(https_teacher.url, token=TOKEN, retry=RetryPolicy(deadline_s=0.5)) as c, pytest.raises(TeacherUnavailable) as e:
        c.info()  # the system store does not know the private CA
    assert "certificate" in str(e.value.last_error).lower()
    monkeypatch.setenv("SSL_CERT_FILE", str(certs["ca"]))  # ... the variable stands in for --ca-cert
    with TeacherClient(https_teacher.url, token=TOKEN) as c:
        assert c.info().vocab_size > 0
    with pytest.raises(httpx.TransportError):  # plain HTTP to the TLS port gets no answer
        httpx.get(https_teacher.url.replace("https://", "http://") + "/healthz", timeout=5)


def test_serve_refuses_half_a_tls_pair_or_a_key_that_does_not_fit(certs, tmp_path):
    assert "go together" in check_tls_files(str(certs["cert"]), None)
    assert check_tls_files(str(certs["cert"]), str(certs["key"])) is None
    other = tmp_path / "other.key"
    subprocess.run(["openssl", "genrsa", "-out", str(other), "2048"], check=True, capture_output=True)
    assert "--ssl-keyfile" in check_tls_files(str(certs["cert"]), str(other))


def test_a_trainer_trains_3_steps_against_a_https_teacher(https_teacher, certs, tiny_student, data_dir, tmp_path, monkeypatch):  # noqa: F811
    from student_worker.train import train

    monkeypatch.setenv("SOPD_TEACHER_TOKEN", TOKEN)
    monkeypatch.delenv("SSL_CERT_FILE", raising=False)
    out = tmp_path / "run"
    assert train(make_config(tiny_student, https_teacher.url, data_dir, out, max_steps=3, ca_cert=str(certs["ca"]))) == 0
    assert [r["step"] for r in train_records(out)] == [1, 2, 3]


def _json5(path: Path) -> dict:
    """deploy/zenoh's files: JSON5 with // comments, bare keys and trailing commas."""
    text = re.sub(r"^\s*//.*$", "", path.read_text(), flags=re.M)
    text = re.sub(r"(^\s*|[{,]\s*)([A-Za-z_]\w*)\s*:", r'\1"\2":', text, flags=re.M)
    return json.loads(re.sub(r",(\s*[}\]])", r"\1", text))


@pytest.mark.slow
def test_a_trainer_trains_3_steps_through_a_zenoh_router_on_tls(tiny_teacher, tiny_student, certs, data_dir, tmp_path, monkeypatch):  # noqa: F811
    """deploy/zenoh/router-tls.json5 and client-tls.json5.example as shipped, with their secret paths
    pointed at this test's certificate and a users file holding the example's user and password."""
    from protocol.zenoh_transport import Router, free_endpoint
    from student_worker.train import train
    from teacher_server.zenoh_server import ZenohReplica

    endpoint = free_endpoint().replace("tcp/", "tls/")
    router_cfg, client_cfg = _json5(REPO / "deploy/zenoh/router-tls.json5"), _json5(REPO / "deploy/zenoh/client-tls.json5.example")
    user = client_cfg["transport"]["auth"]["usrpwd"]
    (tmp_path / "users").write_text(f"{user['user']}:{user['password']}\n")
    router_cfg["listen"]["endpoints"] = [endpoint]
    router_cfg["transport"]["link"]["tls"].update(listen_certificate=str(certs["cert"]), listen_private_key=str(certs["key"]))
    router_cfg["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(tmp_path / "users")
    client_cfg["transport"]["link"]["tls"]["root_ca_certificate"] = str(certs["ca"])
    (tmp_path / "router.json5").write_text(json.dumps(router_cfg))
    (tmp_path / "client.json5").write_text(json.dumps(client_cfg))
    plain = tmp_path / "plain.json5"  # the same user, no CA: the router's certificate cannot be verified
    plain.write_text(json.dumps({"transport": {"auth": client_cfg["transport"]["auth"]}}))

    with Router([endpoint], config_file=str(tmp_path / "router.json5")), \
            BackgroundServer(ServeConfig(EngineConfig(model=str(tiny_teacher)), port=0)) as srv:
        replica = ZenohReplica(srv.service, mode="client", connect=[endpoint], config_file=str(tmp_path / "client.json5"), replica_id="tls")
        try:
            asyncio.run_coroutine_threadsafe(replica.run_when_ready(), srv.loop).result(30)
            with pytest.raises(ConnectionError, match="TLS"):
                TeacherClient(f"zenoh:{endpoint}", zenoh_config=str(plain))
            monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "client.json5"))  # what a trainer reads its zenoh config from
            out = tmp_path / "run"
            assert train(make_config(tiny_student, f"zenoh:{endpoint}", data_dir, out, max_steps=3)) == 0
        finally:
            replica.close()
    assert [r["step"] for r in train_records(out)] == [1, 2, 3]

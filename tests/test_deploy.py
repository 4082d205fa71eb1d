"""The deployment files, checked by reading them: every `sopd` (and `torchrun ... -m sopd.cli`)
command line in docker-compose.yml, the Dockerfiles, the Kubernetes manifests and the sbatch script
is extracted, its environment variables resolved the way compose / Kubernetes / the shell would,
and parsed by the real CLI parser (and torchrun's own); every YAML file parses; the Dockerfiles
pin their base image by tag, run as a non-root user, carry no secret, and the teacher's has a
HEALTHCHECK; the shipped zenoh router config enforces user/password on a real router.

Images cannot be built here (no container registry is reachable), so this is what can be checked.
"""

from __future__ import annotations

import json
import re
import shlex
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
K8S = sorted(p for p in (DEPLOY / "k8s").glob("*.yaml") if p.name != "kustomization.yaml")  # Kubernetes objects
DOCKERFILES = sorted(DEPLOY.glob("*.Dockerfile"))
SECRETISH = re.compile(r"(^|_)(TOKEN|PASSWORD|PASSWD|SECRET|API_KEY|PRIVATE_KEY|CREDENTIALS?)(_|$)", re.I)

# What the cluster provides at run time (SLURM variables, hostnames, loop variables, Kubernetes'
# downward API): sample values for the variables a file reads but does not define.
RUNTIME = {
    "HOME": "/home/alice", "SLURM_JOB_ID": "4242", "SLURM_JOB_NODELIST": "gpu[001-003]", "SLURM_SUBMIT_DIR": "/home/alice/sopd",
    "NODES": "gpu001 gpu002 gpu003", "ROUTER_HOST": "gpu001", "TEACHER_HOSTS": "gpu001", "STUDENT_HOSTS": "gpu002 gpu003",
    "STUDENT_HEAD": "gpu002", "host": "gpu001", "gpu": "3", "SECONDS": "0",
}
FIELD_REFS = {"metadata.name": "sopd-teacher-7d9f8-x2x4q", "metadata.annotations['batch.kubernetes.io/job-completion-index']": "1"}


# ---------------------------------------------------------------------------------------------
# Resolving variables and finding the commands
# ---------------------------------------------------------------------------------------------

SHELL_VAR = re.compile(r"\$\{(\w+)(?::?([-=])([^}]*))?\}|\$(\w+)")


def shell_expand(text: str, env: dict[str, str], strict: bool) -> str:
    """$VAR, ${VAR}, ${VAR:-default}, ${VAR:=default} and $((arithmetic)), as sh does them.
    strict: an unknown variable is an error (else it is left as it is)."""

    def var(m: re.Match) -> str:
        name = m.group(1) or m.group(4)
        if name in env:
            return env[name]
        if m.group(2):
            return shell_expand(m.group(3), env, strict)
        if strict:
            raise AssertionError(f"${name} is neither defined by the file nor a known run-time variable")
        return m.group(0)

    out = SHELL_VAR.sub(var, text)

    def arith(m: re.Match) -> str:
        expr = re.sub(r"\b([A-Za-z_]\w*)\b", lambda v: env.get(v.group(1), v.group(1)), m.group(1))
        if strict:
            assert re.fullmatch(r"[\d\s+*/()-]+", expr), f"cannot evaluate $(({m.group(1)}))"
        return str(eval(expr)) if re.fullmatch(r"[\d\s+*/()-]+", expr) else m.group(0)  # noqa: S307 - digits and operators only

    return re.sub(r"\$\(\(([^()]*)\)\)", arith, out)


def shell_commands(script: str, env: dict[str, str], programs: tuple[str, ...] | None = ("sopd", "torchrun")) -> list[list[str]]:
    """The simple commands of a shell script that run one of `programs` (default `sopd` or
    `torchrun`), from that word on; programs=None: every command. Variables are expanded;
    assignments (`: "${X:=d}"`, `X=...`, `export X=...`) update `env` in order."""
    lines = re.sub(r"\\\n", " ", script).splitlines()
    found = []
    for line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        for name, default in re.findall(r'^:\s+"\$\{(\w+):=([^}]*)\}"', line):
            env.setdefault(name, shell_expand(default, env, strict=True))
        m = re.match(r"^(?:export\s+)?(\w+)=(\S.*)$", line)
        if m and "$(" not in m.group(2).replace("$((", ""):
            for word in shlex.split(line.removeprefix("export ")):
                key, _, value = word.partition("=")
                env[key] = shell_expand(value, env, strict=True)
            continue
        line = re.sub(r"(?<![\w$-])\d+(?=>)", "", line)  # `2> /dev/null`: the descriptor is no argument
        # expand before splitting, as sh does: an unquoted empty variable vanishes, a quoted one stays one word
        line = shell_expand(line, env, strict=False)
        lex = shlex.shlex(line, posix=True, punctuation_chars=True)
        lex.whitespace_split = True
        tokens = list(lex)
        command: list[str] = []
        for i, tok in enumerate(tokens):
            if tok in (";", "&", "&&", "||", "|", "(", ")", ";;"):
                found.append(command)
                command = []
            elif tok in (">", ">>", "<", ">&"):
                command.append("\0redirect")
            elif command and command[-1] == "\0redirect":
                command.pop()  # the redirection's target
            else:
                command.append(tok)
        found.append(command)
    if programs is None:
        return [c for c in found if c]
    out = []
    for command in found:
        for start, word in enumerate(command):
            if word in programs:
                out.append(command[start:])
                break
    return out


def parse_sopd(argv: list[str], monkeypatch) -> object:
    """The real `sopd` parser on argv (through sys.argv: the CLI registers heavy subcommands
    only when sys.argv names them), with no old spelling of a flag (`DeprecatedAlias`); a student
    run's flags are also built into a TrainConfig."""
    from protocol.flags import DeprecatedAlias
    from sopd.cli import build_parser

    monkeypatch.setattr(sys, "argv", ["sopd", *argv])
    monkeypatch.setattr(DeprecatedAlias, "warned", set())
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:
        raise AssertionError(f"`sopd {shlex.join(argv)}` does not parse (exit {e.code})") from None
    assert not DeprecatedAlias.warned, f"`sopd {shlex.join(argv)}` uses the old spelling {sorted(DeprecatedAlias.warned)}"
    assert callable(args.func)
    if argv[:2] == ["student", "train"]:
        from student_worker.config import from_args

        cfg = from_args(args).validate()
        assert cfg.teacher and cfg.model and cfg.data and cfg.out
    return args


def check_command(argv: list[str], monkeypatch) -> tuple[str, object]:
    """`sopd ...` or `torchrun ... -m sopd.cli ...` -> (the sopd subcommand, its parsed args)."""
    assert not any("$" in a for a in argv), f"unresolved variable in {argv}"
    if argv[0] == "torchrun":
        from torch.distributed.run import get_args_parser

        run = get_args_parser().parse_args(argv[1:])
        assert run.module and run.training_script == "sopd.cli", argv
        argv = ["sopd", *run.training_script_args]
    assert argv[0] == "sopd", argv
    args = parse_sopd(argv[1:], monkeypatch)
    return " ".join(filter(None, (args.group, getattr(args, "cmd", None)))), args


def exec_form(command, env: dict[str, str], expand) -> list[list[str]]:
    """A container's command list: exec form (variables expanded by `expand`), or `sh -c SCRIPT`."""
    if isinstance(command, str):
        command = shlex.split(command)
    if command[:2] == ["sh", "-c"]:
        return shell_commands(command[2], dict(env))
    return [[expand(c) for c in command]]


# ---------------------------------------------------------------------------------------------
# Dockerfiles
# ---------------------------------------------------------------------------------------------


def dockerfile(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", "\n".join(line for line in path.read_text().splitlines() if not line.lstrip().startswith("#")))
    return [(m.group(1).upper(), m.group(2).strip()) for m in re.finditer(r"^\s*(\w+)\s+(.*)$", text, re.M)]


def dockerfile_env(instructions) -> dict[str, str]:
    env = {}
    for op, rest in instructions:
        if op in ("ENV", "ARG"):
            words = shlex.split(rest)
            if op == "ENV" and len(words) >= 2 and "=" not in words[0]:
                env[words[0]] = " ".join(words[1:])  # the legacy `ENV KEY value` form
                continue
            for w in words:
                key, _, value = w.partition("=")
                env[key] = value
    return env


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfiles_are_pinned_non_root_secret_free_and_their_commands_parse(path, monkeypatch):
    ins = dockerfile(path)
    ops = [op for op, _ in ins]
    assert ops[0] == "FROM" or ops[:2] == ["ARG", "FROM"]
    for op, rest in ins:
        if op == "FROM":
            image = rest.split()[0]
            name, _, tag = image.rpartition(":")
            assert name and tag and "/" not in tag and tag != "latest", f"FROM {image}: pin the base image by a tag"
    users = [rest for op, rest in ins if op == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0"), "the image must run as a non-root user"
    env = dockerfile_env(ins)
    for key, value in env.items():
        if SECRETISH.search(key) and not key.endswith("_FILE"):
            assert not value, f"{key} carries a secret-looking value in the image"
        assert not re.search(r"-----BEGIN|[0-9a-f]{32,}", value, re.I), f"{key}={value!r} looks like a secret"
    assert not any(op in ("COPY", "ADD") and "secret" in rest.lower() for op, rest in ins), "secrets are mounted, never copied in"
    assert env.get("HF_HOME") and any(op == "VOLUME" and env["HF_HOME"] in rest for op, rest in ins), "the model cache is a volume"
    cmd = json.loads(next(rest for op, rest in ins if op == "CMD"))
    commands = exec_form(cmd, env, lambda c: shell_expand(c, env, strict=True))
    assert commands
    for argv in commands:
        sub, args = check_command(argv, monkeypatch)
        if path.name.startswith("teacher"):
            assert sub == "teacher serve" and args.host == "0.0.0.0"
        else:
            assert sub == "student train"
    if path.name.startswith("teacher"):
        health = " ".join(rest for op, rest in ins if op == "HEALTHCHECK")
        assert "/healthz" in health, "the teacher image needs a HEALTHCHECK on /healthz"


# ---------------------------------------------------------------------------------------------
# docker-compose.yml
# ---------------------------------------------------------------------------------------------


def compose_expand(value: str, env: dict[str, str] | None = None) -> str:
    """compose's interpolation: every variable must carry a default (${NAME:-default}); `env` is
    the shell's environment (its values win over the defaults)."""

    def sub(m: re.Match) -> str:
        assert m.group(2) == "-", f"{m.group(0)}: give every compose variable a default, ${{NAME:-default}}"
        return (env or {}).get(m.group(1)) or m.group(3)

    return re.sub(r"\$\{(\w+):?(-)?([^}]*)\}", sub, value)


def test_compose_file_parses_and_its_commands_parse(monkeypatch):
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"router", "teacher-0", "teacher-1", "student"} <= set(services)
    seen = {}
    for name, svc in services.items():
        for argv in exec_form(svc["command"], svc.get("environment") or {}, compose_expand):
            seen[name] = check_command(argv, monkeypatch)
        for secret in svc.get("secrets", []):
            source = secret if isinstance(secret, str) else secret["source"]
            assert source in compose["secrets"], f"{name}: secret {source} is not declared"
    assert seen["router"][0] == "router"
    for name in ("teacher-0", "teacher-1"):
        sub, args = seen[name]
        assert sub == "teacher serve" and args.zenoh_connect == ["tcp/router:7447"] and args.zenoh_config.endswith(".json5")
        devices = services[name]["deploy"]["resources"]["reservations"]["devices"]
        assert devices[0]["capabilities"] == ["gpu"] and devices[0]["driver"] == "nvidia"
        assert "teacher_token" in services[name]["secrets"]
    assert seen["teacher-0"][1].replica_id != seen["teacher-1"][1].replica_id
    assert seen["student"][0] == "student train" and seen["student"][1].resume == "auto"  # a restart continues the run
    assert services["student"]["deploy"]["resources"]["reservations"]["devices"]
    assert {"models", "checkpoints"} <= set(compose["volumes"])
    assert all(Path(s["file"]).parts[0] == "secrets" for s in compose["secrets"].values())  # ./secrets/, ignored by git
    assert "/secrets/" in (REPO / ".gitignore").read_text().split()


# ---------------------------------------------------------------------------------------------
# Kubernetes
# ---------------------------------------------------------------------------------------------


def k8s_documents() -> list[dict]:
    docs = [d for path in K8S for d in yaml.safe_load_all(path.read_text()) if d]
    assert all({"apiVersion", "kind", "metadata"} <= set(d) for d in docs)
    return docs


def container_env(container: dict, configmaps: dict[str, dict]) -> dict[str, str]:
    env = {}
    for src in container.get("envFrom", []):
        env.update(configmaps[src["configMapRef"]["name"]])
    for e in container.get("env", []):
        if "value" in e:
            env[e["name"]] = e["value"]
        else:
            env[e["name"]] = FIELD_REFS[e["valueFrom"]["fieldRef"]["fieldPath"]]
    return env


def k8s_expand(value: str, env: dict[str, str]) -> str:
    def sub(m: re.Match) -> str:
        assert m.group(1) in env, f"$({m.group(1)}) is not in the container's env"
        return env[m.group(1)]

    return re.sub(r"\$\((\w+)\)", sub, value)


def test_kubernetes_manifests_parse_and_their_commands_parse(monkeypatch):
    docs = k8s_documents()
    by = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    configmaps = {d["metadata"]["name"]: d["data"] for d in docs if d["kind"] == "ConfigMap"}
    secrets_used = set()
    parsed = {}
    for d in docs:
        spec = d.get("spec", {}).get("template", {}).get("spec")
        if not spec:
            continue
        assert spec["securityContext"]["runAsNonRoot"] is True
        for v in spec.get("volumes", []):
            if "secret" in v:
                secrets_used.add(v["secret"]["secretName"])
        for c in spec["containers"]:
            env = container_env(c, configmaps)
            for argv in exec_form(c["command"] + c.get("args", []), env, lambda s, env=env: k8s_expand(s, env)):
                parsed[d["metadata"]["name"]] = (check_command(argv, monkeypatch), c)
    assert secrets_used == {"sopd-teacher-token", "sopd-zenoh", "sopd-hf-token"}
    (sub, args), teacher = parsed["sopd-teacher"]
    assert sub == "teacher serve" and args.teacher_token_file and args.zenoh_connect == ["tcp/sopd-router:7447"]
    assert teacher["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert teacher["readinessProbe"]["httpGet"]["path"] == "/readyz" and teacher["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert parsed["sopd-router"][0][0] == "router"
    (sub, args), trainer = parsed["sopd-student"]
    assert sub == "student train" and args.teacher == "zenoh:tcp/sopd-router:7447" and args.resume == "auto"
    job = by[("Job", "sopd-student")]
    assert job["spec"]["completionMode"] == "Indexed" and job["spec"]["completions"] == int(container_env(trainer, configmaps)["NNODES"])
    assert ("Service", "sopd-teacher") in by and ("Service", "sopd-router") in by
    # every Secret and key the manifests mount is one the README tells you to create
    readme = (DEPLOY / "README.md").read_text()
    for name in secrets_used:
        assert f"kubectl create secret generic {name}" in readme


# ---------------------------------------------------------------------------------------------
# SLURM
# ---------------------------------------------------------------------------------------------


def test_sbatch_script_commands_parse(monkeypatch):
    script = (DEPLOY / "slurm" / "sopd.sbatch").read_text()
    assert script.startswith("#!/bin/bash") and "#SBATCH --gpus-per-node" in script
    commands = [check_command(argv, monkeypatch) for argv in shell_commands(script, dict(RUNTIME))]
    subs = [sub for sub, _ in commands]
    assert subs == ["router", "teacher serve", "teacher info", "student train"], subs
    serve = commands[1][1]
    assert serve.zenoh_connect == ["tcp/gpu001:7447"] and serve.port == 8003 and serve.replica_id == "gpu001-gpu3"
    assert commands[3][1].teacher == "zenoh:tcp/gpu001:7447" and commands[3][1].resume == "auto"


# ---------------------------------------------------------------------------------------------
# The zenoh router config
# ---------------------------------------------------------------------------------------------


def test_the_shipped_router_config_refuses_a_wrong_password(tmp_path):
    from protocol.client import TeacherClient
    from protocol.zenoh_transport import Router, free_endpoint

    (tmp_path / "users").write_text("sopd:right-password\n")
    router = tmp_path / "router.json5"
    router.write_text((DEPLOY / "zenoh" / "router.json5").read_text().replace("/run/secrets/zenoh_users", str(tmp_path / "users")))
    example = (DEPLOY / "zenoh" / "client.json5.example").read_text()
    assert "CHANGE-ME" in example
    good, bad = tmp_path / "good.json5", tmp_path / "bad.json5"
    good.write_text(example.replace("CHANGE-ME", "right-password"))
    bad.write_text(example)
    endpoint = free_endpoint()
    with Router([endpoint], config_file=str(router)):
        with TeacherClient("zenoh:" + endpoint, zenoh_config=str(good)) as c:
            assert c.replicas() == []
        with pytest.raises(ConnectionError, match="authentication failed"):
            TeacherClient("zenoh:" + endpoint, zenoh_config=str(bad))

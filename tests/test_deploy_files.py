"""The deployment files checked for what would stop them on a real host or cluster, by reading
them and by running the parts that run without one: the README's secret commands (the modes they
leave), the torch version the code needs vs the images' tag and pyproject's range, the sbatch
script's readiness wait (with stub `srun` / `scontrol` / `sopd`), compose's GPU reservations,
ports and build context, and the Kubernetes manifests' security, rollout and scheduling fields.
tests/test_deploy.py parses the command lines; this file checks the rest.
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import signal
import stat
import subprocess
import time
from fnmatch import fnmatch
from pathlib import Path

import pytest
import yaml
from packaging.specifiers import SpecifierSet
from packaging.version import Version
from test_deploy import DEPLOY, DOCKERFILES, REPO, compose_expand, dockerfile, k8s_documents

CONTAINER_UID = CONTAINER_GID = 10001  # the images' user (useradd --uid 10001), Kubernetes' runAsUser
SBATCH = DEPLOY / "slurm" / "sopd.sbatch"
KUBECTL = shutil.which("kubectl")


def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def readme_block(heading: str, index: int = 0) -> str:
    """The `index`-th ```bash block under `## heading` of deploy/README.md."""
    text = (DEPLOY / "README.md").read_text()
    section = text.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)```", section, re.S)[index]


def readable_by(st: os.stat_result, uid: int, gid: int) -> bool:
    """Whether a process with this uid and gid (no other group) may read a file, as the kernel decides."""
    if st.st_uid == uid:
        return bool(st.st_mode & stat.S_IRUSR)
    if st.st_gid == gid:
        return bool(st.st_mode & stat.S_IRGRP)
    return bool(st.st_mode & stat.S_IROTH)


# ---------------------------------------------------------------------------------------------
# Secrets: the modes the README's commands leave
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def made_secrets(tmp_path_factory) -> Path:
    """The README's secret commands, run as written in a fresh checkout-like folder, under a strict umask."""
    root = tmp_path_factory.mktemp("checkout")
    (root / "deploy" / "zenoh").mkdir(parents=True)
    shutil.copy(DEPLOY / "zenoh" / "client.json5.example", root / "deploy" / "zenoh")
    subprocess.run(["bash", "-euo", "pipefail", "-c", "umask 077\n" + readme_block("Secrets")], cwd=root, check=True)
    return root


def test_compose_secrets_made_by_the_readme_are_readable_by_the_container_user(made_secrets):
    folder = made_secrets / "secrets"
    assert stat.S_IMODE(folder.stat().st_mode) & 0o077 == 0, "the secrets folder must keep other host users out"
    spec = compose()
    files = {name: s["file"] for name, s in spec["secrets"].items()}
    for name, file in files.items():
        st = (made_secrets / file).stat()
        # compose bind-mounts a file secret with the host's owner and mode: the container's uid must read it as it is
        assert readable_by(st, CONTAINER_UID, CONTAINER_GID), f"{file} (mode {stat.S_IMODE(st.st_mode):o}) is unreadable by uid {CONTAINER_UID}"
        assert not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH), f"{file} is writable by others"
    # the long form's uid/gid/mode are not implemented for file secrets (only swarm honours them): none may rely on them
    for svc in spec["services"].values():
        for ref in svc.get("secrets", []):
            assert isinstance(ref, str) or not {"uid", "gid", "mode"} & set(ref), f"{ref}: ignored by compose for file secrets"
    # the replicas' token file parses as the server reads it, and the client config carries the router's password
    from protocol.auth import read_token

    assert read_token(made_secrets / "secrets" / "teacher_token")
    password = (made_secrets / "secrets" / "zenoh_users").read_text().strip().split(":", 1)[1]
    assert password in (made_secrets / "secrets" / "zenoh_client.json5").read_text()


@pytest.mark.skipif(KUBECTL is None, reason="kubectl is not installed")
def test_readme_kubectl_secrets_are_the_ones_the_manifests_mount(made_secrets):
    created = {}
    for line in readme_block("Secrets", 1).splitlines():
        argv = line.split("#")[0].split()
        if not argv:
            continue
        assert argv[:4] == ["kubectl", "create", "secret", "generic"], line
        out = subprocess.run([*argv, "--dry-run=client", "-o", "yaml"], cwd=made_secrets, check=True, capture_output=True, text=True)
        secret = yaml.safe_load(out.stdout)
        created[secret["metadata"]["name"]] = set(secret["data"])
    mounted = {}
    for d in k8s_documents():
        spec = d.get("spec", {}).get("template", {}).get("spec") or (d["spec"] if d["kind"] == "Pod" else {})
        for v in spec.get("volumes", []):
            if "secret" in v:
                mounted.setdefault(v["secret"]["secretName"], set()).update(i["key"] for i in v["secret"]["items"])
    assert set(mounted) == set(created)
    for name, keys in mounted.items():
        assert keys <= created[name], f"{name}: the manifests mount {keys}, the README creates {created[name]}"


# ---------------------------------------------------------------------------------------------
# torch: what the code needs, what pyproject allows, what the images ship
# ---------------------------------------------------------------------------------------------

# (module, name) the code imports -> the first torch release that has it there.
TORCH_NEEDS = {("torch.distributed.fsdp", "fully_shard"): Version("2.6")}


def torch_floor_of_the_code() -> Version:
    found = []
    for package in ("protocol", "models", "task", "teacher_server", "student_worker", "sopd"):
        for path in (REPO / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module:
                    found += [TORCH_NEEDS[(node.module, a.name)] for a in node.names if (node.module, a.name) in TORCH_NEEDS]
    assert found, "the code no longer imports what TORCH_NEEDS lists: update the table (and the floor)"
    return max(found)


def test_the_images_torch_and_pyprojects_range_meet_what_the_code_needs():
    import tomllib

    import torch.distributed.fsdp

    need = torch_floor_of_the_code()
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    spec = SpecifierSet(next(d for d in deps if re.match(r"torch\b", d)).removeprefix("torch"))
    floors = [Version(s.version) for s in spec if s.operator == ">="]
    assert floors and min(floors) >= need, f"pyproject allows torch {spec}, the code needs >= {need}"
    tags = set()
    for path in DOCKERFILES:
        image = next(rest.split()[0] for op, rest in dockerfile(path) if op == "FROM")
        name, _, tag = image.partition(":")
        assert name == "pytorch/pytorch", image
        tags.add(tag)
        version = Version(tag.split("-")[0])
        assert version >= need and version in spec, f"{path.name}: torch {version} vs the code's >= {need} and pyproject's {spec}"
    assert len(tags) == 1, f"the images should share one base: {tags}"
    assert Version(torch.__version__.split("+")[0]) in spec  # what the tests run
    assert callable(torch.distributed.fsdp.fully_shard)


# ---------------------------------------------------------------------------------------------
# SLURM: the readiness wait and the stop order, run with stub commands
# ---------------------------------------------------------------------------------------------

STUB_SRUN = """#!/bin/bash
role=router
for a in "$@"; do case "$a" in serve) role=teacher ;; torchrun) role=students ;; esac; done
if [ "$role" = teacher ] && [ -n "${STUB_TEACHER_EXIT:-}" ]; then exit "$STUB_TEACHER_EXIT"; fi
trap 'echo "$role TERM" >> "$STUB_LOG"; exit 143' TERM
echo "$role started" >> "$STUB_LOG"
while true; do sleep 0.1; done
"""


def run_sbatch(tmp_path: Path, **env: str) -> subprocess.Popen:
    stubs = tmp_path / "bin"
    stubs.mkdir()
    (stubs / "srun").write_text(STUB_SRUN)
    (stubs / "scontrol").write_text("#!/bin/bash\nprintf 'gpu001\\ngpu002\\ngpu003\\n'\n")
    # `sopd teacher info --json`: the replicas listed in $STUB_REPLICAS, or not reachable yet
    (stubs / "sopd").write_text('#!/bin/bash\n[ -n "${STUB_REPLICAS:-}" ] || exit 1\necho "$STUB_REPLICAS"\n')
    for f in stubs.iterdir():
        f.chmod(0o755)
    full = {
        "PATH": f"{stubs}:{os.environ['PATH']}", "HOME": str(tmp_path), "SLURM_JOB_ID": "4242",
        "SLURM_JOB_NODELIST": "gpu[001-003]", "SLURM_SUBMIT_DIR": str(REPO), "OUT": str(tmp_path / "out"),
        "SECRETS": str(tmp_path / "secrets"), "GPUS_PER_NODE": "2", "READY_POLL": "0.1", "STOP_TIMEOUT": "5",
        "STUB_LOG": str(tmp_path / "log"), **env,
    }
    return subprocess.Popen(["bash", str(SBATCH)], env=full, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def finish(proc: subprocess.Popen, timeout: float = 30) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("the sbatch script did not end in time") from None
    return proc.returncode, err


def test_sbatch_readiness_wait_has_a_finite_deadline_within_the_job_time():
    script = SBATCH.read_text()
    timeout = int(re.search(r'^: "\$\{READY_TIMEOUT:=(\d+)\}"', script, re.M).group(1))
    h, m, s = map(int, re.search(r"^#SBATCH --time=(\d+):(\d+):(\d+)", script, re.M).groups())
    assert 0 < timeout < h * 3600 + m * 60 + s
    loop = script.split("\nuntil sopd teacher info", 1)[1].split("\ndone\n", 1)[0]
    assert '"$SECONDS" -ge "$DEADLINE"' in loop and "kill -0" in loop and "exit 1" in loop


def test_sbatch_gives_up_at_its_deadline_and_stops_the_services(tmp_path):
    start = time.monotonic()
    rc, err = finish(run_sbatch(tmp_path, READY_TIMEOUT="1"))
    assert rc == 1 and "were ready after 1s" in err, err
    assert time.monotonic() - start < 20
    log = (tmp_path / "log").read_text().splitlines()
    assert log.count("teacher TERM") == 2 and "router TERM" in log and not any(line.startswith("students") for line in log)


def test_sbatch_gives_up_at_once_when_a_replica_step_dies(tmp_path):
    start = time.monotonic()
    rc, err = finish(run_sbatch(tmp_path, READY_TIMEOUT="600", STUB_TEACHER_EXIT="3"))
    assert rc == 1 and "exited before all 2 replicas were ready" in err, err
    assert time.monotonic() - start < 20


def test_sbatch_sigterm_reaches_the_students_before_the_services(tmp_path):
    proc = run_sbatch(tmp_path, READY_TIMEOUT="60", STUB_REPLICAS="[{}, {}]")
    log = tmp_path / "log"
    deadline = time.monotonic() + 20
    while "students started" not in (log.read_text() if log.exists() else ""):
        assert time.monotonic() < deadline and proc.poll() is None, finish(proc)
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    rc, err = finish(proc)
    assert rc == 143, err
    lines = log.read_text().splitlines()
    terms = [line for line in lines if line.endswith("TERM")]
    assert terms[0] == "students TERM" and sorted(terms[1:]) == ["router TERM", "teacher TERM", "teacher TERM"], lines


# ---------------------------------------------------------------------------------------------
# docker compose: GPUs, ports, weights folder, build context, HF token
# ---------------------------------------------------------------------------------------------


def device_ids(svc: dict, env: dict[str, str]) -> list[str]:
    devices = svc["deploy"]["resources"]["reservations"]["devices"]
    return [i for d in devices for did in d["device_ids"] for i in compose_expand(did, env).split(",")]


def compose_examples() -> list[dict[str, str]]:
    """The variable settings the compose file's header shows (`A=x B=y docker compose up`), and none."""
    header = (REPO / "docker-compose.yml").read_text().split("\nname:", 1)[0]
    examples = [dict(re.findall(r"(\w+)=(\S+)", line.split("docker compose")[0])) for line in header.splitlines() if "docker compose up" in line]
    return [{}] + [e for e in examples if e]


@pytest.mark.parametrize("env", compose_examples(), ids=lambda e: " ".join(f"{k}={v}" for k, v in e.items()) or "defaults")
def test_compose_student_ranks_match_its_reserved_gpus_and_no_gpu_is_shared(env):
    from torch.distributed.run import get_args_parser

    services = compose()["services"]
    student = services["student"]
    run = get_args_parser().parse_args([compose_expand(a, env) for a in student["command"][1:]])
    ids = device_ids(student, env)
    # `gpu`: one rank per visible device, i.e. per reserved id; a number must equal their count
    assert run.nproc_per_node == "gpu" or int(run.nproc_per_node) == len(ids), (run.nproc_per_node, ids)
    taken = [i for name in ("teacher-0", "teacher-1") for i in device_ids(services[name], env)] + ids
    assert len(taken) == len(set(taken)), f"a GPU is reserved twice: {taken}"


def test_compose_publishes_on_loopback_by_default():
    for name, svc in compose()["services"].items():
        for port in svc.get("ports", []):
            parts = compose_expand(port).split(":")
            assert len(parts) == 3 and parts[0] == "127.0.0.1", f"{name}: {port} is published on every interface"


def test_compose_local_weights_folder_is_not_a_package_and_stays_out_of_images():
    import tomllib

    packages = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    ignored = dockerignore()
    for name, svc in compose()["services"].items():
        for volume in svc.get("volumes", []):
            source, target = compose_expand(volume).split(":")[:2]
            if target != "/models":
                continue
            folder = Path(source).parts[-1]
            assert not (REPO / folder / "__init__.py").exists() and not any(fnmatch(folder, p) for p in packages), \
                f"{name}: {source} is a Python package, not a weights folder"
            assert excluded(folder, ignored), f"{source} would be sent to the image build"


def dockerignore() -> list[str]:
    return [line.strip() for line in (REPO / ".dockerignore").read_text().splitlines() if line.strip() and not line.startswith("#")]


def excluded(path: str, patterns: list[str]) -> bool:
    """Whether .dockerignore keeps `path` (relative to the context) out: a pattern matches it or a parent.
    (No `!` exceptions are used in the file; `**/` matches at any depth.)"""
    parts = Path(path).parts
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    return any(fnmatch(p, pat) or fnmatch(p, pat.removeprefix("**/")) or (pat.startswith("**/") and fnmatch(Path(p).name, pat[3:]))
               for pat in patterns for p in prefixes)


def test_dockerignore_keeps_private_and_large_things_out_but_not_what_the_images_copy():
    patterns = dockerignore()
    assert not any(p.startswith("!") for p in patterns)  # excluded() does not handle exceptions
    for path in (".git", ".venv/bin/python", "secrets/teacher_token", "runs/demo/metrics.jsonl", "data/train.jsonl",
                 "weights/teacher/model.safetensors", "models/oops/model.safetensors", "student_worker/__pycache__/x.pyc"):
        assert excluded(path, patterns), f"{path} would be in the build context"
    for path in DOCKERFILES:
        for op, rest in dockerfile(path):
            if op in ("COPY", "ADD") and not rest.startswith("--from"):
                for source in rest.split()[:-1]:
                    assert not excluded(source, patterns), f"{path.name} copies {source}, which .dockerignore excludes"
                    assert (REPO / source).exists(), source


def test_compose_hf_token_is_a_mounted_secret_wherever_weights_are_downloaded():
    spec = compose()
    downloaders = [name for name, svc in spec["services"].items() if any(str(v).startswith("models:") for v in svc.get("volumes", []))]
    assert set(downloaders) == {"teacher-0", "teacher-1", "student"}
    for name in downloaders:
        svc = spec["services"][name]
        path = svc["environment"]["HF_TOKEN_PATH"]
        mounted = {f"/run/secrets/{r if isinstance(r, str) else r.get('target', r['source'])}" for r in svc["secrets"]}
        assert path in mounted, f"{name}: HF_TOKEN_PATH={path} is not one of its secrets"
        assert "HF_TOKEN" not in svc["environment"], f"{name}: the token itself in the environment"
    for path in DOCKERFILES:
        assert not re.search(r"\bHF_TOKEN\b", " ".join(rest for op, rest in dockerfile(path) if op in ("ENV", "ARG"))), path.name


# ---------------------------------------------------------------------------------------------
# Kubernetes
# ---------------------------------------------------------------------------------------------


def pod_specs() -> dict[str, dict]:
    out = {}
    for d in k8s_documents():
        if d["kind"] == "Pod":
            out[d["metadata"]["name"]] = d["spec"]
        elif d.get("spec", {}).get("template"):
            out[d["metadata"]["name"]] = d["spec"]["template"]["spec"]
    return out


def test_every_pod_meets_the_restricted_pod_security_standard():
    specs = pod_specs()
    assert {"sopd-router", "sopd-teacher", "sopd-student", "sopd-data-loader"} <= set(specs)
    for name, spec in specs.items():
        pod = spec["securityContext"]
        assert pod["runAsNonRoot"] is True and pod["runAsUser"] != 0, name
        assert not spec.get("hostNetwork") and not spec.get("hostPID") and not spec.get("hostIPC"), name
        assert not any("hostPath" in v for v in spec.get("volumes", [])), name
        for c in spec["containers"] + spec.get("initContainers", []):
            sc = c["securityContext"]
            seccomp = sc.get("seccompProfile", pod.get("seccompProfile", {}))
            assert seccomp.get("type") == "RuntimeDefault", f"{name}/{c['name']}: no RuntimeDefault seccomp profile"
            assert sc["allowPrivilegeEscalation"] is False and sc["capabilities"]["drop"] == ["ALL"], f"{name}/{c['name']}"
            assert not sc.get("privileged") and not sc.get("capabilities", {}).get("add"), f"{name}/{c['name']}"


def test_every_claim_used_is_defined_and_the_data_claim_explained():
    docs = k8s_documents()
    defined = {d["metadata"]["name"] for d in docs if d["kind"] == "PersistentVolumeClaim"}
    used = {v["persistentVolumeClaim"]["claimName"] for spec in pod_specs().values() for v in spec.get("volumes", []) if "persistentVolumeClaim" in v}
    assert "sopd-data" in used and used <= defined, f"claims used but never defined: {used - defined}"
    readme = (DEPLOY / "README.md").read_text()
    assert "sopd-data" in readme and "kubectl cp data/. sopd-data-loader:/data" in readme


def test_teacher_rollout_needs_no_spare_gpu_survives_a_first_download_and_has_a_disruption_budget():
    by = {(d["kind"], d["metadata"]["name"]): d for d in k8s_documents()}
    teacher = by[("Deployment", "sopd-teacher")]["spec"]
    rolling = teacher["strategy"]["rollingUpdate"]
    assert teacher["strategy"]["type"] == "RollingUpdate" and rolling["maxSurge"] == 0 and rolling["maxUnavailable"] == 1
    # ~17.5 GB of bf16 weights (docs/DEPLOY.md) at a modest 10 MB/s, plus loading
    assert teacher["progressDeadlineSeconds"] >= 17.5e9 / 10e6
    pdb = by[("PodDisruptionBudget", "sopd-teacher")]["spec"]
    assert pdb["selector"]["matchLabels"] == teacher["selector"]["matchLabels"]
    budget = pdb.get("maxUnavailable", teacher["replicas"] - pdb.get("minAvailable", teacher["replicas"]))
    assert 0 < budget < teacher["replicas"]
    router = by[("Deployment", "sopd-router")]["spec"]
    assert router["replicas"] == 1 and router["strategy"] == {"type": "Recreate"}


def test_gpu_pods_are_scheduled_on_gpu_nodes():
    for name, spec in pod_specs().items():
        gpus = [c for c in spec["containers"] if "nvidia.com/gpu" in c.get("resources", {}).get("limits", {})]
        if not gpus:
            continue
        assert spec.get("nodeSelector"), f"{name}: no nodeSelector for GPU nodes"
        assert any(t["key"] == "nvidia.com/gpu" and t["effect"] == "NoSchedule" for t in spec.get("tolerations", [])), name


def test_kustomization_covers_the_manifests_and_sets_every_image():
    kust = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    one_off = {"data-loader.yaml"}
    files = {p.name for p in (DEPLOY / "k8s").glob("*.yaml")} - {"kustomization.yaml"} - one_off
    assert set(kust["resources"]) == files
    images = {c["image"].split(":")[0] for name, spec in pod_specs().items() if name != "sopd-data-loader" for c in spec["containers"]}
    assert {i["name"] for i in kust["images"]} == images
    job = next(d for d in k8s_documents() if d["kind"] == "Job")
    assert job["spec"]["suspend"] is True  # created with the rest, started when the data and the replicas are there
    assert "kubectl patch job sopd-student --type=merge -p '{\"spec\":{\"suspend\":false}}'" in (DEPLOY / "README.md").read_text()
    if KUBECTL:  # the real kustomize (built into kubectl), offline
        out = subprocess.run([KUBECTL, "kustomize", str(DEPLOY / "k8s")], check=True, capture_output=True, text=True).stdout
        rendered = {c["image"] for d in yaml.safe_load_all(out) if d and d.get("spec", {}).get("template")
                    for c in d["spec"]["template"]["spec"]["containers"]}
        wanted = {f"{i['newName']}:{i['newTag']}" for i in kust["images"]}
        assert rendered == wanted, rendered

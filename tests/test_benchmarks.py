"""Benchmarks that cannot rot: every script in benchmarks/ is started here, so an import or a flag
that changes under it fails the suite, not the next person who runs it.

- `--help` of every script, in this process (`runpy` as `__main__`): its module-level imports and
  its argument parser, a fraction of a second each once torch is loaded;
- a smoke run of every script with a command line of its own at its smallest size (`SMOKE`: few
  records, steps and tokens, the xs models, one thread), each in its own interpreter in a fresh
  folder under tmp_path (models, work folders, written files and TMPDIR all there; servers on
  127.0.0.1, port 0), marked slow (`make test-slow`); not a timing: it must exit 0 and print its
  table's SUMMARY line (or its table). The two transfer studies run on `sopd demo --quick`'s
  data and models (`--quick`).
"""

from __future__ import annotations

import contextlib
import os
import runpy
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.name for p in (ROOT / "benchmarks").glob("*.py"))
LIBRARIES = {"transfer_parts.py"}  # imported by the others, no command line of its own


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_benchmark_imports_and_parses_its_flags(script, monkeypatch, capsys):
    path = ROOT / "benchmarks" / script
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    monkeypatch.setattr(sys, "path", [str(ROOT / "benchmarks"), *sys.path])
    if script in LIBRARIES:
        runpy.run_path(str(path), run_name="benchmark_library")
        return
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(path), run_name="__main__")
    assert exit_.value.code == 0
    assert "--" in capsys.readouterr().out  # the usage, with its flags


# The smallest size of each benchmark: (script, arguments, a line its output must hold). Relative
# paths are under the test's tmp_path (the working directory). Seconds each, measured on 2 cores
# shared with other work (load average 3-4), most of it imports and process starts: wire_size 38
# (it builds the 151,936-row real-vocabulary xs teacher), serving_overhead 18, label_throughput 21,
# student_fps 27, hostile_input 18, zenoh_vs_http 42 (2 replica processes), compare_methods 65-81
# (the demo's --quick stages), reliability 110-145 (5 replica starts, a training run, a SIGKILL and
# restart; its must-hold lines decide its exit status), corridor_probe 115-126 (6 `sopd` processes:
# 2 model builds, 3 trainings, a served teacher), transfer_remedies ~150 and diagnose_transfer ~100
# (load average 3.6; on `sopd demo --quick`'s data and models, `--quick`).
SMOKE = [
    ("step_time.py", ["--size", "xs", "--rounds", "1", "--steps", "1", "--warmup", "0", "--batch-size", "2", "--samples", "1",
                      "--max-new-tokens", "4", "--records", "2", "--threads", "1", "--cache-dir", "tmp"], "SUMMARY step_time"),
    ("divergence_memory.py", ["--positions", "32", "--vocab", "256", "--k", "4", "--chunk-size", "16"], "|"),
    ("vs_trl.py", ["--rounds", "1", "--steps", "1", "--warmup", "1", "--prompts", "4", "--batch-size", "2", "--max-new-tokens", "4",
                   "--threads", "1"], "SUMMARY vs_trl"),
    ("vs_trl.py", ["--rounds", "1", "--steps", "1", "--warmup", "1", "--prompts", "4", "--batch-size", "2", "--max-new-tokens", "4",
                   "--placement", "split", "--sides", "trl", "http-async"], "placement split: TRL and sopd's trainer on core 0"),
    ("wire_size.py", ["--top-k", "1", "--answers", "1", "--answer-len", "4", "--full-positions", "2", "--cache-dir", "models"],
     "SUMMARY wire_size: binary marginal"),
    ("serving_overhead.py", ["--repeats", "1", "--warmup", "0", "--top-k", "4", "--answers", "1", "--answer-len", "4", "--image-size", "32",
                             "--size", "xs", "--threads", "1", "--cache-dir", "models"], "SUMMARY serving_overhead: HTTP/in-process"),
    ("label_throughput.py", ["--n", "2", "--workers", "1", "2", "--max-new-tokens", "4", "--threads", "1", "--cache-dir", "models"],
     "same labels: True"),
    ("teacher_store.py", ["--records", "4", "--steps", "1", "--warmup", "1", "--rounds", "1", "--batch-size", "2", "--samples", "1",
                          "--max-new-tokens", "4", "--ks", "4", "--cache-dir", "models"], "losses agree: True"),
    ("student_fps.py", ["--size", "xs", "--image-size", "56", "--requests", "1", "--concurrency", "1", "2", "--max-new-tokens", "2",
                        "--threads", "1", "--cache-dir", "models", "--write", "fps.md"], "SUMMARY student_fps batch1_fps="),
    ("hostile_input.py", ["--n", "26", "--zenoh", "13", "--workers", "2"], "SUMMARY hostile inputs: 26 over HTTP"),
    ("zenoh_vs_http.py", ["--repeats", "1", "--warmup", "0", "--answers", "1", "--answer-len", "4", "--top-k", "4", "--size", "xs",
                          "--requests", "2", "--clients", "1", "--replicas", "2", "--cache-dir", "models"], "SUMMARY zenoh/http typical"),
    ("reliability.py", ["--clients", "8", "--seconds", "2", "--warmup", "1", "--max-queue", "1", "--kills", "1", "--hostile", "13",
                        "--hostile-zenoh", "13", "--det-clients", "2", "--det-seconds", "2", "--hang-seconds", "5", "--cache-dir", "models", "--write", "reliability.md"],
     "--deterministic answers "),
    ("transfer_remedies.py", ["--quick", "--work", "work", "--rows", "^(sft-lr1e-3-375|sopd-batchdraw-mixed1-f0.25-lr3e-3-375)$",
                              "--seeds", "0", "--max-steps", "1", "--eval-records", "2"], "| SOPD, a quarter of the steps on-policy"),
    ("diagnose_transfer.py", ["--quick", "--work", "work", "--sections", "labels,privileged", "--labels", "4", "--label-steps", "1",
                              "--privileged-records", "2", "--eval-records", "2"], "#### OPSD's teacher prompt"),
    ("corridor_probe.py", ["--work", "work", "--seeds", "0", "--row", "sopd=--method sopd --lr 1e-3", "--teacher-steps", "1",
                           "--warm-steps", "1", "--steps", "1", "--eval-records", "2"], "SUMMARY corridor probe, 1 seeds"),
    ("compare_methods.py", ["--quick", "--work", "work", "--rows", "^--method sopd$", "--seeds", "0", "--jobs", "1", "--eval-records", "2",
                            "--steps", "1", "--write", "results.md", "--fresh-test", "work/data/synth/test.jsonl"], "SUMMARY 1 rows x 1 seeds"),
]


def _run_in_own_group(cmd: list[str], *, cwd: Path, env: dict, timeout: float) -> subprocess.CompletedProcess:
    """`subprocess.run` in a session of its own, whose every process is killed once the script has
    exited or timed out: a script that starts `sopd teacher serve` or trainers leaves no orphan
    behind (subprocess.run would kill the script only). Output goes to files, not pipes, so a
    child still holding them open does not keep the test waiting."""
    with open(cwd / "stdout.txt", "w+") as out, open(cwd / "stderr.txt", "w+") as err:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=err, text=True, start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # the script, if it ran past, and what it left running
            proc.wait()
        out.seek(0), err.seek(0)
        stdout, stderr = out.read(), err.read()
    if proc.returncode == -signal.SIGKILL:
        pytest.fail(f"{Path(cmd[1]).name} ran past {timeout:.0f} s; its output's tail:\n{(stdout + stderr)[-3000:]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)


@pytest.mark.slow
@pytest.mark.timeout(600)  # the subprocess's own bound: a smoke run of ~2 min took over 300 s on loaded cores
@pytest.mark.parametrize("script,args,expect", SMOKE, ids=[s for s, _, _ in SMOKE])
def test_benchmark_smoke_run_at_its_smallest_size(script, args, expect, tmp_path):
    if script == "vs_trl.py":
        pytest.importorskip("trl", reason="vs_trl.py needs the bench extra (pip install -e '.[bench]')")
    (tmp_path / "tmp").mkdir()  # tempfile's folders (`--cache-dir tmp`, work folders) under tmp_path too
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false", "HF_HUB_OFFLINE": "1", "TMPDIR": str(tmp_path / "tmp")}
    proc = _run_in_own_group([sys.executable, str(ROOT / "benchmarks" / script), *args], cwd=tmp_path, env=env,
                             timeout=570)
    # reliability.py exits 1 when one of its must-hold lines fails; at smoke size on loaded cores
    # its timing lines (refusals, memory) can, and that is its verdict, not rot: the smoke run
    # asks that it ran to its summary
    held_failed = script == "reliability.py" and proc.returncode == 1 and "a must-hold line failed" in proc.stderr
    assert proc.returncode == 0 or held_failed, (proc.stdout + proc.stderr)[-4000:]
    assert expect in proc.stdout, proc.stdout[-2000:]


def test_vs_trl_reads_the_served_teacher_as_the_first_measured_step_begins(tmp_path, monkeypatch):
    """vs_trl charges a served teacher's CPU from the end of the job's warm-up steps on:
    `probe_at_step` calls its probe once metrics.jsonl holds that many train rows, not before,
    and counts no other kind of row."""
    import json
    import threading
    import time

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import vs_trl

    metrics = tmp_path / "metrics.jsonl"
    seen = lambda: sum(json.loads(line)["kind"] == "train" for line in metrics.read_text().splitlines())  # noqa: E731
    with vs_trl.probe_at_step(metrics, 2, seen) as got:
        with metrics.open("a", buffering=1) as fh:
            for row in ({"kind": "train", "step": 1}, {"kind": "eval", "step": 1}):
                fh.write(json.dumps(row) + "\n")
            time.sleep(0.2)
            assert got == []  # one train row of two: the warm-up is not over
            fh.write(json.dumps({"kind": "train", "step": 2}) + "\n")
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                time.sleep(0.01)
            fh.write(json.dumps({"kind": "train", "step": 3}) + "\n")
    assert got == [2]
    assert not any(t.name == "probe-at-step" for t in threading.enumerate())

    with pytest.raises(RuntimeError, match="ended before its step 5"):
        with vs_trl.probe_at_step(tmp_path / "never.jsonl", 4, lambda: 0.0):
            pass

"""Benchmarks that cannot rot: every script in benchmarks/ is started here, so an import or a flag
that changes under it fails the suite, not the next person who runs it.

- `--help` of every script, in this process (`runpy` as `__main__`): its module-level imports and
  its argument parser, a fraction of a second each once torch is loaded;
- a smoke run of the cheap ones at their smallest size, each in its own interpreter (marked slow:
  `make test-slow`); not a timing. The scripts that train for hours (the transfer and method
  comparisons, the corridor probe) get `--help` only.
"""

from __future__ import annotations

import os
import runpy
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


# The smallest size of each cheap benchmark: (script, arguments, a line its output must hold).
# Only the runs seen to pass here; wire_size.py (it builds a real-vocabulary teacher, minutes),
# serving_overhead.py, label_throughput.py, student_fps.py and hostile_input.py get `--help` only
# until their smallest runs are timed on cores that are not shared (they ran past 300 s under a load
# average of 12, each in its torch import).
SMOKE = [
    ("step_time.py", ["--size", "xs", "--rounds", "1", "--steps", "1", "--warmup", "0", "--batch-size", "2", "--samples", "1",
                      "--max-new-tokens", "4", "--records", "2", "--threads", "1", "--cache-dir", "tmp"], "SUMMARY step_time"),
    ("divergence_memory.py", ["--positions", "32", "--vocab", "256", "--k", "4", "--chunk-size", "16"], "|"),
    ("vs_trl.py", ["--rounds", "1", "--steps", "1", "--warmup", "0", "--prompts", "2", "--batch-size", "2", "--max-new-tokens", "4",
                   "--threads", "1"], "SUMMARY vs_trl"),
]


@pytest.mark.slow
@pytest.mark.parametrize("script,args,expect", SMOKE, ids=[s for s, _, _ in SMOKE])
def test_benchmark_smoke_run_at_its_smallest_size(script, args, expect, tmp_path):
    if script == "vs_trl.py":
        pytest.importorskip("trl", reason="vs_trl.py needs the bench extra (pip install -e '.[bench]')")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert expect in proc.stdout, proc.stdout[-2000:]

"""benchmarks/rollout_engines.py at its smallest size, so that the script behind the engines'
figures keeps running (needs vLLM: `make test-vllm`)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.vllm
ROOT = Path(__file__).resolve().parents[1]


def test_rollout_engines_smoke():
    cmd = [sys.executable, str(ROOT / "benchmarks" / "rollout_engines.py"), "--sizes", "s", "--prompts", "2", "--new-tokens", "8",
           "--step-sizes", "s", "--steps", "1", "--step-samples", "1", "--step-new-tokens", "8", "--learn-seeds", "2", "--learn-steps", "2"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    text = out.stdout
    assert re.search(r"^RATIO generation s x2: vllm/hf \d+\.\d+x$", text, re.M)
    assert re.search(r"^RATIO SOPD step s: hf/vllm \d+\.\d+x faster with vllm \(\d+\.\d+x per answer token", text, re.M)
    assert re.search(r"^RATIO learning: vllm - hf held-out loss [+-]\d", text, re.M)
    # the gap right after a sync, as the sync table prints it: on-policy in fp32
    gap = float(re.search(r"^\| s \| [\d.]+M \| [\d.]+ s \| \d+ ms \| ([\d.e+-]+) \|$", text, re.M).group(1))
    assert gap <= 1e-3

"""`sopd teacher serve` start-up failures: the process exits non-zero with a message saying why."""

import subprocess
import sys


def test_serve_exits_nonzero_when_the_model_cannot_load(tmp_path):
    missing = tmp_path / "no-such-model"
    proc = subprocess.run(
        [sys.executable, "-m", "sopd.cli", "teacher", "serve", "--model", str(missing), "--port", "0"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 1
    assert f"model folder {missing} does not exist" in proc.stderr

"""`make demo` end to end: tiny models, a `sopd teacher serve` process, the query, a short run."""

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "sopd.demo", "--dir", str(tmp_path), "--train-steps", "4"],
        capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "top alternatives" in proc.stdout  # the per-token table of the query
    steps = [json.loads(line) for line in (tmp_path / "train" / "metrics.jsonl").read_text().splitlines()]
    train = [s for s in steps if s.get("kind") == "train"]
    assert [s["step"] for s in train] == [1, 2, 3, 4]
    assert all(0.0 <= s["selected_frac"] <= 1.0 and s["loss"] >= 0.0 for s in train)
    assert (tmp_path / "train" / "curves.png").stat().st_size > 1000
    assert (tmp_path / "train" / "step_000004" / "model" / "config.json").exists()

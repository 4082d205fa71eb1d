"""The distillation pipeline as cached stages, each one real `sopd` command line in a child process.

A stage is a folder and a command. When the folder's `stage.json` records the same command as
finished, the stage is not run again: that is how `sopd demo` reuses its data and teacher between
runs, and how `benchmarks/compare_methods.py` resumes. A stage whose command changed (or that never
finished) is wiped and run anew, so a cached result always belongs to the command shown.

Children run with OMP_NUM_THREADS=1 unless the caller set it: the tiny models gain nothing from a
second thread, and two single-threaded children on two cores run about twice as fast as two
that fight over both (measured here).
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

STAGE_FILE = "stage.json"


class StageError(RuntimeError):
    """A stage's command exited non-zero; the message holds the command and its log's tail."""


def cached(folder: Path, args: list[str]) -> dict | None:
    """The finished record of this stage, or None when it must run."""
    path = Path(folder) / STAGE_FILE
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record if record.get("command") == args and record.get("returncode") == 0 else None


def run(folder: Path, args: list[str], *, key: list[str] | None = None, log: Path | None = None,
        quiet: bool = False) -> dict:
    """`sopd ARGS` once for `folder`: skipped when cached, else the folder is emptied and the command
    run. `key` stands for the command in the cache where ARGS hold something that changes between
    runs (a server's port). Output goes to the terminal (quiet=False) and to `log` (default FOLDER.log)."""
    folder = Path(folder)
    key = key or args
    done = cached(folder, key)
    if done is not None:
        return {**done, "cached": True}
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    log = Path(log) if log else folder.parent / f"{folder.name}.log"  # not with_suffix: "tau-0.5" has a dot
    # Plain lines only (no weight-loading bars): the output is read line by line and re-indented.
    env = {"OMP_NUM_THREADS": "1", "HF_HUB_DISABLE_PROGRESS_BARS": "1", **os.environ, "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    with open(log, "w", encoding="utf-8", buffering=1) as fh:  # line-buffered: the log is live
        fh.write("$ " + shlex.join(["sopd", *args]) + "\n")
        fh.flush()
        proc = subprocess.Popen([sys.executable, "-m", "sopd.cli", *args], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, bufsize=1)
        try:
            for line in proc.stdout:
                fh.write(line)
                if not quiet:
                    sys.stdout.write("    " + line)
                    sys.stdout.flush()
            code = proc.wait()
        except BaseException:  # Ctrl-C: the child gets the same SIGINT; do not leave it behind
            proc.terminate()
            proc.wait(timeout=30)
            raise
    if code != 0:
        tail = log.read_text(encoding="utf-8")[-3000:]
        raise StageError(f"`sopd {shlex.join(args)}` exited with {code} (log {log}):\n{tail}")
    return {**mark_done(folder, key, time.monotonic() - t0), "cached": False}


def mark_done(folder: Path, key: list[str], seconds: float) -> dict:
    """Record `key` as finished in FOLDER (for stages that run in this process)."""
    record = {"command": key, "returncode": 0, "seconds": round(seconds, 1)}
    (Path(folder) / STAGE_FILE).write_text(json.dumps(record, indent=1) + "\n")
    return record


def model_of(run_dir: Path) -> Path:
    """The Hugging Face model folder of a training run's newest checkpoint."""
    from student_worker.checkpoint import resolve

    return resolve(run_dir) / "model"


def train_rows(run_dir: Path, kind: str = "train") -> list[dict]:
    """The `kind` rows ("train" | "eval") of a run's metrics.jsonl."""
    from student_worker.metrics import read_jsonl

    return [r for r in read_jsonl(Path(run_dir) / "metrics.jsonl") if r.get("kind") == kind]


def mean_selected(run_dir: Path) -> float | None:
    """The run's selected-token fraction on the student's own samples, averaged over its logged
    steps that sampled (None when none did). A step that trains on references keeps every position,
    so with --on-policy-fraction < 1 it would only dilute what the mask selects."""
    fracs = [r["selected_frac"] for r in train_rows(run_dir)
             if r.get("selected_frac") is not None and r.get("sampled_frac", 1) != 0]
    return sum(fracs) / len(fracs) if fracs else None


class Evaluator:
    """Greedy `sopd eval` figures of several models on one held-out file, in this process: the
    records and the Sentence-BERT encoder are loaded once. Each model's result is cached in its
    folder (eval.json, answers.jsonl, confusion.txt/.png), keyed by model, data and budget."""

    def __init__(self, data: Path, *, limit: int | None, max_new_tokens: int, batch_size: int = 16):
        self.data, self.limit, self.max_new_tokens, self.batch_size = Path(data), limit, max_new_tokens, batch_size
        self._records = self._encoder = None
        self._loading = threading.Lock()  # evaluations may run in several threads (the demo's lanes)

    def command(self, model: Path) -> list[str]:
        """The equivalent command line (what a user would run for the same figures)."""
        args = ["eval", "--model", str(model), "--data", str(self.data), "--max-new-tokens", str(self.max_new_tokens),
                "--batch-size", str(self.batch_size)]
        return args + (["--limit", str(self.limit)] if self.limit is not None else [])

    def __call__(self, folder: Path, model: Path) -> dict:
        folder = Path(folder)
        key = self.command(model)
        if cached(folder, key) is None:
            from models.loading import load_model, load_processor
            from models.sentence import SentenceEncoder
            from student_worker.data import load_records
            from student_worker.task_eval import evaluate, write_outputs

            t0 = time.monotonic()
            # One load at a time: transformers builds a model under process-wide patches of torch
            # (meta-device init), so two threads loading at once can leave one with meta tensors.
            with self._loading:
                if self._records is None:
                    self._records = load_records(self.data, limit=self.limit)
                    self._encoder = SentenceEncoder()
                hf, processor = load_model(str(model)), load_processor(str(model))
            result = evaluate(hf, processor, self._records,
                              max_new_tokens=self.max_new_tokens, batch_size=self.batch_size, encoder=self._encoder,
                              progress=False)
            shutil.rmtree(folder, ignore_errors=True)
            write_outputs(result, folder)
            mark_done(folder, key, time.monotonic() - t0)
        return json.loads((folder / "eval.json").read_text())

"""The distillation pipeline as cached stages, each one real `sopd` command line in a child process.

A stage is a folder and a command. When the folder's `stage.json` records the same command as
finished, on the same input models, the stage is not run again: that is how `sopd demo` reuses its
data and teacher between runs, and how `benchmarks/compare_methods.py` resumes. A stage whose
command changed (or that never finished) is wiped and run anew, so a cached result always belongs
to the command shown. Input models are named by path in a command, and a path can be retrained in
place (the SFT-only stage with another lr writes the same `step_000375/model`), so each model
folder a command names, and each served model a caller names (`inputs`), enters the cache by its
weights' fingerprint (`fingerprint`). A record written before fingerprints were kept has none and
is taken as it is.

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


def fingerprint(model: Path) -> str:
    """What a model folder's weights are, in 16 hex digits: the hash of its checkpoint's manifest
    (which holds every file's sha256) when it has one, else of its weights and config files."""
    import hashlib

    model = Path(model)
    manifest = model.parent / "manifest.json"
    h = hashlib.sha256()
    if manifest.is_file():
        h.update(manifest.read_bytes())
    else:
        for f in sorted([*model.glob("*.safetensors"), *model.glob("config.json")]):
            h.update(f.name.encode())
            with open(f, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
    return h.hexdigest()[:16]


def model_inputs(args: list[str], extra: dict[str, Path] | None = None) -> dict[str, str]:
    """{path or name: fingerprint} of the model folders ARGS name (a folder with a config.json and
    weights) and of the EXTRA models (e.g. the one behind a served teacher's URL)."""
    found = {a: Path(a) for a in args if (Path(a) / "config.json").is_file() and any(Path(a).glob("*.safetensors"))}
    return {name: fingerprint(path) for name, path in {**found, **(extra or {})}.items()}


class StageError(RuntimeError):
    """A stage's command exited non-zero; the message holds the command and its log's tail."""


def cached(folder: Path, args: list[str], inputs: dict[str, Path] | None = None) -> dict | None:
    """The finished record of this stage, or None when it must run. `inputs`: models the command
    reaches by other means than a path in ARGS (`run`)."""
    path = Path(folder) / STAGE_FILE
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    if record.get("command") != args or record.get("returncode") != 0:
        return None
    return record if "inputs" not in record or record["inputs"] == model_inputs(args, inputs) else None


def run(folder: Path, args: list[str], *, key: list[str] | None = None, log: Path | None = None,
        quiet: bool = False, inputs: dict[str, Path] | None = None) -> dict:
    """`sopd ARGS` once for `folder`: skipped when cached, else the folder is emptied and the command
    run. `key` stands for the command in the cache where ARGS hold something that changes between
    runs (a server's port); `inputs` names models the command reaches by other means (the model
    behind a served teacher's URL). Output goes to the terminal (quiet=False) and to `log` (default
    FOLDER.log)."""
    folder = Path(folder)
    key = key or args
    done = cached(folder, key, inputs)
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
    return {**mark_done(folder, key, time.monotonic() - t0, inputs), "cached": False}


def mark_done(folder: Path, key: list[str], seconds: float, inputs: dict[str, Path] | None = None) -> dict:
    """Record `key` as finished in FOLDER, with the fingerprints of its input models (`model_inputs`)."""
    record = {"command": key, "returncode": 0, "seconds": round(seconds, 1), "inputs": model_inputs(key, inputs)}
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

"""Helpers shared by the student-side tests (test_student_*).

- `write_dataset`: a tiny image-chat dataset in the training format (PNG files + JSONL).
- `teacher`: a real teacher server (uvicorn on a free loopback port, in a thread of this process)
  serving the tiny xs teacher; `start_teacher` for tests that stop and restart their own.
- `make_config`: a TrainConfig sized for a 2-core machine (xs models, short answers, small batches).
- `train_records` / `eval_records`: the lines of a run's metrics.jsonl.
- `run_trainer`: the trainer as a subprocess (`python -m student_worker.train`), for signals.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from student_worker.config import TrainConfig
from student_worker.metrics import read_jsonl

REPO = Path(__file__).resolve().parents[1]

QUESTIONS = [
    "Where should the robot go?",
    "Is the hallway clear?",
    "How many people are in the room?",
    "What is the safest action?",
]
ANSWERS = ["Move left.", "No, there is a red box.", "Two.", "Stop and wait."]


def write_dataset(folder: Path, n: int = 8, seed: int = 0, name: str = "train.jsonl") -> Path:
    """n records, each one small random PNG (sizes vary, so image token counts vary) + a question."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "images").mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    lines = []
    for i in range(n):
        h, w = 28 + 14 * (i % 3), 28 + 14 * (i % 2)
        img = f"images/{name.split('.')[0]}_{i}.png"
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(folder / img)
        record = {
            "messages": [
                {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": QUESTIONS[i % 4]}]},
                {"role": "assistant", "content": [{"type": "text", "text": ANSWERS[i % 4]}]},
            ],
            "images": [img],
        }
        lines.append(json.dumps(record))
    path = folder / name
    path.write_text("\n".join(lines) + "\n")
    return path


def start_teacher(model_dir: Path, port: int = 0):
    from teacher_server.engine import EngineConfig
    from teacher_server.http import ServeConfig
    from teacher_server.serve import BackgroundServer

    return BackgroundServer(ServeConfig(EngineConfig(model=str(model_dir)), host="127.0.0.1", port=port))


@pytest.fixture(scope="module")
def teacher(tiny_teacher):
    server = start_teacher(tiny_teacher)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("student-data")
    write_dataset(folder, n=8, seed=0, name="train.jsonl")
    write_dataset(folder, n=4, seed=1, name="heldout.jsonl")
    return folder


def make_config(student: Path, teacher_url: str | None, data: Path, out: Path, **overrides) -> TrainConfig:
    fields = dict(
        model=str(student), teacher=teacher_url, data=str(data / "train.jsonl"), out=str(out),
        lr=1e-3, batch_size=2, samples_per_prompt=2, max_new_tokens=10, full_logprobs=True,
        max_steps=4, progress=False, teacher_deadline=60.0,
    )
    fields.update(overrides)
    return TrainConfig(**fields).validate()


def train_records(out: Path) -> list[dict]:
    return [r for r in read_jsonl(Path(out) / "metrics.jsonl") if r["kind"] == "train"]


def eval_records(out: Path) -> list[dict]:
    return [r for r in read_jsonl(Path(out) / "metrics.jsonl") if r["kind"] == "eval"]


def run_trainer(args: list[str], *, torchrun: int = 0, **popen) -> subprocess.Popen:
    """`python -m student_worker.train ARGS` (or under torchrun with N local ranks)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", TOKENIZERS_PARALLELISM="false")
    if torchrun:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={torchrun}", "-m", "student_worker.train"]
    else:
        cmd = [sys.executable, "-m", "student_worker.train"]
    return subprocess.Popen(cmd + args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)

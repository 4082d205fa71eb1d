"""The student half of `make demo`: a few steps of selective on-policy distillation against the
teacher the demo has just started, on a synthetic dataset written on the spot.

Called by `sopd.demo` after its ad hoc query (`run(server.url, student_dir, args.dir, ...)`):

1. write `WORK/train-data/`: a few corridor scenes (`sopd.demo.scene`) and a JSONL file of chat
   records (user: [image, question about where the robot should go]; assistant: a reference
   answer, which sopd does not train on but the format requires);
2. train in this process with `student_worker.train.train` (method sopd; lr raised to 1e-3 for the
   tiny random models, short answers, progress bar), output in `WORK/train/` (wiped first: the
   demo's own folder);
3. print where the metrics JSONL, the curves PNG and the checkpoint are, the first and last loss
   and the selected-token fraction, and the equivalent `sopd student train` command.

The tiny models are random, so the answers are noise; what the demo shows is the loop running
end to end (rollouts, teacher scoring over HTTP, the masked divergence, checkpoints, curves).
"""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path

import numpy as np

QUESTIONS = [
    "Where should the robot go?",
    "The robot must pass the person. Which way should it go?",
    "Where should the robot drive to keep its distance?",
    "Which side of the corridor is free for the robot?",
]


def _answer(x: int) -> str:
    """A reference answer from the person's horizontal position (the picture is 224 wide)."""
    if x < 100:
        return "Go right: the person is on the left. Keep one metre away."
    if x > 124:
        return "Go left: the person is on the right. Keep one metre away."
    return "Slow down and pass on the left; the person is in the middle."


def write_dataset(folder: Path, n: int = 8) -> Path:
    """n scenes (seeds 0..n-1) and `train.jsonl` with one record per scene; returns the JSONL path."""
    from sopd.demo import scene

    images = folder / "images"
    images.mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(n):
        scene(images / f"scene{i}.png", seed=i)
        # the person's x, drawn exactly as scene() draws it (first integer of its generator)
        x = int(np.random.default_rng(i).integers(60, 160))
        lines.append(json.dumps({
            "messages": [
                {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": QUESTIONS[i % len(QUESTIONS)]}]},
                {"role": "assistant", "content": [{"type": "text", "text": _answer(x)}]},
            ],
            "images": [f"images/scene{i}.png"],
        }))
    path = folder / "train.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


def run(teacher_url: str, student_dir: Path, work_dir: Path, steps: int = 20) -> int:
    """Train `student_dir` against the teacher at `teacher_url` for `steps` steps; returns the
    trainer's exit code (0 done)."""
    from student_worker.config import TrainConfig
    from student_worker.metrics import read_jsonl
    from student_worker.train import train

    work_dir = Path(work_dir)
    data = write_dataset(work_dir / "train-data")
    out = work_dir / "train"
    shutil.rmtree(out, ignore_errors=True)  # the demo's own folder: a fresh run each time
    cfg = TrainConfig(
        model=str(student_dir), teacher=teacher_url, data=str(data), out=str(out), method="sopd",
        max_steps=steps, lr=1e-3, batch_size=2, samples_per_prompt=2, max_new_tokens=16,
        save_every=0, progress=True,
    )
    command = ["sopd", "student", "train", "--teacher", teacher_url, "--model", str(student_dir), "--data", str(data),
               "--out", str(out), "--method", "sopd", "--max-steps", str(steps), "--lr", "1e-3", "--batch-size", "2",
               "--samples-per-prompt", "2", "--max-new-tokens", "16"]
    print(f"[demo] training the student for {steps} steps of sopd on {data} (equivalent command):")
    print("       " + shlex.join(command))
    code = train(cfg, command)
    rows = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    if code != 0 or not rows:
        print(f"[demo] training stopped with exit code {code}")
        return code or 1
    first, last = rows[0], rows[-1]
    latest = (out / "latest").read_text().strip() if (out / "latest").exists() else "?"
    print(f"[demo] loss {first['loss']:.4f} (step {first['step']}) -> {last['loss']:.4f} (step {last['step']}); "
          f"selected fraction {first['selected_frac']:.2f} -> {last['selected_frac']:.2f} (tau {cfg.tau} nats, lambda {cfg.temperature}); "
          f"gradient norm {first['grad_norm']:.2g} -> {last['grad_norm']:.2g}")
    print(f"[demo] metrics:    {out / 'metrics.jsonl'}")
    print(f"[demo] curves:     {out / 'curves.png'}")
    print(f"[demo] checkpoint: {out / latest} (Hugging Face model in model/; resume with --resume {out})")
    return 0

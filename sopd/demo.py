"""`make demo`: the main job on the embedded default, end to end on this machine.

1. build a tiny random Qwen3-VL teacher and Qwen2.5-VL student (offline, cached under runs/demo);
2. launch the teacher service, `sopd teacher serve`, as its own process on a free loopback port;
3. query it ad hoc for one answer about a synthetic picture: the per-token table;
4. write a few corridor scenes as chat records and train the student against the live teacher
   for a few steps of selective on-policy distillation (in this process, `student_worker.train`);
   print where the metrics, curves and checkpoint are, and the equivalent `sopd student train`.

The tiny models are random, so the answers are noise; what the demo shows is the loop running
end to end (rollouts, teacher scoring over HTTP, the masked divergence, checkpoints, curves).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw


def scene(path: Path, seed: int = 0) -> Path:
    """A synthetic corridor picture: floor, walls, a person as a disc; enough for the processors."""
    rng = np.random.default_rng(seed)
    img = Image.new("RGB", (224, 224), (200, 200, 190))
    d = ImageDraw.Draw(img)
    d.polygon([(0, 224), (80, 100), (144, 100), (224, 224)], fill=(120, 110, 100))
    x = int(rng.integers(60, 160))
    d.ellipse([x - 12, 120, x + 12, 168], fill=(30, 60, 160))
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path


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


def run_training(teacher_url: str, student_dir: Path, work_dir: Path, steps: int = 20) -> int:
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", type=Path, default=Path("runs/demo"))
    # xs: the size-s tiny student is so peaked in chat contexts that its gradients vanish (see
    # the issue notes); xs learns visibly in a few steps.
    ap.add_argument("--size", default="xs", choices=["xs", "s", "m"])
    ap.add_argument("--train-steps", type=int, default=20)
    args = ap.parse_args(argv)

    from models.tiny import build_tiny
    from sopd.query import _table, query
    from teacher_server.serve import teacher_process

    models = args.dir / "models"
    teacher_dir, student_dir = models / f"teacher-{args.size}", models / f"student-{args.size}"
    for role, out in (("teacher", teacher_dir), ("student", student_dir)):
        if not (out / "config.json").exists():
            print(f"[demo] building tiny {role} ({args.size}) in {out}")
            build_tiny(role, out, size=args.size)
    image = scene(args.dir / "data" / "scene0.png")

    print(f"[demo] launching the teacher: sopd teacher serve --model {teacher_dir} --port 0")
    with teacher_process(teacher_dir) as url:
        print(f"[demo] teacher ready at {url}; the query below is:")
        print(f"       sopd teacher query --teacher {url} --image {image} --prompt 'Where should the robot go?' --answer 'Move left, keep distance.' --top-k 3")
        result = query(url, "Where should the robot go?", "Move left, keep distance.", image=image, top_k=3, temperature=2.0)
        print(_table(result))
        return run_training(url, student_dir, args.dir, steps=args.train_steps)


if __name__ == "__main__":
    sys.exit(main())

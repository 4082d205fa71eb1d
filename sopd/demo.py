"""`make demo`: the main job on the embedded default, end to end on this machine.

1. build a tiny random Qwen3-VL teacher and Qwen2.5-VL student (offline, cached under runs/demo);
2. launch the teacher service, `sopd teacher serve`, as its own process on a free loopback port;
3. query it ad hoc for one answer about a synthetic picture: the per-token table;
4. train the student against it for a few steps of selective on-policy distillation, if the
   trainer is installed (it is part of the student-worker package).
"""

from __future__ import annotations

import argparse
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", type=Path, default=Path("runs/demo"))
    # xs: the size-s tiny student is so peaked in chat contexts that its gradients vanish (see
    # the issue notes); xs learns visibly in a few steps.
    ap.add_argument("--size", default="xs", choices=["xs", "s", "m"])
    ap.add_argument("--train-steps", type=int, default=20)
    args = ap.parse_args(argv)

    from sopd.models.tiny import build_tiny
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
        from student_worker import demo as student_demo

        return student_demo.run(url, student_dir, args.dir, steps=args.train_steps)


if __name__ == "__main__":
    sys.exit(main())

"""The corridor probe: does on-policy distillation teach a tiny student an image-dependent action?

A 112x112 corridor with one person (a disc) on the left, in the centre or on the right; the answer
is "Perception: one person on the left. Action: Move Forward Right." (left -> Move Forward Right,
centre -> Stop, right -> Move Forward Left). 240 training scenes (seeds 0..239), 60 held-out
(seeds 1000..1059), the scenes of the team's first probe.

1. teacher: the tiny Qwen3-VL preset (size s), SFT for 400 steps at lr 3e-3 (batch 8);
2. warm start: the tiny Qwen2.5-VL student (size xs), SFT for 60 steps at lr 3e-3;
3. continuations from the warm start, 100 steps each (batch 8, two samples per prompt for the
   on-policy methods), against the teacher served by a real `sopd teacher serve` process;
4. greedy held-out action accuracy of every model, and whether the run collapsed.

Every stage runs the real command line (`sopd student train ...`) and is cached in --work: a
finished stage is not redone, so the script resumes. Rows are `name=FLAGS` specs:

    .venv/bin/python benchmarks/corridor_probe.py --seeds 0,1,2 \\
        --row "sft=--method sft --lr 1e-3" --row "sopd=--method sopd --lr 1e-3"

Prints a markdown table (mean and each seed) and a final SUMMARY line; writes results.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
RULE = {0: ("left", "Move Forward Right"), 1: ("centre", "Stop"), 2: ("right", "Move Forward Left")}
QUESTION = "What should the robot do?"
ACTION_RE = re.compile(r"Action:\s*(Move Forward Right|Move Forward Left|Stop)")
DEFAULT_ROWS = [
    "sft=--method sft --lr 1e-3",
    "sopd (defaults)=--method sopd --lr 1e-3",
    "sopd without the SFT term (as on unlabelled prompts)=--method sopd --sft-weight 0 --lr 1e-3",
    "sopd --preset paper=--method sopd --preset paper --lr 1e-3",
]


def scene(path: Path, seed: int) -> int:
    rng = np.random.default_rng(seed)
    pos = int(rng.integers(0, 3))
    img = Image.new("RGB", (112, 112), (200, 200, 190))
    d = ImageDraw.Draw(img)
    d.polygon([(0, 112), (40, 50), (72, 50), (112, 112)], fill=(120, 110, 100))
    x = [22, 56, 90][pos] + int(rng.integers(-6, 7))
    d.ellipse([x - 9, 55, x + 9, 95], fill=(30, 60, 160))
    img.save(path)
    return pos


def write_data(folder: Path) -> None:
    if (folder / "test.jsonl").exists():
        return
    (folder / "img").mkdir(parents=True, exist_ok=True)
    for split, seeds in (("train", range(0, 240)), ("test", range(1000, 1060))):
        lines = []
        for i in seeds:
            where, act = RULE[scene(folder / "img" / f"{i}.png", i)]
            lines.append(json.dumps({
                "messages": [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": QUESTION}]},
                             {"role": "assistant", "content": f"Perception: one person on the {where}. Action: {act}."}],
                "images": [f"img/{i}.png"]}))
        (folder / f"{split}.jsonl").write_text("\n".join(lines) + "\n")


def sopd(*args: str, log: Path) -> None:
    cmd = [sys.executable, "-m", "sopd.cli", *args]
    with open(log, "w") as f:
        f.write("# " + shlex.join(["sopd", *args]) + "\n")
        f.flush()
        code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT).returncode
    if code:
        raise SystemExit(f"failed ({code}): sopd {shlex.join(args)}\n{log.read_text()[-3000:]}")


def latest(run: Path) -> Path:
    return run / (run / "latest").read_text().strip() / "model"


def train(model: Path, out: Path, data: Path, steps: int, flags: list[str], seed: int = 0) -> Path:
    if not (out / "latest").exists():
        out.mkdir(parents=True, exist_ok=True)
        # no `latest`: nothing finished there, so what an interrupted attempt left is replaced
        sopd("student", "train", "--model", str(model), "--data", str(data / "train.jsonl"), "--out", str(out), "--overwrite",
             "--max-steps", str(steps), "--batch-size", "8", "--warmup", "0.05", "--no-progress",
             "--max-new-tokens", "40", "--seed", str(seed), *flags, log=out.with_suffix(".log"))
    return latest(out)


def accuracy(model_dir: Path, data: Path, limit: int | None = None) -> tuple[int, int, list[str]]:
    """Greedy held-out answers (the first `limit`); correct when the parsed action equals the reference's."""
    import torch

    from models.loading import load_model, load_processor

    proc, model = load_processor(str(model_dir)), load_model(str(model_dir))
    correct, answers = 0, []
    records = [json.loads(line) for line in (data / "test.jsonl").read_text().splitlines()][:limit]
    for r in records:
        ref = ACTION_RE.search(r["messages"][1]["content"]).group(1)
        text = proc.apply_chat_template([r["messages"][0]], add_generation_prompt=True, tokenize=False)
        inp = proc(text=[text], images=[Image.open(data / r["images"][0]).convert("RGB")], return_tensors="pt")
        with torch.no_grad():
            out = model.generate(**inp, max_new_tokens=48, do_sample=False)
        ans = proc.tokenizer.decode(out[0, inp["input_ids"].shape[1]:], skip_special_tokens=True)
        m = ACTION_RE.search(ans)
        correct += bool(m and m.group(1) == ref)
        answers.append(ans)
    return correct, len(records), answers


def collapsed(answers: list[str]) -> bool:
    """Most answers without the template's two fields, or one repeated 3-gram filling an answer."""
    bad = 0
    for a in answers:
        words = a.split()
        grams = [tuple(words[i:i + 3]) for i in range(max(0, len(words) - 2))]
        repeated = grams and max(grams.count(g) for g in set(grams)) >= 4
        bad += ("Perception:" not in a or "Action:" not in a) or bool(repeated)
    return bad > len(answers) // 2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "corridor-probe")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--row", action="append", help="NAME=FLAGS for `sopd student train` (repeatable)")
    ap.add_argument("--teacher-steps", type=int, default=400)
    ap.add_argument("--warm-steps", type=int, default=60)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--eval-records", type=int, default=60, help="held-out scenes scored per model (default all 60; a smaller "
                    "number is a smoke run: the scores cached in --work keep the count they were made with)")
    ap.add_argument("--out", type=Path, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    torch_threads = os.environ.setdefault("OMP_NUM_THREADS", "2")
    work = args.work.resolve()  # absolute: the `sopd` stages run in the repository root, not in this directory
    data = work / "data"
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = [r.split("=", 1) for r in (args.row or DEFAULT_ROWS)]
    write_data(data)
    results_path = work / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}

    def remember(key, fn):
        if key not in results:
            t0 = time.time()
            c, n, answers = fn()
            results[key] = {"correct": c, "n": n, "collapsed": collapsed(answers), "example": answers[0],
                            "seconds": round(time.time() - t0)}
            results_path.write_text(json.dumps(results, indent=1))
        return results[key]

    for role, size in (("teacher", "s"), ("student", "xs")):
        if not (work / f"{role}-init" / "config.json").exists():
            sopd("models", "tiny", "--role", role, "--size", size, "--out", str(work / f"{role}-init"), log=work / f"{role}-init.log")
    t0 = time.time()
    teacher = train(work / "teacher-init", work / "teacher", data, args.teacher_steps, ["--method", "sft", "--lr", "3e-3"])
    t_res = remember("teacher", lambda: accuracy(teacher, data, args.eval_records))
    print(f"teacher (s, {args.teacher_steps} SFT steps): {t_res['correct']}/{t_res['n']}", flush=True)
    warm = train(work / "student-init", work / "warm", data, args.warm_steps, ["--method", "sft", "--lr", "3e-3"])
    w_res = remember("warm", lambda: accuracy(warm, data, args.eval_records))
    print(f"warm start (xs, {args.warm_steps} SFT steps): {w_res['correct']}/{w_res['n']}", flush=True)

    from teacher_server.serve import teacher_process

    with teacher_process(teacher, log=work / "teacher-serve.log") as url:
        for name, flags in rows:
            for seed in seeds:
                key = f"{name} | seed {seed}"
                slug = re.sub(r"[^A-Za-z0-9]+", "-", name).strip("-")
                out = work / "runs" / f"{slug}-seed{seed}"
                extra = shlex.split(flags)
                if "sft" not in extra:
                    extra += ["--teacher", url, "--samples-per-prompt", "2"]
                res = remember(key, lambda: accuracy(train(warm, out, data, args.steps, extra, seed), data, args.eval_records))
                metrics = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
                train_rows = [m for m in metrics if m.get("kind") == "train"]
                res["selected_frac"] = float(np.mean([m["selected_frac"] for m in train_rows]))
                res["tau"] = train_rows[-1].get("tau")
                print(f"{key}: {res['correct']}/{res['n']}{' COLLAPSED' if res['collapsed'] else ''}"
                      f" selected {res['selected_frac']:.2f}; e.g. {res['example']!r}", flush=True)
        results_path.write_text(json.dumps(results, indent=1))

    lines = [f"| continuation (+{args.steps} steps from the warm start) | flags | held-out, mean | per seed | collapsed | selected fraction |",
             "|---|---|---:|---|---:|---:|",
             f"| teacher (s, {args.teacher_steps} SFT steps at 3e-3) | | {t_res['correct']}/{t_res['n']} | | | |",
             f"| warm start (xs, {args.warm_steps} SFT steps at 3e-3) | | {w_res['correct']}/{w_res['n']} | | | |"]
    for name, flags in rows:
        rs = [results[f"{name} | seed {s}"] for s in seeds]
        mean = np.mean([r["correct"] for r in rs])
        lines.append(f"| {name} | `{flags}` | {mean:.1f}/{rs[0]['n']} | {', '.join(str(r['correct']) for r in rs)} | "
                     f"{sum(r['collapsed'] for r in rs)}/{len(rs)} | {np.mean([r['selected_frac'] for r in rs]):.2f} |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.write_text(table + "\n")
    scored = {n: [results[f"{n} | seed {s}"] for s in seeds] for n, _ in rows}
    print(f"SUMMARY corridor probe, {len(seeds)} seeds, {torch_threads} threads, {time.time() - t0:.0f}s: "
          + "; ".join(f"{n}={np.mean([r['correct'] for r in rs]):.1f}/{rs[0]['n']}" for n, rs in scored.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

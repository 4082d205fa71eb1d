"""The teacher store, side by side in one run: training on stored replies against asking the teacher.

What is measured
- A real `sopd teacher serve` child process on 127.0.0.1 serving the tiny Qwen3-VL teacher
  (`--size`, default xs: the demo's), one torch thread, and the trainer in this process on one
  thread, the tiny Qwen2.5-VL student, on `--records` synthetic navigation scenes with their
  labels (`task.synth`, 112x112, the demo's).
- The store, filled once (`sopd.score_store.score_store`, what `sopd teacher score-store` runs) at
  k 20 (the trainer's default) and at k 64: its seconds, the teacher's CPU seconds spent filling
  it, and the bytes stored per answer token (the shards' bytes over the answer tokens they hold).
- Training runs from the same student and seed, each `--warmup + --steps` steps, the first
  `--warmup` left out of the step times:
  - kd (every step on references): live (`--teacher`), and from the store alone (no teacher);
  - SOPD as the demo runs it (`--on-policy-fraction 0.25 --on-policy-draw batch`: three steps in
    four on references, the fourth on the student's own samples), live, and with the store
    beside the live teacher (which then scores only the student's samples).
  Each run `--rounds` times, interleaved. Per run: the median step time of its reference steps and
  of its sampled steps over every round, the requests the
  teacher was sent and the replies read from the store (`teacher_live`, `teacher_stored` in
  metrics.jsonl), and the teacher's CPU seconds over the run (its process's
  `process_cpu_seconds_total` from /metrics, before and after, a round's mean; an idle teacher
  spends ~0). With `--pipeline` (the default) the trainer's own forward overlaps the teacher's
  reply, so a reference step gains only what the teacher took beyond that forward; what the store
  saves in full is the teacher's compute (its CPU column).
  The losses with and without the store must agree (same rollouts, same replies up to the
  teacher's batching): the script checks it (relative 1e-3 on each step's loss).

Run: `.venv/bin/python benchmarks/teacher_store.py [--records 64] [--steps 16] [--warmup 2]`
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--records", type=int, default=64, help="labelled scenes trained on (and stored)")
    p.add_argument("--steps", type=int, default=16, help="measured optimizer steps per run")
    p.add_argument("--rounds", type=int, default=2, help="each run this many times, interleaved (live, stored, live, ...): the step times are the medians over every round's steps")
    p.add_argument("--warmup", type=int, default=2, help="steps left out of the step times")
    p.add_argument("--batch-size", type=int, default=8, help="prompts per step (the demo's 8)")
    p.add_argument("--samples", type=int, default=2, help="SOPD: answers sampled per prompt (the demo's 2)")
    p.add_argument("--max-new-tokens", type=int, default=160, help="longest sampled answer (the demo's 160)")
    p.add_argument("--ks", type=int, nargs="+", default=[20, 64], help="top-k of the stores whose size is measured; the first is trained with")
    p.add_argument("--size", default="xs", choices=["xs", "s", "m"], help="tiny model sizes (xs: the demo's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demo", type=Path, default=None, metavar="DIR",
                   help="a finished `sopd demo` folder: its teacher (served), warm start, SOPD data and teacher store instead of the "
                        "tiny synthetic set, and only the SOPD pair (the demo's SOPD stage, side by side with and without the store)")
    p.add_argument("--cache-dir", type=Path, default=None, help="where the tiny models are built and reused (default ~/.cache/sopd/bench-models; 'tmp' = a fresh temp dir)")
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:  # before torch is imported: one OpenMP thread for the trainer, as the teacher has
    os.environ.setdefault("OMP_NUM_THREADS", "1")

from models.tiny import cached_tiny  # noqa: E402
from sopd.score_store import FillSummary, score_store  # noqa: E402
from step_time import teacher_counters  # noqa: E402
from student_worker.config import TrainConfig  # noqa: E402
from student_worker.metrics import read_jsonl  # noqa: E402
from student_worker.train import train  # noqa: E402
from task.synth import synthesize  # noqa: E402
from teacher_server.serve import teacher_process  # noqa: E402


def run(args, name: str, student: Path, data: Path, work: Path, url: str, *, teacher: bool, store: Path | None, sopd: bool) -> dict:
    """One training run -> its figures; the teacher's CPU read before and after."""
    out = work / name
    flags = (dict(method="sopd", on_policy_fraction=0.25, on_policy_draw="batch", samples_per_prompt=args.samples,
                  unselected_weight=0.0, sft_weight=0.0) if sopd else dict(method="kd"))
    cfg = TrainConfig(model=str(student), teacher=url if teacher else None, data=str(data), out=str(out), lr=3e-3,
                      max_steps=args.warmup + args.steps, batch_size=args.batch_size, max_new_tokens=args.max_new_tokens,
                      top_k=args.ks[0], seed=args.seed, progress=False, keep_last=1, cpu_threads=1, warmup=0.05,
                      teacher_store=str(store) if store else None, **flags)
    cpu0 = teacher_counters(url)[0]
    t0 = time.perf_counter()
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        code = train(cfg)
    wall = time.perf_counter() - t0
    if code != 0:
        raise RuntimeError(f"{name} exited {code}:\n{sink.getvalue()[-3000:]}")
    cpu = teacher_counters(url)[0] - cpu0
    rows = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    shutil.rmtree(out, ignore_errors=True)
    timed = rows[args.warmup:]
    return {"name": name, "wall_s": wall, "teacher_cpu_s": cpu, "losses": [r["loss"] for r in rows],
            "ref": [r["step_ms"] for r in timed if r["sampled_frac"] == 0], "own": [r["step_ms"] for r in timed if r["sampled_frac"]],
            "live": sum(r["teacher_live"] for r in rows), "stored": sum(r["teacher_stored"] for r in rows)}


def merge(rounds: list[dict]) -> dict:
    """One run's rounds -> medians of the step times, means of the rest per round."""
    med = lambda xs: float(np.median(xs)) if xs else float("nan")  # noqa: E731
    ref, own = [x for r in rounds for x in r["ref"]], [x for r in rounds for x in r["own"]]
    n = len(rounds)
    return {"name": rounds[0]["name"], "ref_ms": med(ref), "own_ms": med(own), "n_ref": len(ref), "n_own": len(own),
            "wall_s": sum(r["wall_s"] for r in rounds) / n, "teacher_cpu_s": sum(r["teacher_cpu_s"] for r in rounds) / n,
            "live": rounds[0]["live"], "stored": rounds[0]["stored"], "losses": rounds[0]["losses"]}


def main(args: argparse.Namespace) -> int:
    load0 = os.getloadavg()[0]
    if args.demo is not None:
        from sopd.stages import model_of

        teacher_dir, student_dir = model_of(args.demo / "runs" / "teacher"), model_of(args.demo / "runs" / "warm")
        (demo_store,) = sorted(args.demo.glob("data/sopd*/teacher.store"))[-1:]  # the demo's SOPD data holds it
    else:
        teacher_dir = cached_tiny("teacher", args.size, "tiny", 0, args.cache_dir)
        student_dir = cached_tiny("student", args.size, "tiny", 0, args.cache_dir)
    env = {"OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory(prefix="sopd-store-bench-") as tmp, teacher_process(teacher_dir, env=env) as url:
        work = Path(tmp)
        stores = {}
        if args.demo is not None:  # the demo's own store, filled when its labels were written
            from student_worker.teacher_store import TeacherStore

            held = TeacherStore(demo_store)
            data = demo_store.parent
            stores[held.header.top_k] = (demo_store, FillSummary(scored=len(held), positions=held.positions, bytes=held.bytes),
                                         float("nan"), float("nan"))
        else:
            synthesize(work / "data", n=max(2, math.ceil(args.records / 0.8)), size=112, seed=args.seed, balance="uniform")
            lines = (work / "data" / "train.jsonl").read_text().splitlines()[: args.records]
            data = work / "data" / "labelled.jsonl"
            data.write_text("\n".join(lines) + "\n")
            for k in args.ks:
                cpu0, t0 = teacher_counters(url)[0], time.perf_counter()
                path, summary = score_store(url, data, work / f"store-k{k}", top_k=k, workers=8)
                stores[k] = (path, summary, time.perf_counter() - t0, teacher_counters(url)[0] - cpu0)
        store = next(iter(stores.values()))[0]
        plans = [("kd, live teacher", dict(teacher=True, store=None, sopd=False)),
                 ("kd, from the store (no teacher)", dict(teacher=False, store=store, sopd=False)),
                 ("SOPD (demo recipe), live teacher", dict(teacher=True, store=None, sopd=True)),
                 ("SOPD (demo recipe), store + live teacher", dict(teacher=True, store=store, sopd=True))]
        if args.demo is not None:  # its SOPD stage's recipe only (kd is not what the demo runs)
            plans = plans[2:]
        done: dict[str, list[dict]] = {name: [] for name, _ in plans}
        for _ in range(args.rounds):  # interleaved, so a change in the machine's load falls on both sides
            for name, kw in plans:
                done[name].append(run(args, name, student_dir, data, work, url, **kw))
        runs = [merge(done[name]) for name, _ in plans]
    pairs = list(zip(runs[::2], runs[1::2]))  # (live, stored) of each recipe
    agree = all(len(a["losses"]) == len(b["losses"]) and all(math.isclose(x, y, rel_tol=1e-3) for x, y in zip(a["losses"], b["losses"]))
                for a, b in pairs)
    where = (f"the demo in {args.demo} (its teacher, warm start, SOPD data and store)" if args.demo is not None else
             f"{args.records} labelled navigation scenes (112x112), tiny teacher and student {args.size}")
    print(f"The teacher store: {where}, "
          f"batch {args.batch_size}, {args.warmup} + {args.steps} steps a run, {args.rounds} rounds, SOPD {args.samples} samples a prompt, "
          f"max_new_tokens {args.max_new_tokens}; trainer and teacher one torch thread each; load average {load0:.1f} at start\n")
    print("| store | answers | answer tokens | bytes | bytes per answer token | fill s | teacher CPU s to fill |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for k, (_, s, dt, cpu) in stores.items():
        print(f"| k {k} | {s.scored + s.already} | {s.positions} | {s.bytes} | {s.bytes / s.positions:.1f} | {dt:.1f} | {cpu:.1f} |")
    print("\n| run | reference step ms, median (n) | sampled step ms, median (n) | requests to the teacher | replies from the store | teacher CPU s | run wall s |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in runs:
        own = f"{r['own_ms']:.0f} ({r['n_own']})" if r["n_own"] else "-"
        print(f"| {r['name']} | {r['ref_ms']:.0f} ({r['n_ref']}) | {own} | {r['live']} | {r['stored']} | {r['teacher_cpu_s']:.1f} | {r['wall_s']:.1f} |")
    k0, (_, s0, _, fill_cpu) = next(iter(stores.items()))
    recipes = ("kd", "SOPD") if args.demo is None else ("SOPD",)
    print(f"\nSUMMARY teacher_store: reference steps "
          + ", ".join(f"{a['ref_ms']:.0f} -> {b['ref_ms']:.0f} ms ({r}, {b['ref_ms'] / a['ref_ms']:.2f}x)" for r, (a, b) in zip(recipes, pairs))
          + "; run wall " + ", ".join(f"{a['wall_s']:.0f} -> {b['wall_s']:.0f} s ({r})" for r, (a, b) in zip(recipes, pairs))
          + "; teacher CPU per run " + ", ".join(f"{a['teacher_cpu_s']:.1f} -> {b['teacher_cpu_s']:.1f} s ({r})" for r, (a, b) in zip(recipes, pairs))
          + f", against {fill_cpu:.1f} s to fill the store once; "
          + ", ".join(f"k {k}: {s.bytes / s.positions:.0f} bytes per answer token" for k, (_, s, _, _) in stores.items())
          + f" (k {k0}: {s0.positions} tokens); losses agree: {agree}")
    return 0 if agree else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))

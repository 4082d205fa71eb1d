"""Trainer step time with the teacher over HTTP vs the same teacher in the trainer's process.

    .venv/bin/python benchmarks/step_time.py                           # s models, 3 rounds x 8 steps
    .venv/bin/python benchmarks/step_time.py --rounds 2 --steps 5 --size xs
    .venv/bin/python benchmarks/step_time.py --server thread            # BackgroundServer instead

The issue-3 measurement "step time with the teacher over HTTP vs the same teacher in-process":
the real trainer (`student_worker.train.train`, method sopd, on-policy rollouts) on the same
models (tiny Qwen3-VL teacher and Qwen2.5-VL student, `--size`, tiny vocabulary), the same data
(synthetic 224x224 scenes of the navigation task, `task.synth.scene_at`), the same batch and seed, two ways:

- *HTTP*: `--teacher http://127.0.0.1:PORT`, the `TeacherClient` (binary frame, retries, image
  hashes) against `sopd teacher serve` run as a **subprocess** (default). A subprocess, not a
  `BackgroundServer` thread, because that is how the service is deployed: a separate process with
  its own interpreter, so the server's event loop, codec and batcher do not hold the trainer's
  GIL. In a thread they would, and the benchmark would charge GIL contention to "HTTP" that no
  real deployment pays; worse, the server's batcher thread would bring a second OpenMP team of
  intra-op threads into the trainer's process, which on a small CPU slows *every* parallel region
  of the student, whichever mode runs (see teacher_server/local.py). `--server thread` measures
  that variant too.
- *in-process*: `--teacher local:DIR`, `teacher_server.local.LocalTeacher`: the same engine
  (`prepare` + `score`), no socket, no codec, no batcher; as the trainer sets it up on the CPU,
  on one dedicated thread with one intra-op thread (with torch's default of one team per thread,
  the student's sampling took 2.5x as long on 2 cores: 530 vs 211 ms a step).

Both ways the teacher's forward competes with the student for the same cores: this machine has
2 cores in all; torch runs 2 intra-op threads in the trainer, and the teacher's forward takes
cores from it either way (2 threads in its own process, or 1 on its thread in the trainer's), so
"HTTP" does not get extra hardware. On a GPU box with the
teacher on another device the picture differs (the overlap becomes real parallelism).

Each round runs one training job per mode (`--warmup` steps, then `--steps` measured ones; model
loading is outside every step), in alternating order (HTTP first, then in-process first, ...) so
drift hits both sides alike. Because rollouts are seeded per prompt, both modes sample the same
answers and do the same work (checked: token counts per step must agree). The metrics are the
trainer's own per-step metrics.jsonl fields, medians over all measured steps of all rounds:

- step: `step_ms`, one optimizer step end to end (rollout + teacher + student forward/backward);
- rollout: `rollout_ms`, the student's sampling (no teacher involved);
- teacher latency: `teacher_ms`, one request from submit to reply (includes queueing: the
  server's batcher wait, or the local lock while another request is on the engine);
- teacher wait: `teacher_wait_ms`, how long the student sat idle in `_join` after its own forward;
- tokens/s: answer tokens per second of step time.

Prints the load average at the start and the end (other jobs on the cores move every number),
then a markdown table and a final `SUMMARY ...` line.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


from task.answer import ACTIONS  # noqa: E402
from task.render import png_bytes  # noqa: E402
from task.synth import scene_at  # noqa: E402
from models import tiny  # noqa: E402
from student_worker.config import TrainConfig  # noqa: E402
from student_worker.metrics import read_jsonl  # noqa: E402
from student_worker.train import train  # noqa: E402

METRICS = (  # (metrics.jsonl field, row label, unit)
    ("step_ms", "step time", "ms"),
    ("rollout_ms", "rollout (student sampling)", "ms"),
    ("teacher_ms", "teacher latency per request", "ms"),
    ("teacher_wait_ms", "teacher wait (student idle)", "ms"),
    ("tokens_per_s", "answer tokens / s", ""),
)
QUESTIONS = ["Where should the robot go?", "Is the corridor clear?", "Which side is the person on?", "What is the safest action?"]
ANSWERS = ["Move left, keep distance.", "No, a person is ahead.", "On the right.", "Slow down and pass on the left."]


def _parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="s", choices=["xs", "s", "m"], help="tiny preset of both models (default s)")
    p.add_argument("--rounds", type=int, default=3, help="training jobs per mode, alternating order")
    p.add_argument("--steps", type=int, default=8, help="measured optimizer steps per job")
    p.add_argument("--warmup", type=int, default=2, help="steps per job before measuring")
    p.add_argument("--batch-size", type=int, default=2, help="prompts per step")
    p.add_argument("--samples", type=int, default=2, help="answers sampled per prompt (one teacher request)")
    p.add_argument("--max-new-tokens", type=int, default=32)
    p.add_argument("--top-k", type=int, default=20)
    p.add_argument("--records", type=int, default=8, help="synthetic records (one scene image each)")
    p.add_argument("--server", default="process", choices=["process", "thread"],
                   help="HTTP teacher: `sopd teacher serve` subprocess (default) or a BackgroundServer thread of this process")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads, trainer and teacher each (0 = torch's default)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="where the models are built and reused (default ~/.cache/sopd/bench-models; 'tmp' = a fresh temp dir)")
    p.add_argument("--verbose", action="store_true", help="show the trainer's own output")
    return p.parse_args(argv)


def write_data(folder: Path, n: int, first: int = 0) -> Path:
    """n synthetic records, scenes first .. first + n - 1 (another `first`: other scenes, e.g. held out)."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(first, first + n):
        (folder / "images" / f"scene{i}.png").write_bytes(png_bytes(scene_at(i, ACTIONS[i % len(ACTIONS)], seed=0), size=224))
        lines.append(json.dumps({
            "messages": [
                {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": QUESTIONS[i % 4]}]},
                {"role": "assistant", "content": [{"type": "text", "text": ANSWERS[i % 4]}]},
            ],
            "images": [f"images/scene{i}.png"],
        }))
    path = folder / "train.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


@contextlib.contextmanager
def http_teacher(teacher: Path, how: str, threads: int, log: Path, serve_args: Sequence[str] = (),
                 on_spawn: Callable[[subprocess.Popen], None] | None = None):
    """The teacher over HTTP on a free loopback port; yields its URL. serve_args: more
    `sopd teacher serve` flags, and on_spawn gets the process as it starts, for the "process" teacher."""
    if how == "thread":
        from teacher_server.engine import EngineConfig
        from teacher_server.http import ServeConfig
        from teacher_server.serve import BackgroundServer

        with BackgroundServer(ServeConfig(EngineConfig(model=str(teacher)), port=0)) as server:
            yield server.url
        return
    from teacher_server.serve import teacher_process

    env = {"TOKENIZERS_PARALLELISM": "false", **({"OMP_NUM_THREADS": str(threads)} if threads else {})}
    with teacher_process(teacher, args=serve_args, env=env, log=log, on_spawn=on_spawn) as url:
        yield url


def _metrics(url: str) -> dict[str, float]:
    """The HTTP teacher's unlabelled /metrics samples, by name."""
    import httpx

    from protocol.load import parse_metrics

    return {name: v for name, labels, v in parse_metrics(httpx.get(url + "/metrics").text) if not labels}


def teacher_batches(url: str) -> tuple[float, float]:
    """(device batches, requests in them) the HTTP teacher has run so far: its /metrics'
    `sopd_batch_requests` histogram, what the batcher actually put together."""
    samples = _metrics(url)
    return samples.get("sopd_batch_requests_count", 0.0), samples.get("sopd_batch_requests_sum", 0.0)


def teacher_counters(url: str) -> tuple[float, float, float]:
    """(CPU seconds, device batches, requests in them) of the HTTP teacher so far, from one /metrics
    read: its process's `process_cpu_seconds_total` (NaN where the platform exports none) and
    `teacher_batches`' histogram."""
    samples = _metrics(url)
    return (samples.get("process_cpu_seconds_total", float("nan")),
            samples.get("sopd_batch_requests_count", 0.0), samples.get("sopd_batch_requests_sum", 0.0))


def requests_per_batch(before: tuple[float, float], after: tuple[float, float]) -> float:
    batches, requests = after[0] - before[0], after[1] - before[1]
    return requests / batches if batches else float("nan")


def run_job(args, student: Path, teacher_addr: str, data: Path, out: Path) -> list[dict]:
    cfg = TrainConfig(
        model=str(student), teacher=teacher_addr, data=str(data), out=str(out), method="sopd",
        max_steps=args.warmup + args.steps, batch_size=args.batch_size, samples_per_prompt=args.samples,
        max_new_tokens=args.max_new_tokens, top_k=args.top_k, lr=1e-4, seed=args.seed,
        progress=False, keep_last=1, cpu_threads=args.threads,
    )
    sink = io.StringIO()
    with contextlib.ExitStack() as quiet:
        if not args.verbose:
            quiet.enter_context(contextlib.redirect_stdout(sink))
            quiet.enter_context(contextlib.redirect_stderr(sink))
        code = train(cfg)
    if code != 0:
        raise RuntimeError(f"training with --teacher {teacher_addr} exited {code}:\n{sink.getvalue()[-3000:]}")
    rows = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    shutil.rmtree(out, ignore_errors=True)  # checkpoints are not needed
    return rows[args.warmup:]


def main(argv=None) -> int:
    args = _parse(argv)
    if not args.verbose:
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()  # weight loading / shard writing bars of every job
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    load0 = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="sopd-step-time-"))
    try:
        teacher = tiny.cached_tiny("teacher", args.size, "tiny", args.seed, args.cache_dir)
        student = tiny.cached_tiny("student", args.size, "tiny", args.seed, args.cache_dir)
        data = write_data(tmp / "data", args.records)
        rows: dict[str, list[dict]] = {"http": [], "local": []}
        t_start = time.perf_counter()
        with http_teacher(teacher, args.server, args.threads, tmp / "server.log") as url:
            address = {"http": url, "local": f"local:{teacher}"}
            before = teacher_batches(url)
            for r in range(args.rounds):
                order = ("http", "local") if r % 2 == 0 else ("local", "http")
                got = {mode: run_job(args, student, address[mode], data, tmp / f"round{r}-{mode}") for mode in order}
                if [x["n_tokens"] for x in got["http"]] != [x["n_tokens"] for x in got["local"]]:
                    print(f"warning: round {r}: the two modes scored different token counts; the comparison is not like for like")
                for mode in order:
                    rows[mode] += got[mode]
                med = {m: statistics.median(x["step_ms"] for x in got[m]) for m in order}
                print(f"round {r + 1}/{args.rounds} ({' then '.join(order)}): median step http {med['http']:.0f} ms, "
                      f"in-process {med['local']:.0f} ms", flush=True)
            per_batch = requests_per_batch(before, teacher_batches(url))
        wall = time.perf_counter() - t_start
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    def median(mode: str, key: str) -> float:
        vals = [x[key] for x in rows[mode] if x.get(key) is not None]
        return statistics.median(vals) if vals else float("nan")

    n = len(rows["http"])
    tokens = statistics.median(x["n_tokens"] for x in rows["http"])
    http_label = "HTTP (subprocess server)" if args.server == "process" else "HTTP (server thread)"
    print()
    print(f"Trainer step time, teacher over HTTP vs in-process: size {args.size} teacher + student, "
          f"{args.batch_size} prompts x {args.samples} answers x <= {args.max_new_tokens} tokens (median {tokens:.0f} answer tokens/step), "
          f"top-k {args.top_k}, CPU, {os.cpu_count()} cores; medians of {n} steps per mode ({args.rounds} rounds x {args.steps}, "
          f"{args.warmup} warm-up steps dropped per job); load average {load0[0]:.2f} at start, {os.getloadavg()[0]:.2f} at end; {wall:.0f} s.")
    print()
    print(f"| metric | {http_label} | in-process (`local:`) | HTTP / in-process |")
    print("| --- | ---: | ---: | ---: |")
    for key, label, unit in METRICS:
        h, loc = median("http", key), median("local", key)
        ratio = h / loc if loc else float("nan")
        suffix = f" ({unit})" if unit else ""
        fmt = "{:.1f}" if key in ("teacher_wait_ms",) else "{:.0f}"
        print(f"| {label}{suffix} | {fmt.format(h)} | {fmt.format(loc)} | {ratio:.2f} |")
    print()
    print(f"HTTP teacher: {per_batch:.2f} requests per device batch (its /metrics sopd_batch_requests; "
          f"{args.batch_size} prompts a micro-batch, one request each)")
    print()
    ratio = median("http", "step_ms") / median("local", "step_ms")
    print(f"SUMMARY step_time size={args.size} server={args.server} http_step_ms={median('http', 'step_ms'):.1f} "
          f"local_step_ms={median('local', 'step_ms'):.1f} ratio={ratio:.3f} "
          f"http_teacher_ms={median('http', 'teacher_ms'):.1f} local_teacher_ms={median('local', 'teacher_ms'):.1f} "
          f"http_wait_ms={median('http', 'teacher_wait_ms'):.1f} local_wait_ms={median('local', 'teacher_wait_ms'):.1f} "
          f"http_requests_per_batch={per_batch:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""sopd against TRL's `DistillationTrainer`, side by side in one run: median s/step and tokens/s.

    .venv/bin/python benchmarks/vs_trl.py                     # 2 rounds x 14 steps per side (~2.5 min idle)
    .venv/bin/python benchmarks/vs_trl.py --teacher-size m    # the larger teacher (31.8M)

Needs TRL (`pip install -e '.[bench]'`, never a runtime dependency). The setting of issue 6, on
TRL's own terms: a tiny Qwen3-VL teacher (~4.55M parameters) and a tiny Qwen2.5-VL student
(~0.62M) with the same tokenizer, 64 image prompts (224x224 synthetic scenes), batch 4, one sample
per prompt, 32 new tokens, sampling and loss temperature 2.0, generalised JSD beta 0.5 on all
tokens over the full vocabulary, AdamW lr 1e-4 constant (no warm-up), clip 1.0, fp32.
Five sides, each a real training job of `--steps` measured steps after `--warmup` ones:

- *TRL*: `trl.DistillationTrainer`, the teacher co-located in the trainer's process;
- *sopd local*: `sopd student train --teacher local:DIR --full-logprobs --method gkd --beta 0.5`
  (the teacher engine in the trainer's process, like TRL);
- *sopd HTTP*: the same with `--teacher http://...` against `sopd teacher serve` as a child
  process (its own interpreter, `--teacher-threads`; it competes for the same 2 cores), a fresh
  one per job, as TRL's job builds its teacher (a teacher shared by the jobs would hold every image,
  decoded and processed, from the second job on);
- *sopd local / HTTP async*: the two above with `--async-rollouts 1` (the next step's rollouts
  generated during this step, one step off-policy).

Threads: TRL gets `--threads`; sopd's trainers and served teacher their own defaults (the cores
split between the processes that compute, `--cpu-threads 0`), or `--sopd-threads` and
`--teacher-threads`, so that each side runs at its own placement in one run.

Placement: `shared` (the default) lets every process run on every core, so TRL and sopd each get
the whole machine. `split` gives the student's side the same hardware and the teacher service
its own, as in production, where the teacher runs on GPUs of its own: this process (TRL and its
co-located teacher, sopd's trainer, a `local:` teacher) on core 0, each served teacher on
core 1, one thread each. Then TRL has one core and sopd's HTTP sides two.

TRL feeds the student processor's pixel tensors to the teacher, so it runs only with a teacher of
patch 14 (a patch-16 teacher fails on the first step). So that every side does the same work,
ONE teacher model serves them all: the size-s Qwen3-VL preset with patch 14 and the
student's image-processor settings (the same image tokens as the student's). The real pair (patch
16 vs 14) runs only on the sopd sides; it is not what is timed here.

Step time: TRL, from `on_step_begin` to `on_step_end` (generation, both forwards, loss, backward,
optimizer); sopd, the trainer's own `step_ms` (rollouts, teacher, student forward/backward,
optimizer). Tokens/s: generated answer tokens per second of step time. The rounds alternate the
order of the sides, so drift in machine load hits all of them; medians over all measured steps.
Prints the load average at the start and the end, a markdown table, and a `SUMMARY ...` line.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from step_time import QUESTIONS, http_teacher, requests_per_batch, teacher_counters, write_data  # noqa: E402

from models import tiny  # noqa: E402
from student_worker.config import TrainConfig  # noqa: E402
from student_worker.metrics import read_jsonl  # noqa: E402
from student_worker.train import train  # noqa: E402

T = TypeVar("T")
SIDES = ("trl", "local", "http", "local-async", "http-async")
LABELS = {"trl": "TRL `DistillationTrainer`, co-located", "local": "sopd `--teacher local:DIR --full-logprobs`",
          "local-async": "sopd `--teacher local:DIR --full-logprobs --async-rollouts 1`",
          "http-async": "sopd `--teacher http://... --async-rollouts 1`",
          "http": "sopd `--teacher http://...` (`sopd teacher serve` child)"}
# The student: between the xs (0.24M) and s (4.0M) presets.
STUDENT_PRESET = tiny.SizePreset(hidden=128, layers=2, heads=4, kv_heads=2, intermediate=256,
                                 vision_hidden=48, vision_depth=2, vision_heads=2, vision_intermediate=96)


def _parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=2, help="rounds; each runs every side once, in rotating order")
    p.add_argument("--steps", type=int, default=14, help="measured steps per side per round")
    p.add_argument("--warmup", type=int, default=2, help="steps dropped at the start of each job")
    p.add_argument("--prompts", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--max-new-tokens", type=int, default=32)
    p.add_argument("--temperature", type=float, default=2.0)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads of TRL's trainer (default 2; 1 with --placement split)")
    p.add_argument("--sopd-threads", type=int, default=0,
                   help="torch intra-op threads of sopd's trainers (default 0: the trainer's own, --cpu-threads 0)")
    p.add_argument("--teacher-threads", type=int, default=0,
                   help="the HTTP teacher's torch threads (default 0: `sopd teacher serve`'s own, half the cores)")
    p.add_argument("--teacher-feature-cache", type=int, default=0, metavar="IMAGES",
                   help="the served teacher's --feature-cache-entries. 0 (the default) runs the vision tower on every "
                        "request, as TRL's co-located teacher does every step, also in a job longer than an epoch")
    p.add_argument("--teacher-size", default="s", choices=("s", "m"),
                   help="the teacher's preset: s (4.55M, TRL's peer setting) or m (the larger-teacher setting)")
    p.add_argument("--placement", default="shared", choices=("shared", "split"),
                   help="shared (the default): every process may run on every core. split: the student's hardware "
                        "alike, the teacher's apart, as a teacher service runs: this process (TRL with its co-located "
                        "teacher, sopd's trainer, a local teacher) on core 0 and each served teacher on core 1, one thread "
                        "each unless --threads / --sopd-threads / --teacher-threads say otherwise (Linux, 2+ cores)")
    p.add_argument("--sides", nargs="+", default=list(SIDES), choices=SIDES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--verbose", action="store_true", help="show the trainers' own output")
    args = p.parse_args(argv)
    if args.threads is None:
        args.threads = 1 if args.placement == "split" else 2
    if args.placement == "split":  # one core each: a wider team would only wait
        args.sopd_threads, args.teacher_threads = args.sopd_threads or 1, args.teacher_threads or 1
    return args


# ---------------------------------------------------------------------------------------------
# Models: the student preset above, and a patch-14 teacher both trainers can run
# ---------------------------------------------------------------------------------------------


def build_models(folder: Path, seed: int, teacher_size: str = "s") -> tuple[Path, Path]:
    """(teacher, student) folders: the Qwen3-VL teacher of `teacher_size` re-made with patch 14 and
    the student's image processor, and the Qwen2.5-VL student of STUDENT_PRESET."""
    import torch
    from transformers import AutoConfig

    from models.loading import VL_FAMILIES

    tiny.PRESETS["vs-trl"] = STUDENT_PRESET
    sizes, tiny.SIZES = tiny.SIZES, (*tiny.SIZES, "vs-trl")
    try:
        student = tiny.build_tiny("student", folder / "student", size="vs-trl", seed=seed)
    finally:
        tiny.SIZES = sizes
    base = tiny.build_tiny("teacher", folder / "teacher-p16", size=teacher_size, seed=seed)
    config = AutoConfig.from_pretrained(base)
    config.vision_config.patch_size = 14
    torch.manual_seed(seed)  # the new patch embedding's random init
    model = VL_FAMILIES["qwen3_vl"][1].from_pretrained(base, config=config, ignore_mismatched_sizes=True)
    teacher = folder / "teacher"
    model.save_pretrained(teacher)
    for name in ("tokenizer.json", "tokenizer_config.json", "chat_template.jinja", "generation_config.json", "sopd_preset.json"):
        if (base / name).exists():
            shutil.copy(base / name, teacher / name)
    shutil.copy(student / "preprocessor_config.json", teacher / "preprocessor_config.json")
    text = (teacher / "preprocessor_config.json").read_text().replace("Qwen2_5_VLProcessor", "Qwen3VLProcessor")
    (teacher / "preprocessor_config.json").write_text(text)
    return teacher, student


def n_parameters(folder: Path) -> int:
    from models.loading import load_model

    return sum(p.numel() for p in load_model(str(folder)).parameters())


# ---------------------------------------------------------------------------------------------
# The sides
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _quiet(verbose: bool):
    sink = io.StringIO()
    with contextlib.ExitStack() as stack:
        if not verbose:
            stack.enter_context(contextlib.redirect_stdout(sink))
            stack.enter_context(contextlib.redirect_stderr(sink))
        try:
            yield sink
        except Exception:
            sys.stderr.write(sink.getvalue()[-4000:])
            raise


def run_sopd(args, teacher_address: str, student: Path, data: Path, out: Path, async_rollouts: int = 0) -> list[dict]:
    """One `sopd student train` job; per measured step {"step_s", "tokens", "loss"}."""
    cfg = TrainConfig(
        model=str(student), teacher=teacher_address, data=str(data), out=str(out),
        method="gkd", beta=0.5, temperature=args.temperature, sample_temperature=args.temperature,
        full_logprobs=True, batch_size=args.batch_size, samples_per_prompt=1, max_new_tokens=args.max_new_tokens,
        lr=1e-4, schedule="constant", warmup=0.0, max_grad_norm=1.0, weight_decay=0.0, cpu_threads=args.sopd_threads,
        max_steps=args.warmup + args.steps, seed=args.seed, progress=False, keep_last=1, async_rollouts=async_rollouts,
    )
    with _quiet(args.verbose) as sink:
        code = train(cfg)
    if code != 0:
        raise RuntimeError(f"sopd with --teacher {teacher_address} exited {code}:\n{sink.getvalue()[-3000:]}")
    rows = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    shutil.rmtree(out, ignore_errors=True)
    return [{"step_s": r["step_ms"] / 1e3, "tokens": r["n_tokens"], "loss": r["loss"], "rollout_s": r["rollout_ms"] / 1e3,
             "wait_s": r["teacher_wait_ms"] / 1e3, "cpu_s": r["cpu_ms"] / 1e3} for r in rows[args.warmup:]]


@contextlib.contextmanager
def probe_at_step(metrics: Path, step: int, probe: Callable[[], T]) -> Iterator[list[T]]:
    """Yields a list that gets `probe()` once the job's `metrics` (its metrics.jsonl, line-buffered)
    holds `step` train rows, i.e. as step `step` + 1 begins; at once for step 0."""
    got: list[T] = []
    done = threading.Event()

    def rows() -> int:
        try:
            lines = metrics.read_text().splitlines()
        except FileNotFoundError:
            return 0
        n = 0
        for line in lines:
            try:
                n += json.loads(line).get("kind") == "train"
            except json.JSONDecodeError:  # a line being written
                pass
        return n

    def watch() -> None:
        while rows() < step:
            if done.wait(0.02):
                return
        got.append(probe())

    thread = threading.Thread(target=watch, name="probe-at-step", daemon=True)
    thread.start()
    try:
        yield got
    finally:
        done.set()
        thread.join()
    if not got:
        raise RuntimeError(f"{metrics}: the job ended before its step {step + 1}")


def trl_dataset(data: Path, n: int):
    from datasets import Dataset
    from PIL import Image

    rows = []
    for i in range(n):
        with Image.open(data.parent / "images" / f"scene{i}.png") as img:
            rows.append({"prompt": [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": QUESTIONS[i % 4]}]}],
                         "images": [img.convert("RGB")]})
    return Dataset.from_list(rows)


def run_trl(args, teacher: Path, student: Path, data: Path, out: Path) -> list[dict]:
    """One `trl.DistillationTrainer` job on the same models and prompts."""
    import torch
    from transformers import TrainerCallback
    from trl import DistillationConfig, DistillationTrainer

    from models.loading import load_model, load_processor

    class StepTimes(TrainerCallback):
        def __init__(self):
            self.times: list[float] = []
            self.cpu: list[float] = []

        def on_step_begin(self, *a, **k):
            self.t0, self.cpu0 = time.perf_counter(), time.process_time()

        def on_step_end(self, *a, **k):
            self.times.append(time.perf_counter() - self.t0)
            self.cpu.append(time.process_time() - self.cpu0)

    config = DistillationConfig(
        output_dir=str(out), per_device_train_batch_size=args.batch_size, gradient_accumulation_steps=1,
        max_steps=args.warmup + args.steps, learning_rate=1e-4, lr_scheduler_type="constant", warmup_steps=0,
        weight_decay=0.0, max_grad_norm=1.0, temperature=args.temperature, beta=0.5, top_k=0, top_p=1.0,
        max_completion_length=args.max_new_tokens, logging_steps=1, save_strategy="no", report_to=[],
        use_cpu=True, bf16=False, fp16=False, seed=args.seed, dataloader_num_workers=0, disable_tqdm=True,
    )
    times = StepTimes()
    with _quiet(args.verbose):
        trainer = DistillationTrainer(
            model=load_model(str(student), dtype="float32"), teacher_model=load_model(str(teacher), dtype="float32"),
            args=config, train_dataset=trl_dataset(data, args.prompts), processing_class=load_processor(str(student)),
            callbacks=[times],
        )
        trainer.train()
    logs = [h for h in trainer.state.log_history if "loss" in h and "completions/mean_length" in h]
    shutil.rmtree(out, ignore_errors=True)
    del trainer
    torch.set_num_threads(args.threads)  # the Trainer may have changed it
    rows = [{"step_s": t, "tokens": h["completions/mean_length"] * args.batch_size, "loss": h["loss"], "cpu_s": c}
            for t, c, h in zip(times.times, times.cpu, logs)]
    return rows[args.warmup:]


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    args = _parse(argv)
    try:
        import trl
    except ImportError:
        print("benchmarks/vs_trl.py needs TRL: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    import torch
    from transformers.utils import logging as hf_logging

    if not args.verbose:
        hf_logging.disable_progress_bar()
        hf_logging.set_verbosity_error()
    teacher_core = None
    if args.placement == "split":
        cores = sorted(os.sched_getaffinity(0))
        if len(cores) < 2:
            print(f"--placement split needs 2 cores, this process has {len(cores)}", file=sys.stderr)
            return 2
        os.sched_setaffinity(0, {cores[0]})  # every thread it starts from here on inherits it
        teacher_core = {cores[1]}
    torch.set_num_threads(args.threads)
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    load0 = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="sopd-vs-trl-"))
    rows: dict[str, list[dict]] = {s: [] for s in args.sides}
    http = any(s.startswith("http") for s in args.sides)
    first_loss: dict[str, float] = {}
    try:
        with _quiet(args.verbose):
            teacher, student = build_models(tmp / "models", args.seed, args.teacher_size)
        data = write_data(tmp / "data", args.prompts)
        t_start = time.perf_counter()
        batches = [0.0, 0.0]  # the served teachers' device batches and the requests in them, over every HTTP job
        # split: each served teacher on its core, set as it spawns (before it starts a thread)
        pin = (lambda proc: os.sched_setaffinity(proc.pid, teacher_core)) if teacher_core else None
        for r in range(args.rounds):
            order = args.sides[r % len(args.sides):] + args.sides[: r % len(args.sides)]
            for side in order:
                out = tmp / f"round{r}-{side}"
                if side == "trl":
                    got = run_trl(args, teacher, student, data, out)
                elif side.startswith("http"):
                    # A teacher of its own per job, as TRL's job builds its own: a shared one would
                    # hold every image (decoded and processed) from the second job on.
                    with http_teacher(teacher, "process", args.teacher_threads, out.with_suffix(".server.log"),
                                      ["--feature-cache-entries", str(args.teacher_feature_cache)], on_spawn=pin) as url:
                        start = teacher_counters(url)
                        # its CPU from the end of the warm-up steps (a fresh process's first
                        # forwards cost more) to the end of the job, per batch of prompts it scored
                        # meanwhile (async: the first measured step's may be scored before it begins)
                        with probe_at_step(out / "metrics.jsonl", args.warmup, lambda: teacher_counters(url)) as at_warmup:
                            got = run_sopd(args, url, student, data, out, async_rollouts=int(side.endswith("-async")))
                        end = teacher_counters(url)
                    (cpu0, _, requests0), (cpu1, _, requests1) = at_warmup[0], end
                    teacher_cpu = (cpu1 - cpu0) / max((requests1 - requests0) / args.batch_size, 1.0)
                    batches = [batches[0] + end[1] - start[1], batches[1] + end[2] - start[2]]
                    for x in got:
                        x["teacher_cpu_s"] = teacher_cpu
                        x["cpu_s"] += teacher_cpu
                else:
                    got = run_sopd(args, f"local:{teacher}", student, data, out, async_rollouts=int(side.endswith("-async")))
                rows[side] += got
                first_loss.setdefault(side, got[0]["loss"] if got else float("nan"))
                parts = "".join(f", {key.removesuffix('_s')} {statistics.median(x[key] for x in got):.3f} s"
                                for key in ("rollout_s", "wait_s") if key in got[0])
                print(f"round {r + 1}/{args.rounds} {side}: median {statistics.median(x['step_s'] for x in got):.3f} s/step{parts}, "
                      f"{statistics.median(x['tokens'] for x in got):.0f} tokens/step", flush=True)
        per_batch = requests_per_batch((0.0, 0.0), tuple(batches)) if http else float("nan")
        wall = time.perf_counter() - t_start
        sizes = {"teacher": n_parameters(teacher), "student": n_parameters(student)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    def med(side: str, key: str) -> float:
        return statistics.median(x[key] for x in rows[side])

    step = {s: med(s, "step_s") for s in args.sides}
    cpu = {s: med(s, "cpu_s") for s in args.sides}
    cores = os.cpu_count() or 1
    # the cores each side may use: split gives TRL and a local teacher's side one, an HTTP side two
    avail = {s: (2 if s.startswith("http") else 1) if args.placement == "split" else cores for s in args.sides}

    def bound(s: str) -> float:
        """The step if every core the side may use computed all the time: its CPU over them, or for
        a split HTTP side (trainer and teacher on a core each) the busier of the two."""
        if args.placement == "split" and s.startswith("http"):
            teacher_cpu = med(s, "teacher_cpu_s")
            return max(cpu[s] - teacher_cpu, teacher_cpu)
        return cpu[s] / avail[s]
    tok_s = {s: statistics.median(x["tokens"] / x["step_s"] for x in rows[s]) for s in args.sides}
    base = step.get("trl")
    threads = f"threads: TRL {args.threads}, sopd's trainer {args.sopd_threads or 'its default'}"
    if http:
        threads += (f", the HTTP teacher {args.teacher_threads or 'its default'} (vision-tower cache "
                    f"{args.teacher_feature_cache or 'off: every request runs it, as TRL does'})")
    if args.placement == "split":
        threads += "; placement split: TRL and sopd's trainer on core 0, each served teacher on core 1"
    print()
    print(f"sopd vs TRL {trl.__version__} `DistillationTrainer`: tiny Qwen3-VL teacher ({sizes['teacher'] / 1e6:.2f}M, patch 14) and "
          f"Qwen2.5-VL student ({sizes['student'] / 1e6:.2f}M), same tokenizer; {args.prompts} image prompts, batch {args.batch_size}, "
          f"1 sample/prompt, {args.max_new_tokens} new tokens, temperature {args.temperature}, generalised JSD beta 0.5 on all tokens, "
          f"full vocabulary, AdamW 1e-4 constant, fp32, {threads}, CPU ({os.cpu_count()} cores); medians of "
          f"{len(next(iter(rows.values())))} steps per side ({args.rounds} rounds x {args.steps}, {args.warmup} warm-up steps dropped per job); "
          f"load average {load0[0]:.2f} at start, {os.getloadavg()[0]:.2f} at end; {wall:.0f} s.")
    print()
    print("| | median s/step | generated tok/s | step time vs TRL | CPU s/step | cores busy | first-step loss |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for s in args.sides:
        ratio = f"{step[s] / base:.2f}x" if base else "-"
        print(f"| {LABELS[s]} | {step[s]:.3f} | {tok_s[s]:.0f} | {ratio} | {cpu[s]:.3f} | {cpu[s] / step[s]:.2f} of {avail[s]} | {first_loss[s]:.3f} |")
    print()
    print("CPU s/step: the CPU time of every process of a side, median over steps: the trainer's threads, and a served "
          "teacher's CPU from the end of the warm-up steps to the end of the job (its /metrics process_cpu_seconds_total) "
          "per batch of prompts it scored meanwhile; "
          "cores busy = CPU s/step over the step's time")
    if base:  # no overlap can beat the machine: the step if every core computed all of it
        how = "CPU s/step / cores" if args.placement == "shared" else "split: the busier of its trainer's core and its teacher's"
        print(f"the step with every core busy all the time ({how}): " + ", ".join(
            f"{s} {bound(s):.3f} s ({bound(s) / base:.2f}x TRL)" for s in args.sides if s != "trl"))
    print()
    if http:
        print(f"HTTP teacher: {per_batch:.2f} requests per device batch (its /metrics sopd_batch_requests; "
              f"batch {args.batch_size}, one request per prompt)")
        print()
    if base:  # the targets: HTTP <= 0.6x, local <= 0.8x of TRL's step
        for side, target in (("http-async", 0.6), ("local-async", 0.8), ("http", 0.6), ("local", 0.8)):
            if side in step:
                print(f"target {side} <= {target}x TRL: {step[side] / base:.3f}x, {'met' if step[side] / base <= target else 'NOT met'}")
        print()
    key = {s: s.replace("-", "_") for s in args.sides}
    summary = " ".join(f"{key[s]}_s_per_step={step[s]:.3f} {key[s]}_tok_s={tok_s[s]:.0f} {key[s]}_cpu_s={cpu[s]:.3f}" for s in args.sides)
    ratios = " ".join(f"{key[s]}_vs_trl={step[s] / base:.3f}" for s in args.sides if base and s != "trl")
    per = f" http_requests_per_batch={per_batch:.2f}" if http else ""
    print(f"SUMMARY vs_trl {summary} {ratios}{per}".rstrip())
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The rollouts' two generation engines side by side in one run: sopd's decode loop over the Hugging
Face model (`--rollout-engine hf`) and vLLM in the trainer's process (`--rollout-engine vllm`).

    .venv-vllm/bin/python benchmarks/rollout_engines.py                      # the full table (long)
    .venv-vllm/bin/python benchmarks/rollout_engines.py --sizes s --prompts 8 --new-tokens 16 --step-sizes s --steps 2

Runs in the venv of `make vllm-env` (both engines are there). For each student preset (`s`, and
`wide`: Qwen2.5-VL-3B's text widths, 4 layers, random weights; `sopd models tiny --size wide`):

1. **generation**: the same prompts (synthetic 224x224 scenes of the navigation task, one image
   each), the same sampling settings (temperature 1, top-p 1, the suppressed ids the trainer
   uses, EOS off so that both engines generate exactly --new-tokens per answer), at each
   --prompts count: generated tokens / s of each engine, timed around one call after a warm-up
   call. vLLM's start-up (engine build, profiling, KV-cache allocation) is printed apart: a
   trainer pays it once.
2. **sync**: the milliseconds of pushing the trainer's weights into the engine (median of 3), and
   the on-policy gap right after a push: mean |log q_vllm - log q_trainer| of the sampled tokens.
3. **SOPD step** (--step-sizes): the real trainer (`student_worker.train.train`, method sopd, a
   local `s` teacher, the same data, seed and batch) once per engine: the medians of its own
   per-step `rollout_ms`, `sync_ms` and `step_ms` after --warmup steps. The engines draw
   different samples from the same seeds (each its own generator), so their answers differ in
   length: the step time per answer token is printed beside the step time.
4. **learning** (--learn-seeds): does SOPD learn alike with either engine? The demo's SOPD
   settings (sopd, tau auto, the default w, no SFT term, 2 samples a prompt, lr 3e-4) shortened
   to --learn-steps updates, with every step on the student's own samples (the demo samples on a
   quarter of them) so that the engine is used at every step; the `s` student (vLLM's CPU
   attention refuses the demo's xs student, head_dim 16) and a local `s` teacher; one run per
   seed and engine. Compared: the held-out loss (the divergence on the reference answers of
   held-out scenes, `eval_loss`) after the last update, mean and standard error over the seeds,
   and the paired difference in its standard errors.

Threads: one process, torch's threads are both engines' (vLLM's CPU backend binds them once).
Prints a markdown table per part and ratio lines `vllm/hf` measured in this run.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("VLLM_ENABLE_V1_MULTIPROCESSING", "0")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import torch  # noqa: E402

from models import tiny  # noqa: E402
from models.loading import load_model, load_processor  # noqa: E402
from models.sampling import processed_logprobs  # noqa: E402
from models.special_tokens import forbidden_answer_ids  # noqa: E402
from models.vllm_engine import VllmSettings  # noqa: E402
from step_time import write_data  # noqa: E402
from student_worker.config import TrainConfig  # noqa: E402
from student_worker.data import load_records  # noqa: E402
from student_worker.metrics import read_jsonl  # noqa: E402
from student_worker.rollout import SamplingConfig, answer_logits, build_answer_batch, render_prompt, rollout_seed  # noqa: E402
from student_worker.rollout_engine import HFEngine, VllmEngine  # noqa: E402
from student_worker.train import train  # noqa: E402


def _parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="*", default=["s", "wide"], help="student presets for generation and sync (none: skip)")
    p.add_argument("--prompts", nargs="+", type=int, default=[8, 32, 128], help="prompts per generation call")
    p.add_argument("--new-tokens", type=int, default=160, help="tokens generated per answer")
    p.add_argument("--step-sizes", nargs="*", default=["wide"], help="student presets for the SOPD step part (none: skip)")
    p.add_argument("--steps", type=int, default=3, help="measured SOPD steps per engine")
    p.add_argument("--warmup", type=int, default=1, help="SOPD steps before measuring")
    p.add_argument("--step-batch", type=int, default=2, help="prompts per SOPD step")
    p.add_argument("--step-samples", type=int, default=4, help="answers sampled per prompt in the SOPD step")
    p.add_argument("--step-new-tokens", type=int, default=160, help="longest sampled answer in the SOPD step")
    p.add_argument("--learn-seeds", type=int, default=3, help="seeds per engine of the learning part (0: skip)")
    p.add_argument("--learn-steps", type=int, default=30, help="updates per learning run")
    p.add_argument("--memory", type=float, default=0.4, help="--vllm-gpu-memory-utilization (on the CPU: the share of RAM)")
    p.add_argument("--dtype", default="float32")
    return p.parse_args(argv)


def prompts_for(processor, records, n):
    rendered = [render_prompt(r, processor) for r in records]
    return [rendered[i % len(rendered)] for i in range(n)]


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def generation(args, size: str, data: Path) -> tuple[list[dict], dict]:
    student = tiny.cached_tiny("student", size)
    hf = load_model(str(student)).eval()
    processor = load_processor(str(student))
    records = load_records(str(data))
    sampling = SamplingConfig(n=1, temperature=1.0, max_new_tokens=args.new_tokens, eos_ids=(), pad_id=0,
                              suppress_ids=tuple(sorted(forbidden_answer_ids(processor.tokenizer))))
    (engine, startup_s) = timed(lambda: VllmEngine(str(student), VllmSettings(gpu_memory_utilization=args.memory, max_model_len=2048,
                                                                              dtype=args.dtype),
                                                   hf=hf, processor=processor, sampling=sampling, seed=0, device=torch.device("cpu")))
    hf_engine = HFEngine()
    warm = prompts_for(processor, records, 2)
    small = SamplingConfig(**{**vars(sampling), "max_new_tokens": 4})
    for e in (hf_engine, engine):
        e.generate(hf, warm, small, [1, 2])
    rows = []
    for n in args.prompts:
        prompts = prompts_for(processor, records, n)
        seeds = [rollout_seed(0, 0, i) for i in range(n)]
        row = {"size": size, "prompts": n}
        for e in (hf_engine, engine):
            out, s = timed(lambda: e.generate(hf, prompts, sampling, seeds))
            tokens = sum(len(a) for answers in out.answers for a in answers)
            assert tokens == n * args.new_tokens, (e.name, tokens)
            row[e.name] = tokens / s
        rows.append(row)
        print(f"  {size} x{n}: hf {row['hf']:.1f} tok/s, vllm {row['vllm']:.1f} tok/s", flush=True)
    # sync: push the same weights 3 times; then the gap of one call right after the last push
    sync_ms = statistics.median(engine.sync(hf, 1) for _ in range(3))
    prompts = prompts_for(processor, records, 4)
    out = engine.generate(hf, prompts, SamplingConfig(**{**vars(sampling), "max_new_tokens": 32}), [5, 6, 7, 8])
    batch = build_answer_batch(prompts, out.answers, 0, "cpu")
    with torch.no_grad():
        mine = processed_logprobs(answer_logits(hf, batch), batch.targets, sampling.suppress_ids, sampling.temperature)
    theirs = torch.tensor([lp for per_prompt in out.logprobs for lps in per_prompt for lp in lps])
    info = {"size": size, "params": sum(p.numel() for p in hf.parameters()), "startup_s": startup_s, "sync_ms": sync_ms,
            "gap": float((mine - theirs).abs().mean())}
    engine.close()
    return rows, info


def sopd_step(args, size: str, data: Path, engine: str, out: Path) -> dict:
    cfg = TrainConfig(
        model=str(tiny.cached_tiny("student", size)), teacher=f"local:{tiny.cached_tiny('teacher', 's')}", data=str(data),
        out=str(out), method="sopd", max_steps=args.warmup + args.steps, batch_size=args.step_batch,
        samples_per_prompt=args.step_samples,
        max_new_tokens=args.step_new_tokens, lr=1e-5, seed=0, progress=False, keep_last=1, rollout_engine=engine,
        vllm_gpu_memory_utilization=args.memory, vllm_max_model_len=2048,
    )
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        code = train(cfg)
    if code != 0:
        raise RuntimeError(f"the {engine} run exited {code}:\n{sink.getvalue()[-3000:]}")
    rows = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "train"][args.warmup:]
    med = {k: statistics.median(r[k] for r in rows) if rows[0].get(k) is not None else None
           for k in ("rollout_ms", "sync_ms", "step_ms", "n_tokens")}
    med["gap"] = max(r["rollout_logprob_gap"] for r in rows) if engine == "vllm" else None
    return med


def learning_run(args, data: Path, heldout: Path, engine: str, seed: int, out: Path) -> float:
    cfg = TrainConfig(
        model=str(tiny.cached_tiny("student", "s")), teacher=f"local:{tiny.cached_tiny('teacher', 's')}", data=str(data),
        eval_data=str(heldout), eval_answers="reference", out=str(out), method="sopd", max_steps=args.learn_steps,
        batch_size=4, samples_per_prompt=2, max_new_tokens=32, lr=3e-4, sft_weight=0.0, seed=seed, progress=False, keep_last=1,
        rollout_engine=engine, vllm_gpu_memory_utilization=args.memory, vllm_max_model_len=2048,
    )
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        code = train(cfg)
    if code != 0:
        raise RuntimeError(f"the {engine} run exited {code}:\n{sink.getvalue()[-3000:]}")
    evals = [r for r in read_jsonl(out / "metrics.jsonl") if r["kind"] == "eval"]
    return evals[-1]["eval_loss"]


def mean_se(xs: list[float]) -> tuple[float, float]:
    return statistics.mean(xs), (statistics.stdev(xs) / len(xs) ** 0.5 if len(xs) > 1 else float("nan"))


def main(argv=None) -> int:
    args = _parse(argv)
    print(f"load average at start: {os.getloadavg()}; torch threads {torch.get_num_threads()}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        data = write_data(Path(tmp) / "data", 16)
        table, infos = [], []
        for size in args.sizes:
            rows, info = generation(args, size, data)
            table += rows
            infos.append(info)
        if table:
            print(f"\n### Generation: tokens/s, {args.new_tokens} new tokens per answer, {args.dtype}\n")
            print("| student | prompts | hf (sopd decode loop) | vllm | vllm / hf |")
            print("|---|---:|---:|---:|---:|")
            for r in table:
                print(f"| {r['size']} | {r['prompts']} | {r['hf']:,.1f} | {r['vllm']:,.1f} | {r['vllm'] / r['hf']:.2f}x |")
            print("\n### Weight sync into vLLM, and the on-policy gap right after it\n")
            print("| student | parameters | vLLM start-up | sync (median of 3) | gap, mean abs log-prob |")
            print("|---|---:|---:|---:|---:|")
            for i in infos:
                print(f"| {i['size']} | {i['params'] / 1e6:.1f}M | {i['startup_s']:.1f} s | {i['sync_ms']:.0f} ms | {i['gap']:.2e} |")
        steps = []
        for size in args.step_sizes:
            for engine in ("hf", "vllm"):
                steps.append((size, engine, sopd_step(args, size, data, engine, Path(tmp) / f"run-{size}-{engine}")))
        if steps:
            print(f"\n### SOPD step ({args.step_batch} prompts x {args.step_samples} samples, <= {args.step_new_tokens} new "
                  f"tokens, medians of {args.steps} steps after {args.warmup})\n")
            print("| student | engine | answer tokens / step | rollout | sync | step | step per answer token | gap (max) |")
            print("|---|---|---:|---:|---:|---:|---:|---:|")
            for size, engine, m in steps:
                sync = f"{m['sync_ms']:.0f} ms" if m["sync_ms"] is not None else "-"
                gap = f"{m['gap']:.1e}" if m["gap"] is not None else "-"
                print(f"| {size} | {engine} | {m['n_tokens']:.0f} | {m['rollout_ms']:.0f} ms | {sync} | {m['step_ms']:.0f} ms | "
                      f"{m['step_ms'] / m['n_tokens']:.0f} ms | {gap} |")
        learned = {}
        if args.learn_seeds:
            heldout = write_data(Path(tmp) / "heldout", 24, first=1000)
            for seed in range(args.learn_seeds):
                for engine in ("hf", "vllm"):
                    loss = learning_run(args, data, heldout, engine, seed, Path(tmp) / f"learn-{engine}-{seed}")
                    learned.setdefault(engine, []).append(loss)
                    print(f"  learning seed {seed} {engine}: held-out loss {loss:.4f}", flush=True)
            print(f"\n### Learning: held-out loss after {args.learn_steps} SOPD updates (s student), {args.learn_seeds} seeds\n")
            print("| engine | held-out loss, mean +- SE | per seed |")
            print("|---|---:|---|")
            for engine, xs in learned.items():
                m, se = mean_se(xs)
                print(f"| {engine} | {m:.4f} +- {se:.4f} | {', '.join(f'{x:.4f}' for x in xs)} |")
        print()
        for r in table:
            print(f"RATIO generation {r['size']} x{r['prompts']}: vllm/hf {r['vllm'] / r['hf']:.2f}x")
        for size in args.step_sizes:
            hf_ms = next(m["step_ms"] for s, e, m in steps if s == size and e == "hf")
            vl_ms = next(m["step_ms"] for s, e, m in steps if s == size and e == "vllm")
            hf_tok = next(m["n_tokens"] for s, e, m in steps if s == size and e == "hf")
            vl_tok = next(m["n_tokens"] for s, e, m in steps if s == size and e == "vllm")
            print(f"RATIO SOPD step {size}: hf/vllm {hf_ms / vl_ms:.2f}x faster with vllm "
                  f"({(hf_ms / hf_tok) / (vl_ms / vl_tok):.2f}x per answer token: the engines sample different answers)")
    if learned:
        diffs = [a - b for a, b in zip(learned["vllm"], learned["hf"])]
        m, se = mean_se(diffs)
        print(f"RATIO learning: vllm - hf held-out loss {m:+.4f} (paired SE {se:.4f}, {abs(m) / se if se else float('inf'):.2f} SE)")
    print(f"load average at end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

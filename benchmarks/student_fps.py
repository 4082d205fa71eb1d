"""Frames per second and end-to-end latency of the student in service (`sopd student serve`):
image in -> action out, at batch 1 and under concurrent load, next to the paper's robot figures.

What is measured
- A real server (`sopd.student_serve.background_server`: uvicorn on 127.0.0.1, bearer token on)
  serving a tiny random Qwen2.5-VL student (`models.tiny`, `--size`, the real Qwen2.5-VL image
  processor), on this machine's CPU, float32.
- The frame: a synthetic corridor scene (task/synth.py) rendered at `--image-size` pixels, PNG,
  base64 in the JSON body, sent whole with every request (a robot sends each new frame).
- Latency: on the client, from sending the request to holding the parsed action (JSON encode,
  socket, body read and checks, bounded image decode, the student's rendering, the batcher's wait,
  greedy generation, parse, reply). FPS: frames answered / wall time.
- Batch 1: one request at a time (`--concurrency 1`). Under load: C clients, each sending its next
  frame as soon as its last is answered; the server batches what arrives together
  (`--max-batch`, `--max-wait-ms`).
- The answer length: a random student never stops on its own, so every frame generates exactly
  `--max-new-tokens` tokens; the default is the length of the scene's reference answer in the
  student's tokenizer plus its EOS (what a trained student writes), so the work per frame is a
  real answer's.
- What it means for a 3B student: this CPU's float32 matmul throughput and memory bandwidth are
  measured on the same threads, and a roofline bound for Qwen2.5-VL-3B (3.75B parameters, 0.67B
  of them the vision tower, bf16 weights) follows: prefill at the measured FLOP/s, each answer
  token at least one read of the language model's weights at the measured bandwidth, with the
  answer's length in the real Qwen vocabulary. A bound, not a measurement: real kernels do worse.

- Engines (`--engines hf vllm`): the same frames through `sopd student serve --engine hf` (whole
  batches of one `generate` call) and then `--engine vllm` (vLLM's async engine, continuous
  batching), each server started, warmed up and measured in turn, in one run.

Run: `.venv/bin/python benchmarks/student_fps.py [--size s] [--requests 16] [--concurrency 1 4 8] [--write docs/RESULTS.md]`;
both engines: `.venv-vllm/bin/python benchmarks/student_fps.py --engines hf vllm` (the venv of `make vllm-env`)
"""

from __future__ import annotations

import argparse
import base64
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BEGIN, END = "<!-- student_fps:begin -->", "<!-- student_fps:end -->"
PAPER_FPS, PAPER_LATENCY_S = 0.984, 2.74  # the paper's Scout Mini deployment of its 3B student
QWEN25_VL_3B = {"params": 3.75e9, "vision_params": 0.67e9, "bytes_per_param": 2}  # bf16


@dataclass
class Load:
    """What one load level measured: client-side latencies, the batch each frame ran in, the actions."""

    concurrency: int
    wall_s: float = 0.0
    latencies: list[float] = field(default_factory=list)
    batch_sizes: list[int] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)
    answer_tokens: list[int] = field(default_factory=list)
    actions: list[str | None] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return len(self.latencies)

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s

    def percentile(self, q: float) -> float:
        xs = sorted(self.latencies)
        return xs[min(len(xs) - 1, int(q * len(xs)))]


def measure(url: str, token: str | None, image: bytes, *, requests: int, concurrency: int) -> Load:
    """`requests` frames through `POST /v1/act`, `concurrency` clients in flight."""
    body = {"image": base64.b64encode(image).decode()}
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    load, lock, left = Load(concurrency), threading.Lock(), [requests]

    def client() -> None:
        with httpx.Client(base_url=url, headers=headers, timeout=600) as http:
            while True:
                with lock:
                    if left[0] == 0:
                        return
                    left[0] -= 1
                t0 = time.perf_counter()
                r = http.post("/v1/act", json=body)
                dt = time.perf_counter() - t0
                r.raise_for_status()
                reply = r.json()
                with lock:
                    load.latencies.append(dt)
                    load.batch_sizes.append(reply["batch_size"])
                    load.compute_ms.append(reply["compute_ms"])
                    load.answer_tokens.append(reply["answer_tokens"])
                    load.actions.append(reply["action"])

    threads = [threading.Thread(target=client) for _ in range(concurrency)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    load.wall_s = time.perf_counter() - t0
    return load


def cpu_roofline(threads: int) -> tuple[float, float]:
    """(float32 matmul FLOP/s, memory copy bandwidth in bytes/s) of this CPU with `threads` torch threads."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    a @ b
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < 1.0:
        a @ b
        n += 1
    flops = n * 2 * 1024**3 / (time.perf_counter() - t0)
    src = torch.empty(64 * 2**20, dtype=torch.float32)  # 256 MiB, far above any cache
    dst = torch.empty_like(src)
    dst.copy_(src)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < 1.0:
        dst.copy_(src)
        n += 1
    bandwidth = n * 2 * src.numel() * 4 / (time.perf_counter() - t0)  # read + write
    return flops, bandwidth


def bound_3b(prompt_tokens: int, image_tokens: int, answer_tokens: int, flops: float, bandwidth: float) -> tuple[float, float]:
    """(prefill seconds, decode seconds) of one frame for Qwen2.5-VL-3B on this CPU, a lower bound:
    the vision tower on its patches (4 per merged image token) and the language model on the prompt
    at `flops`; each answer token at least one read of the language model's weights at `bandwidth`."""
    p = QWEN25_VL_3B
    lm = p["params"] - p["vision_params"]
    prefill = (2 * p["vision_params"] * 4 * image_tokens + 2 * lm * prompt_tokens) / flops
    decode = answer_tokens * max(lm * p["bytes_per_param"] / bandwidth, 2 * lm / flops)
    return prefill, decode


def _parse(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="s", choices=["xs", "s", "m", "wide"],
                    help="tiny student size (s = ~4M parameters; wide = Qwen2.5-VL-3B's text widths, 4 layers, 312M)")
    ap.add_argument("--engines", nargs="+", default=["hf"], choices=["hf", "vllm"],
                    help="serving engines, measured one after the other on the same frames: hf (batches of one generate call) "
                         "and/or vllm (vLLM's async engine, continuous batching; needs vllm, and a size other than xs)")
    ap.add_argument("--vllm-memory", type=float, default=0.15, help="vllm: the engine's share of RAM on the CPU (GPU memory on a GPU)")
    ap.add_argument("--image-size", type=int, default=448, help="side of the square frame (448: 256 image tokens for Qwen2.5-VL)")
    ap.add_argument("--requests", type=int, default=16, help="frames per load level")
    ap.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 8], help="clients in flight; the first is the batch-1 row")
    ap.add_argument("--max-new-tokens", type=int, default=None, help="tokens per answer (default: the reference answer's, + EOS)")
    ap.add_argument("--max-batch", type=int, default=8)
    ap.add_argument("--max-wait-ms", type=float, default=20.0)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", os.cpu_count() or 1)),
                    help="torch threads of the server's generating thread (default $OMP_NUM_THREADS, else all cores)")
    ap.add_argument("--cache-dir", default=None, help="where the tiny student is built ('tmp': a fresh folder)")
    ap.add_argument("--write", type=Path, default=None, help="markdown file to write the section into (between markers)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    from compare_methods import write_section
    from models.tiny import cached_tiny
    from models.tiny_tokenizer import build_tokenizer
    from sopd.student_serve import StudentServeConfig, background_server
    from student_worker.policy import PolicyConfig, StudentPolicy
    from task.answer import format_answer
    from task.render import png_bytes
    from task.scenes import reference_answer
    from task.synth import scene_at

    cache = tempfile.mkdtemp(prefix="sopd-fps-") if args.cache_dir == "tmp" else args.cache_dir
    model = cached_tiny("student", args.size, cache_dir=cache)
    scene = scene_at(0, "Move Forward Left", seed=0)
    image = png_bytes(scene, args.image_size)
    reference = format_answer(reference_answer(scene))
    probe = StudentPolicy(PolicyConfig(str(model)))  # for token counts only
    prompt = probe.prepare(image)
    image_tokens = int((prompt.input_ids == probe.model.config.image_token_id).sum())
    answer_tokens = args.max_new_tokens or len(probe.tokenizer(reference, add_special_tokens=False)["input_ids"]) + 1
    n_params = sum(p.numel() for p in probe.model.parameters())
    del probe
    qwen_answer_tokens = len(build_tokenizer("student", "qwen")(reference, add_special_tokens=False)["input_ids"]) + 1

    token = "bench-token"
    by_engine: dict[str, list[Load]] = {}
    for engine in args.engines:
        vllm = None
        if engine == "vllm":
            from models.vllm_engine import VllmSettings

            vllm = VllmSettings(gpu_memory_utilization=args.vllm_memory, max_model_len=prompt.length + answer_tokens + 64, dtype="float32")
        config = StudentServeConfig(PolicyConfig(str(model), dtype="float32", max_new_tokens=answer_tokens), port=0, token=token,
                                    max_batch=args.max_batch, max_wait_ms=args.max_wait_ms, threads=args.threads, engine=engine, vllm=vllm)
        loads = by_engine[engine] = []
        with background_server(config, ready_timeout=600) as server:
            measure(server.url, token, image, requests=2, concurrency=1)  # warm-up
            for c in args.concurrency:
                loads.append(measure(server.url, token, image, requests=max(args.requests, c), concurrency=c))
                load = loads[-1]
                print(f"{engine} concurrency {c}: {load.fps:.2f} FPS, median {statistics.median(load.latencies):.3f} s", file=sys.stderr)
    loads = by_engine.get("hf") or by_engine[args.engines[0]]  # the narrative's rows
    narrated = "hf" if "hf" in by_engine else args.engines[0]
    flops, bandwidth = cpu_roofline(args.threads)
    load_avg = os.getloadavg()[0]  # the cores are shared: a busy machine slows every row
    prefill, decode = bound_3b(prompt.length, image_tokens, qwen_answer_tokens, flops, bandwidth)
    lm_bytes = (QWEN25_VL_3B["params"] - QWEN25_VL_3B["vision_params"]) * QWEN25_VL_3B["bytes_per_param"]
    implied_bandwidth = qwen_answer_tokens * lm_bytes / PAPER_LATENCY_S  # ignoring prefill: a lower bound too

    rows = ["| engine | load | FPS | latency median (s) | p90 (s) | mean batch | generation per request (s) |",
            "|---|---|---:|---:|---:|---:|---:|"]
    for engine, engine_loads in by_engine.items():
        for load in engine_loads:
            rows.append(f"| {engine} | {load.concurrency} client{'s' if load.concurrency > 1 else ''} | {load.fps:.2f} "
                        f"| {statistics.median(load.latencies):.3f} | {load.percentile(0.9):.3f} | {statistics.mean(load.batch_sizes):.1f} "
                        f"| {statistics.median(load.compute_ms) / 1e3:.3f} |")
    rows.append(f"| paper: 3B student on the Scout Mini | | {PAPER_FPS} | {PAPER_LATENCY_S} | | | |")
    side = []
    if len(by_engine) == 2:
        hf_loads, vllm_loads = by_engine["hf"], by_engine["vllm"]
        side = ["", "- Side by side, the same frames, one engine after the other: " + "; ".join(
            f"{a.concurrency} client{'s' if a.concurrency > 1 else ''} vllm/hf {b.fps / a.fps:.2f}x FPS, "
            f"{statistics.median(b.latencies) / statistics.median(a.latencies):.2f}x median latency"
            for a, b in zip(hf_loads, vllm_loads)) + ". `mean batch` is, for hf, the requests in its generate call; for "
            "vllm, the requests inside the engine when the frame went in (continuous batching: a frame joins the running "
            "batch at the next step instead of waiting for the batch to end)."]
    one = loads[0]
    best = max(loads, key=lambda x: x.fps)
    frame_3b = prefill + decode
    text = "\n".join([
        "## The student in service: frames per second (`benchmarks/student_fps.py`)",
        "",
        f"`sopd student serve` on this machine's CPU ({os.cpu_count()} cores, {args.threads} torch thread(s), "
        f"{platform.processor() or platform.machine()}), the tiny random Qwen2.5-VL student (size {args.size}, "
        f"{n_params / 1e6:.1f}M parameters, float32), one {args.image_size}x{args.image_size} corridor frame per request "
        f"({image_tokens} image tokens, {prompt.length} prompt tokens), {answer_tokens} answer tokens per frame "
        f"(the reference answer's length in the tiny vocabulary, + EOS), `--max-batch {args.max_batch} --max-wait-ms "
        f"{args.max_wait_ms:g}` (hf), {args.requests} frames per row, load average {load_avg:.1f} at the end. Latency is the "
        "client's: image in -> parsed action out.",
        "",
        *rows,
        *side,
        "",
        f"- Batch 1: {one.fps:.2f} FPS, {statistics.median(one.latencies):.2f} s per frame; under load "
        f"{best.fps:.2f} FPS at {best.concurrency} clients ({best.fps / one.fps:.1f}x), the latency rising to "
        f"{statistics.median(best.latencies):.2f} s ({narrated} engine): batching buys throughput, not latency. With the hf "
        "engine a frame that arrives while a batch generates waits for it to finish (the batcher forms whole batches), so "
        "under load a frame takes about two batches' time; `--engine vllm` batches continuously. A robot acting on each "
        "frame as it comes is bound by the batch-1 row.",
        f"- These figures are the serving path with a model {QWEN25_VL_3B['params'] / n_params:,.0f} times smaller than the paper's. "
        f"At batch 1 the server adds {statistics.median(one.latencies) - statistics.median(one.compute_ms) / 1e3:.2f} s to the "
        "generation (latency minus the reply's `compute_ms`); the rest is Hugging Face `generate`, one step per answer "
        "token, which at this size is Python overhead more than arithmetic. They are not what the paper's robot would see.",
        f"- What it means for a 3B student: this CPU measured {flops / 1e9:.0f} GFLOP/s (float32 matmul) and "
        f"{bandwidth / 1e9:.1f} GB/s (copy). Qwen2.5-VL-3B in bf16 needs at least {prefill:.1f} s to read the frame "
        f"(prefill) and {decode:.1f} s to write its {qwen_answer_tokens}-token answer (real Qwen vocabulary; one read of "
        f"the {QWEN25_VL_3B['params'] / 1e9 - QWEN25_VL_3B['vision_params'] / 1e9:.2f}B language-model weights per token): "
        f">= {frame_3b:.0f} s a frame, <= {1 / frame_3b:.3f} FPS, {frame_3b / PAPER_LATENCY_S:.0f}x the paper's "
        f"{PAPER_LATENCY_S} s. Read the other way, the paper's {PAPER_LATENCY_S} s for a {qwen_answer_tokens}-token answer "
        f"needs at least {implied_bandwidth / 1e9:.0f} GB/s of weight bandwidth: an accelerator's (a Jetson AGX Orin "
        f"module has 204.8 GB/s), {implied_bandwidth / bandwidth:.0f}x this CPU's. On a CPU like this one the student "
        "must be far smaller. (The cores are shared: under load the measured FLOP/s and bandwidth are lower, and the "
        "bound higher, than on an idle machine.)",
    ])
    print(text)
    print(f"SUMMARY student_fps batch1_fps={one.fps:.3f} batch1_latency_s={statistics.median(one.latencies):.3f} "
          f"best_fps={best.fps:.3f} best_concurrency={best.concurrency} bound_3b_frame_s={frame_3b:.1f}")
    for engine, engine_loads in by_engine.items():
        print(f"SUMMARY student_fps engine={engine} " + " ".join(
            f"c{x.concurrency}_fps={x.fps:.3f} c{x.concurrency}_latency_s={statistics.median(x.latencies):.3f}" for x in engine_loads))
    if args.write:
        write_section(args.write, text, BEGIN, END)
        print(f"-> {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

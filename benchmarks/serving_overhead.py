"""Serving overhead of `POST /v1/score`: end to end over HTTP vs the engine called in-process.

What is measured
- HTTP: `TeacherClient.score_request(req)` against a real uvicorn server on 127.0.0.1
  (`teacher_server.serve.BackgroundServer`), binary frame both ways. The clock covers request
  encoding, the socket, the server's decode, `prepare`, the batcher (including its `max_wait_ms`
  wait for batch-mates), the forward, reply encoding and the client's decode.
- In-process: `engine.score([engine.prepare(req)])` on the very same `TeacherEngine` object the
  server holds (one copy of the weights, no second model competing for the cores), called on a
  server's own device thread (the batcher's executor), so both forwards run on one thread with one
  OpenMP pool (`--local-thread worker|main`: another thread).
  The server is idle while this runs: calls are strictly sequential.
- Same batch for both: one chat (a 224x224 image + a line of text), 8 answers x 256 tokens,
  temperature 1, the ~5M-parameter tiny Qwen3-VL teacher (`size="s"`, tiny vocabulary), float32
  on CPU. The image's bytes travel with the first request only (as the client does); every timed
  request refers to it by hash, so both paths hit the engine's image and vision-feature caches.

How
- Warm-ups first, then N repeats; each repeat times one HTTP call and one in-process call, the
  order alternating (A/B, B/A, ...) so drift and cache effects hit both sides equally.
- Medians are reported, and the ratio of medians HTTP / in-process (target <= 1.10 at top_k 20).
  On a shared 2-core machine the forward itself varies by more than the overhead, so the
  forward-excluded figure is printed too: per A/B pair, (HTTP - server compute) - (in-process -
  in-process compute), i.e. what serving adds beyond `engine.score`, as 1 + extra / in-process.
- Breakdown (medians): server-side `queue_ms` (time from `prepare` to the device, i.e. mostly the
  batcher's wait) and `compute_ms` (`engine.score`) as reported in the reply; client-side codec
  costs timed separately on the same request/reply; frame sizes.
- torch threads are set once (`--threads`, default: all cores) for the whole process; the server's
  device thread is checked to see the same setting.

Run: `.venv/bin/python benchmarks/serving_overhead.py [--repeats 80] [--top-k 20 256] [--local-thread main]`
"""

from __future__ import annotations

import argparse
import gc
import io
import json
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=80, help="timed A/B pairs per top_k (default 80: ~2 min in all on 2 cores)")
    p.add_argument("--warmup", type=int, default=3, help="untimed A/B pairs per top_k before timing")
    p.add_argument("--top-k", type=int, nargs="+", default=[20, 256], help="top_k values; the first one is the headline (default 20 256)")
    p.add_argument("--answers", type=int, default=8)
    p.add_argument("--answer-len", type=int, default=256)
    p.add_argument("--image-size", type=int, default=224, help="side of the square test image; 0 = text-only prompt")
    p.add_argument("--size", default="s", choices=["xs", "s", "m"], help="tiny teacher size (s = ~5M parameters)")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch intra-op threads for the whole process")
    p.add_argument("--local-thread", choices=["device", "worker", "main"], default="device",
                   help="thread of the in-process calls: the server's own device thread (default: same thread, same OpenMP pool), "
                        "another dedicated worker, or the main thread")
    p.add_argument("--max-wait-ms", type=float, default=None, help="server batcher wait for batch-mates (default: ServeConfig's)")
    p.add_argument("--cache-dir", type=Path, default=None, help="where the teacher is built and reused (default ~/.cache/sopd/bench-models; 'tmp' = a fresh temp dir)")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:  # before torch is imported, so OpenMP starts with this many threads everywhere
    os.environ.setdefault("OMP_NUM_THREADS", str(ARGS.threads))
    os.environ.setdefault("MKL_NUM_THREADS", str(ARGS.threads))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

from protocol import codec  # noqa: E402
from protocol.client import TeacherClient, make_request  # noqa: E402
from protocol.schema import sha256_hex  # noqa: E402
from models import tiny  # noqa: E402
from teacher_server.engine import EngineConfig  # noqa: E402
from teacher_server.http import ServeConfig  # noqa: E402
from teacher_server.serve import BackgroundServer  # noqa: E402


def test_image(side: int, seed: int) -> bytes:
    """A deterministic photo-like PNG: smooth gradients plus noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:side, 0:side] / max(side - 1, 1)
    rgb = np.stack([x, y, (x + y) / 2], -1) * 200 + rng.normal(0, 20, (side, side, 3))
    buf = io.BytesIO()
    Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def med(xs) -> float:
    return statistics.median(xs)


def main(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    load0 = os.getloadavg()[0]
    torch.set_num_threads(args.threads)
    model_dir = tiny.cached_tiny("teacher", args.size, "tiny", args.seed, args.cache_dir)
    preset = json.loads((model_dir / "sopd_preset.json").read_text())

    serve_kw = {} if args.max_wait_ms is None else {"max_wait_ms": args.max_wait_ms}
    config = ServeConfig(EngineConfig(model=str(model_dir), device="cpu", dtype="float32"), host="127.0.0.1", port=0, **serve_kw)
    rng = np.random.default_rng(args.seed)

    with BackgroundServer(config) as server, TeacherClient(server.url, encoding="binary") as client:
        engine = server.service.engine  # the server's own engine: same weights, one copy
        device_threads = server.service.batcher.executor.submit(torch.get_num_threads).result()

        images: dict[str, bytes] = {}
        content: list[dict] = []
        if args.image_size:
            png = test_image(args.image_size, args.seed)
            images[sha256_hex(png)] = png
            content.append({"type": "image", "sha256": sha256_hex(png)})
        content.append({"type": "text", "text": "Describe what you see in the picture, step by step."})
        messages = [{"role": "user", "content": content}]
        n_text = preset["tokenizer_size"] - 30  # ordinary tokens only: the added/special ones sit at the top
        answers = rng.integers(0, n_text, size=(args.answers, args.answer_len)).tolist()

        # The server runs engine.score on its own device thread; the in-process side runs on a
        # dedicated thread too by default, so both forwards see the same conditions (on the main
        # thread glibc's main malloc arena returns big buffers to the OS between calls: 9k-24k
        # minor page faults per call there vs 7k-9k on a worker, measured). `--local-thread main`.
        # `device` (default): the very thread the server scores on. Each thread that runs torch ops
        # gets its own OpenMP pool; two pools on 2 cores made whichever forward ran second slower.
        local_pool = {"device": server.service.batcher.executor, "worker": ThreadPoolExecutor(1, thread_name_prefix="in-process"), "main": None}[args.local_thread]
        rows = []
        for k in args.top_k:
            req = make_request(messages, answers, temperature=1.0, top_k=k)
            client.score_request(req, images)  # image bytes go once; from here on both paths find it cached by hash
            prompt_len = len(engine.prepare(req).prompt_ids)

            def http_call():
                t = time.perf_counter()
                reply = client.score_request(req, images)
                return time.perf_counter() - t, reply

            def local_body():
                t = time.perf_counter()
                reply = engine.score([engine.prepare(req)])[0]
                return time.perf_counter() - t, reply

            def local_call():
                return local_body() if local_pool is None else local_pool.submit(local_body).result()

            for _ in range(args.warmup):
                http_call(), local_call()
            http_s, local_s, queue_ms, compute_ms, local_compute_ms = [], [], [], [], []
            for i in range(args.repeats):
                gc.collect()
                order = (http_call, local_call) if i % 2 == 0 else (local_call, http_call)
                for fn in order:
                    dt, reply = fn()
                    if fn is http_call:
                        http_s.append(dt)
                        queue_ms.append(reply.queue_ms)
                        compute_ms.append(reply.compute_ms)
                    else:
                        local_s.append(dt)
                        local_compute_ms.append(reply.compute_ms)

            # Codec costs and sizes on this very request/reply (client and server each do one side).
            body = codec.encode_request(req, codec.BINARY)
            payload = codec.encode_reply(reply, codec.BINARY)
            codec_ms = {}
            for name, fn in (
                ("enc_req", lambda: codec.encode_request(req, codec.BINARY)),
                ("dec_req", lambda: codec.decode_request(body, codec.BINARY)),
                ("enc_rep", lambda: codec.encode_reply(reply, codec.BINARY)),
                ("dec_rep", lambda: codec.decode_reply(payload, codec.BINARY)),
            ):
                ts = []
                for _ in range(max(5, args.repeats)):
                    t = time.perf_counter()
                    fn()
                    ts.append(time.perf_counter() - t)
                codec_ms[name] = med(ts) * 1e3
            # Overhead with the forward taken out: what HTTP adds beyond engine.score, minus what the
            # in-process path spends beyond engine.score (its prepare), per A/B pair. Robust to the
            # forward itself running faster or slower on one side (noise, another thread's OpenMP team).
            extra_ms = [(h * 1e3 - c) - (l * 1e3 - lc) for h, c, l, lc in zip(http_s, compute_ms, local_s, local_compute_ms)]
            rows.append(dict(
                k=k, http_ms=med(http_s) * 1e3, local_ms=med(local_s) * 1e3, extra_ms=med(extra_ms),
                ratio_net=1 + med(extra_ms) / (med(local_s) * 1e3),
                ratio=med(http_s) / med(local_s), http_min=min(http_s) * 1e3, local_min=min(local_s) * 1e3,
                queue_ms=med(queue_ms), compute_ms=med(compute_ms), local_compute_ms=med(local_compute_ms),
                codec_ms=sum(codec_ms.values()), codec=codec_ms, req_bytes=len(body), rep_bytes=len(payload),
                prompt_len=prompt_len,
            ))
        if local_pool is not None:
            local_pool.shutdown()

    wall = time.perf_counter() - t_start
    n_tok = args.answers * args.answer_len
    print(f"## Serving overhead: POST /v1/score vs in-process engine\n")
    print(f"- teacher: tiny Qwen3-VL size={args.size} ({preset['num_parameters']:,} parameters, vocab {preset['tokenizer_size']:,}), float32, CPU")
    print(f"- batch: 1 chat ({'one %dx%d image, ' % (args.image_size, args.image_size) if args.image_size else ''}prompt {rows[0]['prompt_len']} tokens) x {args.answers} answers x {args.answer_len} tokens = {n_tok:,} scored positions")
    print(f"- {args.repeats} interleaved A/B repeats after {args.warmup} warm-ups per row; medians; torch threads {args.threads} (server device thread: {device_threads}); in-process calls on the {args.local_thread} thread; "
          f"batcher max_wait_ms {config.max_wait_ms}")
    print(f"- machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, Python {platform.python_version()}\n")
    print("| top_k | HTTP end to end (ms) | in-process (ms) | HTTP / in-process | HTTP extra, forward excluded (ms) | 1 + extra / in-process | server queue (ms) | server compute (ms) | in-process compute (ms) | codec, 4 steps (ms) | request frame (B) | reply frame (B) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['k']} | {r['http_ms']:.1f} | {r['local_ms']:.1f} | **{r['ratio']:.3f}** | {r['extra_ms']:.1f} | {r['ratio_net']:.3f} | {r['queue_ms']:.1f} | "
              f"{r['compute_ms']:.1f} | {r['local_compute_ms']:.1f} | {r['codec_ms']:.2f} | {r['req_bytes']:,} | {r['rep_bytes']:,} |")
    print()
    print("Codec medians (ms): " + "; ".join(
        f"k={r['k']}: " + ", ".join(f"{n} {v:.2f}" for n, v in r["codec"].items()) for r in rows))
    print("HTTP / in-process: ratio of the medians. HTTP extra: per A/B pair, (HTTP - server compute) - (in-process - in-process compute), "
          "i.e. transport + codec + validation + batcher wait with the forward's own variation taken out; median. "
          "Server queue: prepare done -> device start (the batcher's wait for batch-mates). Compute: engine.score as the reply reports it.")
    print(f"Load average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f} (anything above ~0.5 means other work shared the cores).\n")
    head = rows[0]
    verdict = "meets" if head["ratio"] <= 1.10 else "MISSES"
    others = ", ".join(f"k={r['k']}: {r['ratio']:.3f}" for r in rows[1:])
    print(f"SUMMARY serving_overhead: HTTP/in-process = {head['ratio']:.3f} at top_k={head['k']} "
          f"({head['http_ms']:.1f} vs {head['local_ms']:.1f} ms, {verdict} target <= 1.10)"
          + (f"; {others}" if others else "") + f"; forward-excluded {head['ratio_net']:.3f}; wall {wall:.0f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))

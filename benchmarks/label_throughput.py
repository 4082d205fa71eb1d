"""`sopd teacher label` throughput: answers/s with one request in flight vs many (the teacher
decoding concurrent `POST /v1/generate` requests together in one left-padded `generate` call).

What is measured
- A real uvicorn teacher on 127.0.0.1 (`BackgroundServer`) serving the tiny Qwen3-VL teacher
  (`--size`, default xs: the demo's), float32 on CPU, and `sopd.label.label` over N synthetic
  navigation prompts (`task.synth.synthesize`, the demo's 112x112 scenes), once per `--workers`
  value (default 1, then 16). The clock covers the whole command: reading the data, the HTTP
  requests with their image bytes, the batcher, generation and writing the file.
- Per run: answers/s, the HF `generate` calls the engine made and their mean rows (the server's
  `sopd_generate_batch_rows` histogram). Every run must write the same records (greedy answers
  do not depend on their batch-mates; mean log-probs within 1e-4); the script checks it.
- The untrained tiny teacher rarely emits EOS, so nearly every answer runs to `--max-new-tokens`
  (default 160, the demo's): the worst case for padding-free batch 1 and the best for batching.

Run: `.venv/bin/python benchmarks/label_throughput.py [--n 64] [--workers 1 16] [--max-new-tokens 160]`
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import tempfile
import time
from pathlib import Path


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=64, help="prompts to label per run")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 16], help="requests in flight, one run each; the first is the baseline")
    p.add_argument("--max-new-tokens", type=int, default=160)
    p.add_argument("--max-wait-ms", type=float, default=None, help="server batcher wait for batch-mates (default: ServeConfig's)")
    p.add_argument("--size", default="xs", choices=["xs", "s", "m"], help="tiny teacher size (xs: the demo's)")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch intra-op threads for the whole process")
    p.add_argument("--cache-dir", type=Path, default=None, help="where the teacher is built and reused (default ~/.cache/sopd/bench-models; 'tmp' = a fresh temp dir)")
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:  # before torch is imported, so OpenMP starts with this many threads everywhere
    os.environ.setdefault("OMP_NUM_THREADS", str(ARGS.threads))

import httpx  # noqa: E402
import torch  # noqa: E402

from models.tiny import cached_tiny  # noqa: E402
from sopd.label import label  # noqa: E402
from task.synth import synthesize  # noqa: E402
from teacher_server.engine import EngineConfig  # noqa: E402
from teacher_server.serve import BackgroundServer, ServeConfig  # noqa: E402


def _generate_calls(url: str) -> tuple[float, float]:
    """(HF generate calls, rows over them) so far, from the server's /metrics."""
    text = httpx.get(url + "/metrics").text
    count = re.search(r"^sopd_generate_batch_rows_count (\S+)$", text, re.M)
    total = re.search(r"^sopd_generate_batch_rows_sum (\S+)$", text, re.M)
    return float(count.group(1)), float(total.group(1))


def _same_labels(a: str, b: str) -> bool:
    """The same records with the same answers, their mean log-probs within 1e-4."""
    ra, rb = [json.loads(x) for x in a.splitlines()], [json.loads(x) for x in b.splitlines()]
    return len(ra) == len(rb) and all(
        x["messages"] == y["messages"] and x["teacher"]["finish_reason"] == y["teacher"]["finish_reason"]
        and math.isclose(x["teacher"]["mean_logprob"], y["teacher"]["mean_logprob"], abs_tol=1e-4) for x, y in zip(ra, rb))


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()[0]
    model_dir = cached_tiny("teacher", args.size, "tiny", 0, args.cache_dir)
    serve_kw = {} if args.max_wait_ms is None else {"max_wait_ms": args.max_wait_ms}
    engine = EngineConfig(model=str(model_dir), device="cpu", dtype="float32", max_new_tokens=args.max_new_tokens)
    with tempfile.TemporaryDirectory(prefix="sopd-label-bench-") as tmp, BackgroundServer(ServeConfig(engine, port=0, **serve_kw)) as server:
        synthesize(Path(tmp) / "data", n=1, unlabelled=args.n, size=112)
        data = Path(tmp) / "data" / "unlabelled.jsonl"
        label(server.url, data, Path(tmp) / "warm.jsonl", workers=max(args.workers), max_new_tokens=min(8, args.max_new_tokens))  # images cached, threads warm
        rows, outputs = [], []
        for workers in args.workers:
            out = Path(tmp) / f"labelled-{workers}.jsonl"
            calls0, rows0 = _generate_calls(server.url)
            t0 = time.perf_counter()
            label(server.url, data, out, workers=workers)
            dt = time.perf_counter() - t0
            calls, n_rows = (a - b for a, b in zip(_generate_calls(server.url), (calls0, rows0)))
            rows.append((workers, args.n / dt, dt, int(calls), n_rows / calls))
            outputs.append(out.read_text())
    same = all(_same_labels(o, outputs[0]) for o in outputs)
    print(f"`sopd teacher label`, {args.n} navigation prompts (112x112), tiny teacher {args.size}, max_new_tokens {args.max_new_tokens}, "
          f"{args.threads} torch threads, batcher wait {args.max_wait_ms or 'default'} ms, load average {load0:.1f} at start\n")
    print("| workers | answers/s | seconds | generate calls | mean rows per call |")
    print("|---:|---:|---:|---:|---:|")
    for workers, rate, dt, calls, mean_rows in rows:
        print(f"| {workers} | {rate:.2f} | {dt:.1f} | {calls} | {mean_rows:.1f} |")
    base = rows[0][1]
    print(f"\nSUMMARY label answers/s: " + ", ".join(f"workers {w}: {r:.2f} ({r / base:.1f}x)" for w, r, *_ in rows)
          + f"; same labels: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main(ARGS))

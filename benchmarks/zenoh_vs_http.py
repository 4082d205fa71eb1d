"""Teacher round trips over zenoh vs HTTP, and client throughput with 1, 2 and 3 replicas.

What is measured
- Round trip: `TeacherClient.score_request(req)` to the same `sopd teacher serve` process (the
  tiny size-s Qwen3-VL teacher, float32 on CPU), once through its HTTP URL and once through
  zenoh (`zenoh:<router>`, a router in this process, the replica connected to it as a peer).
  Same binary frame, same engine and batcher; only the transport differs. Two requests, one chat
  each (text prompt): *typical*, 8 answers x 256 positions, top_k 64 (a ~0.8 MB reply); *large*,
  the same answers with the full tempered log-probs (tiny vocabulary, 1,216 rows: a ~10 MB reply).
  A/B pairs in alternating order; medians; ratio zenoh / HTTP. The transport's own cost is the
  round trip minus the server's `queue_ms + compute_ms` (reported in the reply), printed too.
- Throughput: `--clients` threads, each its own client to `zenoh:<router>`, send
  `--requests` typical requests in all; requests/s with 1, 2, then 3 replicas (replicas are
  added to the running pool; the clients pick them up through liveliness), then again with 3,
  2, 1 as replicas are stopped; the mean of the two passes is the figure.
  Each replica runs torch with `--replica-threads` intra-op threads.

This is a 2-core machine shared with other work: replicas compete for the same two cores, so
throughput cannot scale with replicas the way it does with one GPU per replica; the figures show
what the pool's balancing gives on this CPU, and the load average seen is printed.

Run: `.venv/bin/python benchmarks/zenoh_vs_http.py [--repeats 20] [--requests 48] [--clients 6]`
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models import tiny  # noqa: E402
from protocol import codec  # noqa: E402
from protocol.client import RetryPolicy, TeacherClient, make_request  # noqa: E402
from protocol.zenoh_transport import Router, free_endpoint  # noqa: E402
from teacher_server.serve import teacher_process  # noqa: E402


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=20, help="timed A/B pairs per request kind")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--answers", type=int, default=8)
    p.add_argument("--answer-len", type=int, default=256)
    p.add_argument("--top-k", type=int, default=64)
    p.add_argument("--size", default="s", choices=["xs", "s", "m"])
    p.add_argument("--requests", type=int, default=48, help="typical requests per throughput point")
    p.add_argument("--clients", type=int, default=6, help="concurrent clients for the throughput points")
    p.add_argument("--replicas", type=int, default=3)
    p.add_argument("--replica-threads", type=int, default=1, help="torch threads per replica (OMP_NUM_THREADS)")
    p.add_argument("--cache-dir", type=Path, default=None)
    return p.parse_args()


def _request(args, full: bool, seed: int = 0):
    answers = [[(31 * a + 7 * t + seed) % 900 + 5 for t in range(args.answer_len)] for a in range(args.answers)]
    return make_request([{"role": "user", "content": "Where should the robot go?"}], answers, temperature=2.0,
                        top_k=args.top_k, return_full_logprobs=full)


def _round_trips(args, url: str, address: str) -> list[dict]:
    rows = []
    with TeacherClient(url) as http, TeacherClient(address) as zen:
        for kind, full in (("typical", False), ("large", True)):
            req = _request(args, full)
            size = len(codec.encode_reply(http.score_request(req)))
            for _ in range(args.warmup):
                http.score_request(req), zen.score_request(req)
            t = {"http": [], "zenoh": []}
            extra = {"http": [], "zenoh": []}
            for i in range(args.repeats):
                order = (("http", http), ("zenoh", zen)) if i % 2 == 0 else (("zenoh", zen), ("http", http))
                for name, client in order:
                    t0 = time.perf_counter()
                    reply = client.score_request(req)
                    ms = (time.perf_counter() - t0) * 1e3
                    t[name].append(ms)
                    extra[name].append(ms - reply.queue_ms - reply.compute_ms)
            med = {k: statistics.median(v) for k, v in t.items()}
            ext = {k: statistics.median(v) for k, v in extra.items()}
            rows.append({"kind": kind, "bytes": size, **{f"{k}_ms": v for k, v in med.items()},
                         **{f"{k}_transport_ms": v for k, v in ext.items()}, "ratio": med["zenoh"] / med["http"]})
    return rows


def _throughput(args, address: str) -> float:
    reqs = [_request(args, False, seed=i) for i in range(args.requests)]
    clients = [TeacherClient(address, retry=RetryPolicy(deadline_s=600)) for _ in range(args.clients)]
    try:
        for c in clients:  # admission probes and warm caches, untimed
            c.score_request(reqs[0])
        t0 = time.perf_counter()
        with ThreadPoolExecutor(args.clients) as ex:
            list(ex.map(lambda i: clients[i % args.clients].score_request(reqs[i]), range(args.requests)))
        return args.requests / (time.perf_counter() - t0)
    finally:
        for c in clients:
            c.close()


def main() -> int:
    args = _parse()
    model = tiny.cached_tiny("teacher", args.size, "tiny", 0, args.cache_dir)
    endpoint = free_endpoint()
    address = "zenoh:" + endpoint
    env = {"OMP_NUM_THREADS": str(args.replica_threads)}
    print(f"# zenoh vs HTTP: tiny size-{args.size} teacher, {args.answers} answers x {args.answer_len}, top_k {args.top_k}; "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start\n")
    with Router([endpoint]) as _router, teacher_process(model, args=["--zenoh-connect", endpoint, "--replica-id", "b1"], env=env, timeout=900) as url:
        rows = _round_trips(args, url, address)
        print("| reply | bytes | HTTP (ms) | zenoh (ms) | zenoh / HTTP | HTTP transport (ms) | zenoh transport (ms) |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['kind']} | {r['bytes']:,} | {r['http_ms']:.1f} | {r['zenoh_ms']:.1f} | **{r['ratio']:.3f}** | "
                  f"{r['http_transport_ms']:.1f} | {r['zenoh_transport_ms']:.1f} |")
        # Up (1, 2, 3 replicas) then down (3, 2, 1: replicas stopped; clients drop them), so a
        # change in the machine's other load during the run shows as a gap between the passes.
        up = [_throughput(args, address)]
        extra = []
        try:
            for i in range(2, args.replicas + 1):
                cm = teacher_process(model, args=["--zenoh-connect", endpoint, "--replica-id", f"b{i}"], env=env, timeout=900)
                cm.__enter__()
                extra.append(cm)
                up.append(_throughput(args, address))
            down = [up[-1] if len(up) == 1 else _throughput(args, address)]
            while extra:
                extra.pop().__exit__(None, None, None)
                down.append(_throughput(args, address))
        finally:
            for cm in extra:
                cm.__exit__(None, None, None)
        down = down[::-1]
        rates = [(a + b) / 2 for a, b in zip(up, down)]
    print(f"\n| replicas | requests/s, up pass | requests/s, down pass | mean | mean vs 1 replica |")
    print("|---:|---:|---:|---:|---:|")
    for n, (a, b, r) in enumerate(zip(up, down, rates), 1):
        print(f"| {n} | {a:.2f} | {b:.2f} | {r:.2f} | {r / rates[0]:.2f} |")
    print(f"({args.clients} clients, {args.requests} typical requests per point, {args.replica_threads} torch thread(s) per replica)")
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")
    print("SUMMARY zenoh/http typical {:.3f} large {:.3f}; requests/s {}".format(
        rows[0]["ratio"], rows[1]["ratio"], " ".join(f"{r:.2f}" for r in rates)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Peak memory and time of the distillation loss: chunked top-k + tail against the naive full path.

    .venv/bin/python benchmarks/divergence_memory.py                 # N=2048, V=151,936, k=20/64/256
    .venv/bin/python benchmarks/divergence_memory.py --positions 512 --k 64

Each variant runs forward + backward of the JSD loss on all N positions (select="all", so every
variant does the same work) in a fresh subprocess, so one variant's allocations cannot hide in
another's. Student logits are fp32 [N, V] with requires_grad, allocated before the measurement.

What "peak" counts: the process's peak resident memory (VmHWM, reset through /proc/self/clear_refs
after the inputs exist) minus the resident memory with only the student logits allocated, minus one
[N, V] buffer for the logits' gradient (every variant must produce it). So it is the teacher targets
(full fp32 [N, V] log-probs for the naive path; int32 ids + fp16 log-probs + tail + entropy for top-k)
plus the loss's working memory. CPU only; ru_maxrss is the fallback where clear_refs is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MIB = 2**20


def _rss_kib() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def _reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_kib(reset_ok: bool) -> int:
    if reset_ok:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux


def _make_targets(variant: str, n: int, vocab: int, k: int, temperature: float, gen_chunk: int = 64):
    """Teacher targets. The loss's cost does not depend on the values, so top-k targets are synthetic
    (unique ids per row, a random (k + 1)-bin distribution); full log-probs are built a few rows at
    a time, so building them never needs more memory than they keep."""
    import torch

    from student_worker.loss import TeacherTargets

    g = torch.Generator().manual_seed(1)
    if variant.startswith("full"):
        logprobs = torch.empty(n, vocab)
        for block in logprobs.split(gen_chunk):
            block.copy_(torch.log_softmax(4 * torch.randn(block.shape, generator=g) / temperature, -1))
        return TeacherTargets(logprobs=logprobs, temperature=temperature)
    base = torch.randperm(vocab, generator=g)[:k]
    shift = torch.randint(0, vocab, (n, 1), generator=g)
    bins = torch.log_softmax(2 * torch.randn(n, k + 1, generator=g), -1)
    return TeacherTargets(
        topk_ids=((base + shift) % vocab).int(),  # a shifted permutation: unique within each row
        topk_logprobs=bins[:, :k].half(),
        tail_logprob=bins[:, k].contiguous(),
        entropy=5 * torch.rand(n, generator=g),
        temperature=temperature,
    )


def run_variant(args: argparse.Namespace) -> dict:
    """One measurement, in this (fresh) process."""
    import torch

    from student_worker.loss import DivergenceConfig, distillation_loss, normalizer

    torch.manual_seed(0)
    n, vocab, k = args.positions, args.vocab, args.k[0]
    logits = torch.randn(n, vocab, requires_grad=True)  # written now, so resident before the baseline
    rss_inputs = _rss_kib()
    targets = _make_targets(args.variant, n, vocab, k, args.temperature)
    rss_targets = _rss_kib()
    chunk = None if args.variant == "full-naive" else args.chunk_size
    config = DivergenceConfig(divergence="jsd", select="all", temperature=args.temperature, chunk_size=chunk)
    reset_ok = _reset_peak()
    start = time.perf_counter()
    result = distillation_loss(logits, targets, config)
    loss = result.loss_sum / normalizer("selected", result.weighted_count, result.n_tokens)
    loss.backward()
    seconds = time.perf_counter() - start
    peak = _peak_kib(reset_ok)
    grad_kib = logits.grad.numel() * logits.grad.element_size() // 1024
    return {
        "variant": args.variant,
        "k": k,
        "chunk_size": chunk,
        "loss": loss.item(),
        "seconds": seconds,
        "targets_mib": (rss_targets - rss_inputs) / 1024,
        "peak_mib": (peak - rss_inputs - grad_kib) / 1024,
        "wire_bytes_per_position": sum(t.element_size() * t[0].numel() for t in targets.tensors()),
        "peak_reset": reset_ok,
    }


def _spawn(args: argparse.Namespace, variant: str, k: int | None) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--variant", variant, "--positions", str(args.positions),
           "--vocab", str(args.vocab), "--chunk-size", str(args.chunk_size), "--temperature", str(args.temperature)]
    if k is not None:
        cmd += ["--k", str(k)]
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise SystemExit(f"variant {variant} (k={k}) failed with code {out.returncode}:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--positions", type=int, default=2048, help="N answer positions (default 2048)")
    parser.add_argument("--vocab", type=int, default=151_936, help="V vocabulary size (default: Qwen's 151,936)")
    parser.add_argument("--k", type=int, nargs="+", default=[20, 64, 256], help="top-k sizes (default 20 64 256)")
    parser.add_argument("--chunk-size", type=int, default=256, help="positions per chunk (default 256)")
    parser.add_argument("--temperature", type=float, default=2.0, help="the divergence's temperature, lambda (default 2.0)")
    parser.add_argument("--skip-naive", action="store_true", help="skip the naive path (~11 [N, V] fp32 buffers)")
    parser.add_argument("--full-chunked", action="store_true", help="also run full-vocabulary targets, chunked")
    parser.add_argument("--variant", help=argparse.SUPPRESS)  # internal: run one variant and print JSON
    args = parser.parse_args()

    if args.variant:
        print(json.dumps(run_variant(args)))
        return

    rows = []
    if not args.skip_naive:
        rows.append(_spawn(args, "full-naive", None))
    if args.full_chunked:
        rows.append(_spawn(args, "full-chunked", None))
    rows += [_spawn(args, "topk-chunked", k) for k in args.k]

    base = None if args.skip_naive else rows[0]

    def ratio(r: dict, key: str) -> str:
        return f"{r[key] / base[key]:.3f}" if base else "n/a"

    print(f"\nJSD loss forward + backward, N = {args.positions:,} positions, V = {args.vocab:,}, "
          f"fp32 student logits, chunk = {args.chunk_size}, CPU ({os.cpu_count()} cores)\n")
    print("| path | teacher bytes / position | peak extra memory (MiB) | memory vs naive | time (s) | time vs naive |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        name = {"full-naive": "full vocabulary, unchunked (naive)", "full-chunked": "full vocabulary, chunked"}.get(
            r["variant"], f"top-{r['k']} + tail, chunked")
        print(f"| {name} | {r['wire_bytes_per_position']:,} | {r['peak_mib']:,.0f} | {ratio(r, 'peak_mib')} | "
              f"{r['seconds']:.1f} | {ratio(r, 'seconds')} |")
    print("\npeak extra memory = peak RSS - RSS with the student logits allocated - one [N, V] logits gradient;"
          " it includes the teacher targets.")
    if not all(r["peak_reset"] for r in rows):
        print("(VmHWM reset refused: peaks come from ru_maxrss and include input allocation)")


if __name__ == "__main__":
    main()

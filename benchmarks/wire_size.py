"""Bytes on the wire per answer position: the score reply in the binary frame and in JSON, for
k = 0 (baseline), 1, 20, 64, 256, against full fp16 logits at the real Qwen vocabulary size.

What is measured
- Real replies, not a formula: a tiny Qwen3-VL teacher with the real Qwen vocabulary (`size="xs"`,
  `vocab="qwen"`: 151,936 output rows, real token ids up to 151,935) scores the same answers for
  every k through `TeacherEngine.score`, with fp16 log-probs (the protocol default). Each reply is
  encoded with the real codec, `protocol.codec.encode_reply`, as the binary frame and as JSON.
- Per position: bytes(reply) / positions. Per top-k entry two ways:
  total = bytes(k) / (positions * k), what a position costs spread over its k entries; and
  marginal = (bytes(k) - bytes(k=0)) / (positions * k), what one more entry costs (the k=0 reply
  still carries tail, entropy and sampled log-prob per position, plus the header).
  Target: <= 6.2 bytes per top-k entry in binary.
- Reference: full fp16 logits, 151,936 x 2 = 303,872 bytes per position; the "full" rows measure a
  real `return_full_logprobs` reply (fp16) on a few positions, for the frame's own overhead.
- Answers are real Qwen token ids: a fixed English text tokenised with the teacher's tokenizer,
  cut into `--answers` answers of `--answer-len` tokens.

Run: `.venv/bin/python benchmarks/wire_size.py [--answers 8 --answer-len 256] [--full-positions 16]`
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from protocol import codec
from protocol.client import make_request
from models import tiny

QWEN_VOCAB = tiny.QWEN_MODEL_VOCAB  # 151,936
FULL_FP16 = QWEN_VOCAB * 2

TEXT = (
    "The teacher scores every token the student sampled: for each answer position it returns the "
    "top-k token ids and their tempered log-probabilities, the log-mass of the tail, the exact "
    "entropy of the full distribution and the log-probability of the sampled token itself. "
    "A photograph of a harbour at dusk shows fishing boats, a lighthouse on the breakwater, gulls "
    "over the water and the lights of the town coming on along the quay. Counting 17 boats, 3 of "
    "them red, the answer is 14 non-red boats; 2 + 2 = 4, and 1234 * 5 = 6170. "
)


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--top-k", type=int, nargs="+", default=[1, 20, 64, 256], help="k values (k=0 is always measured as the baseline)")
    p.add_argument("--answers", type=int, default=8)
    p.add_argument("--answer-len", type=int, default=256)
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--full-positions", type=int, default=16, help="positions of the measured full-logprobs reply (0 = skip)")
    p.add_argument("--cache-dir", type=Path, default=None, help="where the teacher is built and reused (default ~/.cache/sopd/bench-models; 'tmp' = a fresh temp dir)")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args()


def main(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    from teacher_server.engine import EngineConfig, TeacherEngine  # torch: only after argparse

    t = time.perf_counter()
    model_dir = tiny.cached_tiny("teacher", "xs", "qwen", args.seed, args.cache_dir)
    t_build = time.perf_counter() - t
    t = time.perf_counter()
    engine = TeacherEngine(EngineConfig(model=str(model_dir), device="cpu", dtype="float32", max_top_k=max([256, *args.top_k])))
    t_load = time.perf_counter() - t
    assert engine.vocab_size == QWEN_VOCAB, engine.vocab_size

    ids = engine.tokenizer(TEXT, add_special_tokens=False)["input_ids"]
    need = args.answers * args.answer_len
    stream = np.resize(np.asarray(ids, dtype=np.int64), need)  # repeat the text as needed
    answers = stream.reshape(args.answers, args.answer_len).tolist()
    messages = [{"role": "user", "content": "Describe the harbour photograph and count the boats."}]
    n = need

    def measure(k: int, answers, full: bool = False) -> dict:
        req = make_request(messages, answers, temperature=args.temperature, top_k=k, return_full_logprobs=full)
        reply = engine.score([engine.prepare(req)])[0]
        assert reply.topk_logprobs.dtype == np.float16 and int(reply.topk_ids.max(initial=0)) < QWEN_VOCAB
        binary = codec.encode_reply(reply, codec.BINARY)
        js = codec.encode_reply(reply, codec.JSON)
        assert codec.decode_reply(binary, codec.BINARY).topk_ids.shape == (reply.topk_ids.shape)
        return {"k": k, "bin": len(binary), "json": len(js), "max_id": int(reply.topk_ids.max(initial=0)),
                "positions": sum(reply.lengths)}

    t = time.perf_counter()
    rows = {0: measure(0, answers)}
    for k in args.top_k:
        rows[k] = measure(k, answers)
    full = measure(0, [stream[: args.full_positions].tolist()], full=True) if args.full_positions else None
    t_score = time.perf_counter() - t
    base = rows[0]

    print("## Wire size of a score reply, per answer position\n")
    print(f"- teacher: tiny Qwen3-VL xs with the real Qwen vocabulary ({QWEN_VOCAB:,} output rows), real replies from `TeacherEngine.score`, "
          f"encoded by `protocol.codec.encode_reply`; log-probs fp16 (default), ids int32, tail/entropy/sampled fp32")
    print(f"- {args.answers} answers x {args.answer_len} tokens = {n:,} positions per reply (one reply per k); "
          f"largest top-k id seen {max(r['max_id'] for r in rows.values()):,}")
    print(f"- reference: full fp16 logits = {QWEN_VOCAB:,} x 2 = {FULL_FP16:,} B per position\n")
    print("| k | binary B/position | JSON B/position | binary B/entry, total | binary B/entry, marginal | JSON B/entry, total | JSON B/entry, marginal | full fp16 / binary | JSON / binary |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for k, r in rows.items():
        bp, jp = r["bin"] / n, r["json"] / n
        if k:
            bt, bm = r["bin"] / (n * k), (r["bin"] - base["bin"]) / (n * k)
            jt, jm = r["json"] / (n * k), (r["json"] - base["json"]) / (n * k)
            per = f"{bt:.2f} | **{bm:.2f}** | {jt:.2f} | {jm:.2f}"
        else:
            per = "- | - | - | -"
        print(f"| {k} | {bp:,.1f} | {jp:,.1f} | {per} | {FULL_FP16 / bp:,.0f}x | {r['json'] / r['bin']:.2f}x |")
    if full:
        fp = full["positions"]
        print(f"| full fp16 ({fp} positions, measured) | {full['bin'] / fp:,.1f} | {full['json'] / fp:,.1f} | - | - | - | - | "
              f"{FULL_FP16 / (full['bin'] / fp):.3f}x | {full['json'] / full['bin']:.2f}x |")
    print(f"\nbinary frame bytes: " + ", ".join(f"k={k}: {r['bin']:,}" for k, r in rows.items())
          + f"; JSON: " + ", ".join(f"k={k}: {r['json']:,}" for k, r in rows.items()))
    print(f"times: teacher build/reuse {t_build:.1f}s, load {t_load:.1f}s, scoring+encoding {t_score:.1f}s\n")

    worst = max((rows[k]["bin"] - base["bin"]) / (n * k) for k in args.top_k)
    k20 = 20 if 20 in rows else args.top_k[0]
    r = rows[k20]
    verdict = "meets" if worst <= 6.2 else "MISSES"
    print(f"SUMMARY wire_size: binary marginal <= {worst:.2f} B/top-k entry over k={args.top_k} ({verdict} target <= 6.2); "
          f"k={k20}: binary {r['bin'] / n:.1f} B/position ({r['bin'] / (n * k20):.2f} B/entry total), JSON {r['json'] / n:.1f} B/position "
          f"({r['json'] / r['bin']:.2f}x binary), full fp16 {FULL_FP16:,} B/position = {FULL_FP16 / (r['bin'] / n):,.0f}x binary; "
          f"wall {time.perf_counter() - t_start:.0f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main(_parse()))

"""`sopd teacher query`: score one answer ad hoc and show the teacher's view of every token.

The answer text is tokenised by the teacher's own tokenizer (POST /v1/tokenize), so the query
needs nothing but the teacher's URL; no torch is imported.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from protocol.auth import read_token
from protocol.client import RetryPolicy, TeacherClient
from protocol.errors import ErrorCode, SopdError
from protocol.flags import add_tls_client_flags, add_token_file_flag
from protocol.schema import ImagePart, Message, TextPart, sha256_hex


def query(teacher: str, prompt: str, answer: str, *, image: Path | None = None, top_k: int = 5, temperature: float = 2.0, system: str | None = None, timeout: float = 10.0,
          token: str | None = None, ca_cert: str | None = None, allow_insecure: bool = False) -> dict:
    """The JSON object `--json` prints (see the README for its fields)."""
    with TeacherClient(teacher, timeout=timeout, retry=RetryPolicy(deadline_s=timeout), token=token, ca_cert=ca_cert,
                       allow_insecure=allow_insecure) as client:
        model = client.info().model
        ids = client.tokenize(answer).ids
        if not ids:
            raise SopdError(ErrorCode.INVALID_REQUEST, "--answer tokenises to no tokens", "answer")
        images, content = {}, []
        if image is not None:
            data = image.read_bytes()
            images[sha256_hex(data)] = data
            content.append(ImagePart(sha256=sha256_hex(data)))
        content.append(TextPart(text=prompt))
        messages = ([Message(role="system", content=system)] if system else []) + [Message(role="user", content=content)]
        reply = client.score(messages, [ids], images=images, temperature=temperature, top_k=top_k, logprobs_dtype="float32")
        shown = sorted({int(i) for i in reply.topk_ids.flatten()} | set(ids))
        texts = dict(zip(shown, client.detokenize(shown).tokens))
    tokens = []
    for pos, tok in enumerate(ids):
        tokens.append(
            {
                "id": tok,
                "text": texts[tok],
                "logprob": float(reply.sampled_logprob[pos]),
                "entropy": float(reply.entropy[pos]),
                "tail_logprob": float(reply.tail_logprob[pos]),
                "top": [{"id": int(i), "logprob": float(lp)} for i, lp in zip(reply.topk_ids[pos], reply.topk_logprobs[pos])],
                "_top_text": [texts[int(i)] for i in reply.topk_ids[pos]],
            }
        )
    return {"model": model, "temperature": temperature, "tokens": tokens}


def _table(result: dict) -> str:
    rows = [f"model {result['model']}  temperature {result['temperature']:g}  (log-probs and entropy of the tempered teacher)", ""]
    rows.append(f"{'#':>3}  {'token':<16} {'logprob':>8} {'prob':>6} {'entropy':>7}  top alternatives")
    for i, t in enumerate(result["tokens"]):
        alts = "  ".join(f"{txt!r} {math.exp(a['logprob']):.2f}" for txt, a in zip(t["_top_text"], t["top"]))
        rows.append(f"{i:>3}  {t['text']!r:<16} {t['logprob']:>8.3f} {math.exp(t['logprob']):>6.3f} {t['entropy']:>7.3f}  {alts}")
    return "\n".join(rows)


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("query", help="score one answer and print per-token teacher log-probs", description=__doc__,
                              epilog="exit codes:\n  0  scored\n  2  the teacher refused or could not be reached, or a wrong argument (the message says which)",
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", required=True, help="teacher address: http://127.0.0.1:8000 or zenoh:tcp/127.0.0.1:7447 (comma-separated for several)")
    p.add_argument("--prompt", required=True, help="the user turn's text")
    p.add_argument("--image", type=Path, default=None, help="an image file placed before the prompt text")
    p.add_argument("--system", default=None, help="an optional system turn")
    p.add_argument("--answer", required=True, help="the answer to score (tokenised by the teacher)")
    p.add_argument("--top-k", type=int, default=5)
    p.add_argument("--temperature", type=float, default=2.0)
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the teacher, retries included")
    add_token_file_flag(p)
    add_tls_client_flags(p)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        result = query(args.teacher, args.prompt, args.answer, image=args.image, top_k=args.top_k, temperature=args.temperature, system=args.system, timeout=args.timeout,
                       token=read_token(args.teacher_token_file), ca_cert=args.ca_cert, allow_insecure=args.allow_insecure)
    except SopdError as e:
        print(f"error: {e.message}" + (f" (param: {e.param})" if e.param else ""), file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        for t in result["tokens"]:
            t.pop("_top_text")
        print(json.dumps(result))
    else:
        print(_table(result))
    return 0

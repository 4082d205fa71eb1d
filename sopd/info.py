"""`sopd teacher info`: every replica behind an address, with its model, fingerprint, load, and
whether it answers. The load is the replica's own counters, the numbers `/metrics` exports.
`--wait-for N` asks again until N replicas answer: what a script (or the README's journeys) runs
after starting replicas in the background, before it sends them work. No torch is imported."""

from __future__ import annotations

import argparse
import json
import sys
import time

from protocol.auth import read_token
from protocol.client import RetryPolicy, TeacherClient
from protocol.flags import add_tls_client_flags, add_token_file_flag


def survey(teacher: str, timeout: float = 10.0, token: str | None = None, **tls) -> list[dict]:
    """One JSON-ready row per replica (see `TeacherClient.survey`); tls: `ca_cert`, `allow_insecure`."""
    with TeacherClient(teacher, timeout=timeout, retry=RetryPolicy(deadline_s=timeout), token=token, **tls) as client:
        rows = client.survey()
    for r in rows:
        info = r.pop("info")
        r["model"] = info.model if info else None
        r["fingerprint"] = info.tokenizer.sha256 if info else None
        r["vocab_size"] = info.vocab_size if info else None
        r["device"] = info.device if info else None
    return rows


def wait_for(teacher: str, n: int, ready_timeout: float, timeout: float = 10.0, token: str | None = None, **tls) -> list[dict]:
    """`survey` every second until n replicas answer or ready_timeout seconds pass; the last survey.
    A zenoh router that does not accept the session yet (ConnectionError) counts as none found:
    it may be starting too."""
    deadline = time.monotonic() + ready_timeout
    while True:
        try:
            rows = survey(teacher, timeout, token=token, **tls)
        except ConnectionError:
            if time.monotonic() >= deadline:
                raise
            rows = []
        if sum(r["answers"] for r in rows) >= n or time.monotonic() >= deadline:
            return rows
        time.sleep(1.0)


def _table(rows: list[dict]) -> str:
    out = [f"{'replica':<44} {'model':<16} {'fingerprint':<12} {'vocab':>6} {'queue':>5} {'ok':>6} {'failed':>6} {'tokens':>9}  status"]
    for r in rows:
        ld = r["load"] or {}
        status = "answers" if r["answers"] else f"no answer: {r['error']}"
        if r["answers"] and not r["matches"]:
            status = "answers, but serves another model than the first replica (a client refuses it)"
        out.append(f"{r['address']:<44} {str(r['model']):<16} {str(r['fingerprint'])[:12]:<12} {str(r['vocab_size']):>6} "
                   f"{ld.get('queue_depth', '-'):>5} {ld.get('requests_ok', '-'):>6} {ld.get('requests_failed', '-'):>6} {ld.get('answer_tokens', '-'):>9}  {status}")
    if not rows:
        out.append("(no replica found)")
    return "\n".join(out)


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("info", help="list the replicas behind a teacher address, with model and load", description=__doc__,
                              epilog="exit codes:\n  0  every replica found answered\n  1  no replica found, or one did not answer\n"
                                     "  2  a wrong address or token file",
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", required=True, help="http://HOST:PORT or zenoh:ENDPOINT, comma-separated for several")
    p.add_argument("--json", action="store_true", help="print one JSON list")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per replica")
    p.add_argument("--wait-for", type=int, default=0, metavar="N", help="ask again every second until N replicas answer (0: ask once)")
    p.add_argument("--ready-timeout", type=float, default=600.0, help="seconds --wait-for waits at most (as `sopd cluster up`'s)")
    add_token_file_flag(p)
    add_tls_client_flags(p)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if args.wait_for < 0:
        print("error: --wait-for must be >= 0", file=sys.stderr)
        return 2
    try:
        token, tls = read_token(args.teacher_token_file), {"ca_cert": args.ca_cert, "allow_insecure": args.allow_insecure}
        rows = (wait_for(args.teacher, args.wait_for, args.ready_timeout, args.timeout, token, **tls) if args.wait_for
                else survey(args.teacher, args.timeout, token=token, **tls))
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(rows) if args.json else _table(rows))
    answering = sum(r["answers"] for r in rows)
    return 0 if rows and answering == len(rows) and answering >= args.wait_for else 1

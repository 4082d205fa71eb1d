"""`sopd teacher score-store`: the teacher's replies to a dataset's reference answers, stored once.

Every record with a reference answer (a human label, or the teacher's own from `sopd teacher
label`) is scored by the teacher at the training temperature and k, as the trainer would ask
(the same messages, the reference's ids followed by EOS), and the reply goes into a store
(`student_worker/teacher_store.py`) that `sopd student train --teacher-store DIR` reads instead of
asking again. Off-policy KD then needs no teacher at training time, and SOPD asks only about the
student's own samples. `sopd teacher label --store-distributions` runs this on its own output.

Resumable: a job killed halfway and run again scores only what the store lacks and ends with the
same store as one uninterrupted run (the store's shards are filled in the data's order). Duplicate
records (the same prompt and answer) are stored once.

The reference's ids come from the teacher's tokenizer (`/v1/tokenize`) and its EOS, which are the
student's when their tokenizers are identical (the trainer checks the fingerprint); with a student
whose tokenizer only shares the teacher's ids, give `--student DIR` so that the ids are the
trainer's own.
"""

from __future__ import annotations

import argparse
import sys
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from protocol.address import LOCAL_PREFIX
from protocol.auth import read_token
from protocol.client import RetryPolicy, TeacherClient, TeacherUnavailable
from protocol.errors import SopdError
from protocol.flags import add_token_file_flag
from student_worker.config import TrainConfig
from student_worker.data import DataError, Record, load_records
from student_worker.rollout import teacher_messages
from student_worker.teacher_store import SHARD_ENTRIES, StoreHeader, StoreWriter, default_path, entry_key, prompt_digest

EXIT_CODES = {0: "the store holds a reply for every record with a reference answer",
              2: "a wrong argument, data file or store (another teacher's, or damaged), or the teacher refused a request",
              3: "the teacher was unreachable past --timeout"}
DEFAULTS = TrainConfig()  # the trainer's temperature and k are the store's defaults


@dataclass
class FillSummary:
    records: int = 0
    without_reference: int = 0  # prompts only: nothing to store
    already: int = 0  # held by the store before this job (a resumed job's earlier part)
    duplicates: int = 0  # the same prompt and answer as an earlier record
    scored: int = 0
    positions: int = 0  # answer tokens in the store
    bytes: int = 0  # the shards' bytes
    dropped: tuple[str, ...] = ()  # damaged shards found and written again

    def line(self, store: Path) -> str:
        per = f", {self.bytes / self.positions:.1f} bytes per answer token" if self.positions else ""
        fixed = f"; rewrote damaged shards {', '.join(self.dropped)}" if self.dropped else ""
        return (f"stored the teacher's replies to {self.records - self.without_reference} reference answers in {store} "
                f"({self.scored} scored now, {self.already} held already, {self.duplicates} duplicates, "
                f"{self.without_reference} records without one){fixed}; {self.positions} answer tokens, {self.bytes} bytes{per}")


def connect(teacher: str, *, timeout: float = 300.0, token: str | None = None):
    """A client of the teacher at `teacher`: http/zenoh addresses, or `local:DIR` (the engine here)."""
    if teacher.startswith(LOCAL_PREFIX):
        from teacher_server.local import LocalTeacher

        return LocalTeacher(teacher[len(LOCAL_PREFIX):])
    return TeacherClient(teacher, timeout=timeout, retry=RetryPolicy(deadline_s=timeout), token=token)


def remote_tokenizer(client) -> Callable[[str], list[int]]:
    """The trainer's reference ids (`rollout.reference_answer`) from the teacher's own tokenizer:
    its `/v1/tokenize` ids and its EOS (equal to the student's when the fingerprints are)."""
    eos = client.info().tokenizer.special_tokens.get("eos_token")
    if eos is None:
        raise DataError("the teacher's tokenizer names no EOS token; give --student DIR to tokenize as the trainer does")
    return lambda text: list(client.tokenize(text, add_special_tokens=False).ids) + [int(eos)]


def student_tokenizer(student: str | Path) -> Callable[[str], list[int]]:
    """The trainer's reference ids from the student's own tokenizer and EOS (`--student DIR`)."""
    from transformers import GenerationConfig

    from models.loading import load_processor
    from student_worker.rollout import tokenizer_of

    tokenizer = tokenizer_of(load_processor(str(student)))
    eos = tokenizer.eos_token_id  # the trainer's first EOS (models/sampling.eos_ids), else the generation config's
    if eos is None:
        try:
            ids = GenerationConfig.from_pretrained(str(student)).eos_token_id
        except OSError:
            ids = None
        eos = ids if isinstance(ids, int) or ids is None else (list(ids) or [None])[0]
    if eos is None:
        raise DataError(f"{student}: neither the generation config nor the tokenizer names an EOS token")
    return lambda text: tokenizer(text, add_special_tokens=False)["input_ids"] + [int(eos)]


def fill_store(client, records: list[Record], store: Path, *, temperature: float, top_k: int,
               tokenize: Callable[[str], list[int]], workers: int = 8, shard_entries: int = SHARD_ENTRIES) -> FillSummary:
    """Score every reference answer of `records` the store lacks, in the records' order, into `store`."""
    header = StoreHeader.of(client.info(), temperature=temperature, top_k=top_k)
    writer = StoreWriter(store, header, shard_entries=shard_entries)
    summary = FillSummary(records=len(records), dropped=tuple(writer.dropped))

    def job(record: Record):
        """(key, answer, reply); reply None when the store holds the key already."""
        messages, images = teacher_messages(record)
        answer = tokenize(record.reference)
        key = entry_key(prompt_digest(header, messages), answer)
        if key in writer:
            return key, answer, None
        reply = client.score(messages, [answer], images=images, temperature=temperature, top_k=top_k, logprobs_dtype="float16")
        return key, answer, reply

    seen: set[bytes] = set()
    window: deque = deque()
    pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="score-store")

    def take() -> None:  # the oldest job, in the records' order: the shards do not depend on timing
        key, answer, reply = window.popleft().result()
        if key in seen:
            summary.duplicates += 1
        elif reply is None:
            summary.already += 1
        else:
            writer.add(key, answer, reply)
            summary.scored += 1
        seen.add(key)

    try:
        for record in records:
            if record.reference is None:
                summary.without_reference += 1
                continue
            window.append(pool.submit(job, record))
            if len(window) >= 4 * max(1, workers):
                take()
        while window:
            take()
    finally:
        pool.shutdown(cancel_futures=True)  # after a failure, what was not sent is not sent; nothing half-written is kept
    writer.close()
    summary.positions = sum(int(s["positions"]) for s in writer.shards)
    summary.bytes = sum(int(s["bytes"]) for s in writer.shards)
    return summary


def score_store(teacher: str, data: Path, store: Path | None = None, *, temperature: float = DEFAULTS.temperature,
                top_k: int = DEFAULTS.top_k, student: str | Path | None = None, workers: int = 8, timeout: float = 300.0,
                token: str | None = None, shard_entries: int = SHARD_ENTRIES) -> tuple[Path, FillSummary]:
    """`sopd teacher score-store`: the store of `data`'s reference answers (default beside the data)."""
    store = Path(store) if store is not None else default_path(Path(data))
    records = load_records(str(data))
    client = connect(teacher, timeout=timeout, token=token)
    try:
        tokenize = student_tokenizer(student) if student is not None else remote_tokenizer(client)
        return store, fill_store(client, records, store, temperature=temperature, top_k=top_k, tokenize=tokenize,
                                 workers=workers, shard_entries=shard_entries)
    finally:
        client.close()


def add_store_flags(p: argparse.ArgumentParser) -> None:
    """The scoring a store holds: the trainer's (--temperature, --top-k) unless told otherwise."""
    p.add_argument("--temperature", type=float, default=DEFAULTS.temperature,
                   help=f"lambda of the stored replies: the trainer's --temperature (default {DEFAULTS.temperature})")
    p.add_argument("--top-k", type=int, default=DEFAULTS.top_k, help=f"top-k entries stored per position: the trainer's --top-k (default {DEFAULTS.top_k})")
    p.add_argument("--shard-entries", type=int, default=SHARD_ENTRIES, metavar="N",
                   help=f"answers per store shard (default {SHARD_ENTRIES}): a killed job loses at most the shard it was filling")
    p.add_argument("--student", default=None, metavar="DIR",
                   help="the student model folder: its tokenizer turns the references into ids, as the trainer does (default: the teacher's tokenizer, the same ids when the two are identical)")


def add_cli(subparsers) -> None:
    epilog = "exit codes:\n" + "\n".join(f"  {code}  {why}" for code, why in EXIT_CODES.items())
    p = subparsers.add_parser("score-store", help="store the teacher's replies to a dataset's reference answers, for training without asking again",
                              description=__doc__, epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", required=True, help="teacher address: http://127.0.0.1:8000, zenoh:tcp/127.0.0.1:7447 (comma-separated for several), or local:DIR (the model folder, loaded here)")
    p.add_argument("--data", type=Path, required=True, help="chat JSONL (a file or a folder of *.jsonl) whose reference answers to score")
    p.add_argument("--store", type=Path, default=None, metavar="DIR", help="the store folder (default: beside the data, train.jsonl -> train.store/)")
    add_store_flags(p)
    p.add_argument("--workers", type=int, default=8, help="requests in flight at once")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the teacher per request, retries included")
    add_token_file_flag(p)
    p.set_defaults(func=_main)


def run_and_report(fn, line) -> int:
    """Run `fn`, map its errors to the exit codes, print `line(result)` on success."""
    try:
        result = fn()
    except TeacherUnavailable as e:
        print(f"error: {e.message}", file=sys.stderr)
        return 3
    except SopdError as e:
        print(f"error: {e.message}" + (f" (param: {e.param})" if e.param else ""), file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:  # DataError and StoreError are ValueErrors
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(line(result))
    return 0


def _main(args: argparse.Namespace) -> int:
    return run_and_report(
        lambda: score_store(args.teacher, args.data, args.store, temperature=args.temperature, top_k=args.top_k,
                            student=args.student, workers=args.workers, timeout=args.timeout,
                            token=read_token(args.teacher_token_file), shard_entries=args.shard_entries),
        lambda result: result[1].line(result[0]))


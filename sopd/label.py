"""`sopd teacher label`: the teacher's own answers to prompts, written as chat JSONL for SFT.

Sequence-level KD's data: each record's prompt (its messages and images, as the trainer sends
them: `student_worker.rollout.teacher_messages`) goes to `POST /v1/generate`, and the teacher's
greedy answer becomes the record's last assistant turn (a record that had one gets it replaced;
one that ended with the user's turn is a prompt). The output loads with `sopd student train
--data`: image paths are rewritten relative to the output file's folder, the record's other
fields (`id`, `action`, ...) are kept, and a `teacher` field records the model, the answer's
mean log-prob and why it ended.

Filters: `--min-confidence` drops answers whose mean log-prob (untempered) is below it;
`--require-parse navigation` drops answers the task's parser (task/answer.py) cannot read an
action from. An empty answer (EOS first) is always dropped: a record needs a reference.

Resumable: each answer is kept in `<out>.partial` as it arrives (sopd/label_journal.py). A job
killed halfway (SIGKILL, a lost teacher, Ctrl-C) and run again with the same arguments asks the
teacher only for the prompts that have no answer yet; the output is written once every prompt
has one, checked against the prompt list (count and ids), and the journal is then deleted.

`--engine vllm`: the same answers without a teacher service. `--teacher` names the teacher's model
folder, which vLLM loads in this process (sopd/label_vllm.py: the service's rendering, decoding
rule and confidence), and the prompts go to it in chunks of `--workers`, continuously batched
within each; the journal, the output and the filters are the ones above.

`--store-distributions [DIR]`: once the output is whole, the teacher scores each answer it wrote,
as the trainer will send it, at the training `--temperature` and `--top-k`, into a teacher store
(`sopd teacher score-store` on the output: sopd/score_store.py), so that training on these
labels asks the teacher only about the student's own samples. The store is resumable in turn: a
job killed while filling it, rerun, scores only what it lacks. With `--workers 1` the rerun's
store is the uninterrupted one's byte for byte; with concurrent requests the teacher batches
them, and its numbers move in their last digits with the batch (docs/WIRE.md).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from protocol.auth import read_token
from protocol.client import RetryPolicy, TeacherClient
from protocol.flags import add_tls_client_flags, add_token_file_flag
from protocol.schema import GeneratedAnswer
from sopd import score_store, vllm_flags
from sopd.label_journal import LabelJournal, record_key, verify_output
from student_worker.data import DataError, Record, parse_record, read_objects
from student_worker.rollout import teacher_messages
from student_worker.teacher_store import default_path
from task.answer import parse_answer

ENGINES = ("server", "vllm")
EXIT_CODES = {0: "labelled (some records may have been dropped by the filters: the summary says how many)",
              2: "a wrong argument or data file, or the teacher refused a request (the message says which)",
              3: "the teacher was unreachable past --timeout"}


@dataclass
class Summary:
    records: int = 0
    labelled: int = 0
    low_confidence: int = 0  # below --min-confidence
    unparseable: int = 0  # --require-parse found no action
    empty: int = 0  # the answer was its EOS alone

    def line(self, out: Path) -> str:
        return (f"labelled {self.labelled} of {self.records} records into {out} (dropped: {self.low_confidence} below "
                f"--min-confidence, {self.unparseable} unparseable, {self.empty} empty)")


def read_records(path: Path) -> list[tuple[dict, Record]]:
    """Every record of the data (a file, or the *.jsonl under a folder) as (its JSON object, its parse)."""
    out = [(obj, parse_record(obj, base_dir=base, index=i, source=source)) for i, (obj, base, source) in enumerate(read_objects(path))]
    if not out:
        raise DataError(f"{path}: no records")
    return out


def labelled_record(obj: dict, record: Record, answer: GeneratedAnswer, model: str, out_dir: Path) -> dict:
    """The record with the teacher's answer as its last assistant turn, its images relative to `out_dir`."""
    messages = record.prompt + [{"role": "assistant", "content": [{"type": "text", "text": answer.text}]}]
    images = [os.path.relpath(p, out_dir.resolve()) for p in record.images]
    teacher = {"model": model, "mean_logprob": answer.mean_logprob, "finish_reason": answer.finish_reason}
    return {**obj, "messages": messages, "images": images, "teacher": teacher}


def label(teacher: str, data: Path, out: Path, *, max_new_tokens: int | None = None, min_confidence: float | None = None,
          require_parse: str | None = None, workers: int = 16, timeout: float = 300.0, token: str | None = None,
          ca_cert: str | None = None, allow_insecure: bool = False) -> Summary:
    """Label every record of `data` with the teacher's greedy answer into `out` (written atomically).

    Resumable: the answers go to a journal beside `out` as they come (sopd/label_journal.py), and a
    rerun with the same arguments asks only for the prompts it lacks."""
    records = read_records(data)
    with TeacherClient(teacher, timeout=timeout, retry=RetryPolicy(deadline_s=timeout), token=token, ca_cert=ca_cert,
                       allow_insecure=allow_insecure) as client:
        model = client.info().model
        with open_journal(out, records, {"model": model, "max_new_tokens": max_new_tokens}) as journal:

            def answer(item: tuple[dict, Record]) -> GeneratedAnswer:
                messages, images = teacher_messages(item[1])
                return client.generate(messages, images=images, max_new_tokens=max_new_tokens).answers[0]

            answer_missing(journal, records, answer, workers)
    return write_output(journal, records, out, model, min_confidence=min_confidence, require_parse=require_parse)


def label_with_vllm(teacher, data: Path, out: Path, *, max_new_tokens: int | None = None, min_confidence: float | None = None,
                    require_parse: str | None = None, chunk: int = 256) -> Summary:
    """`label` with the teacher's checkpoint in vLLM in this process (`teacher`: a
    sopd.label_vllm.VllmTeacher): the same greedy answers, output and journal, the prompts a
    chunk per `generate` call, each chunk's answers kept before the next starts (a kill loses at
    most the chunk in flight). The journal names the engine: a rerun resumes only its own."""
    from sopd.label_vllm import DEFAULT_MAX_NEW_TOKENS

    records = read_records(data)
    with open_journal(out, records, {"model": teacher.name, "max_new_tokens": max_new_tokens, "engine": "vllm"}) as journal:
        todo = journal.missing()
        for start in range(0, len(todo), max(1, chunk)):
            indices = todo[start : start + max(1, chunk)]
            for i, answer in zip(indices, teacher.answer([records[i][1] for i in indices], max_new_tokens or DEFAULT_MAX_NEW_TOKENS)):
                journal.add(i, answer.model_dump())
    return write_output(journal, records, out, teacher.name, min_confidence=min_confidence, require_parse=require_parse)


def open_journal(out: Path, records: list[tuple[dict, Record]], settings: dict) -> LabelJournal:
    """The job's journal beside `out`: new, or the one a killed run with the same prompts and
    `settings` left (JournalError when it was another job's)."""
    return LabelJournal(out, [record_key(obj) for obj, _ in records], settings)


def answer_missing(journal: LabelJournal, records: list[tuple[dict, Record]], answer, workers: int) -> None:
    """`answer(record)` for every record the journal lacks, `workers` at a time, each kept as it
    arrives (a kill loses only the answers in flight). The first failure stops the job: the
    requests not sent yet are not sent, the answers already kept stay for the rerun."""
    todo = journal.missing()
    pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="label")
    try:
        futures = {pool.submit(answer, records[i]): i for i in todo}
        for fut in as_completed(futures):
            journal.add(futures[fut], fut.result().model_dump())
    finally:
        pool.shutdown(cancel_futures=True)


def write_output(journal: LabelJournal, records: list[tuple[dict, Record]], out: Path, model: str, *,
                 min_confidence: float | None = None, require_parse: str | None = None) -> Summary:
    """`out` from a complete journal, in the data's order, through the filters; read back and
    checked against the prompt list (count and ids) before the journal is deleted."""
    journal.verify()  # every prompt answered once, by its own key
    summary = Summary(records=len(records))
    kept_ids = []
    tmp = out.with_name(out.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as fh:
        for entry in journal.entries():
            obj, record = records[entry["index"]]
            ans = GeneratedAnswer.model_validate(entry["answer"])
            if not ans.text.strip():
                summary.empty += 1
            elif min_confidence is not None and ans.mean_logprob < min_confidence:
                summary.low_confidence += 1
            elif require_parse == "navigation" and parse_answer(ans.text).action is None:
                summary.unparseable += 1
            else:
                fh.write(json.dumps(labelled_record(obj, record, ans, model, out.parent), ensure_ascii=False) + "\n")
                summary.labelled += 1
                kept_ids.append(obj.get("id"))
    try:
        verify_output(tmp, kept_ids, summary.labelled)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(out)
    journal.remove()
    return summary


def add_cli(subparsers) -> None:
    epilog = "exit codes:\n" + "\n".join(f"  {code}  {why}" for code, why in EXIT_CODES.items())
    p = subparsers.add_parser("label", help="write the teacher's answers to prompts as chat JSONL (sequence-level KD data)",
                              description=__doc__, epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", required=True, help="teacher address: http://127.0.0.1:8000 or zenoh:tcp/127.0.0.1:7447 (comma-separated for "
                                                   "several); with --engine vllm the teacher's model folder (DIR or local:DIR)")
    p.add_argument("--engine", default="server", choices=ENGINES,
                   help="server (the default): ask the teacher service at --teacher; vllm: load the teacher's checkpoint into vLLM in "
                        "this process and generate the same greedy answers in bulk (needs vllm: pip install 'sopd[vllm]')")
    p.add_argument("--data", type=Path, required=True, help="chat JSONL (a file or a folder of *.jsonl): the prompts")
    p.add_argument("--out", type=Path, required=True, help="the labelled chat JSONL to write (answers are kept in OUT.partial until it is whole: rerun to continue)")
    p.add_argument("--max-new-tokens", type=int, default=None, help="longest answer (default: the teacher's --max-new-tokens)")
    p.add_argument("--min-confidence", type=float, default=None, metavar="LOGPROB",
                   help="drop answers whose mean token log-prob (the teacher's, untempered) is below this, e.g. -0.5")
    p.add_argument("--require-parse", choices=["navigation"], default=None,
                   help="drop answers the task's parser reads no action from (task/answer.py)")
    p.add_argument("--workers", type=int, default=None, help="requests in flight at once: the teacher decodes the concurrent ones together, so "
                                                              "enough to fill its batches (default 16); with --engine vllm the prompts per "
                                                              "generate call, each call's answers kept before the next (default --vllm-max-num-seqs)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the teacher per request, retries included")
    p.add_argument("--store-distributions", nargs="?", const="beside", default=None, type=str, metavar="DIR",
                   help="also store the teacher's reply to each answer it wrote, at the training --temperature and --top-k, in "
                        "a teacher store (default DIR: beside OUT, teacher.jsonl -> teacher.store/) that `sopd student train "
                        "--teacher-store DIR` trains on without asking the teacher again (sopd/score_store.py; resumable too)")
    score_store.add_store_flags(p)
    add_token_file_flag(p)
    add_tls_client_flags(p)
    vllm_flags.add_flags(p)
    p.set_defaults(func=_main)


def _vllm_main(args: argparse.Namespace) -> int:
    """--engine vllm: the teacher's folder into vLLM here, then `label_with_vllm`."""
    folder = Path(args.teacher.removeprefix("local:"))
    if "://" in args.teacher or args.teacher.startswith("zenoh:") or not (folder / "config.json").is_file():
        print(f"error: --teacher {args.teacher!r}: --engine vllm runs the teacher's checkpoint in this process, so --teacher names its "
              "model folder (DIR or local:DIR, holding config.json), not a service address", file=sys.stderr)
        return 2
    if args.store_distributions is not None:
        print("error: --store-distributions asks a served teacher to score the answers: label with --engine vllm first, then run "
              "`sopd teacher score-store` against the teacher service", file=sys.stderr)
        return 2
    try:
        from models.vllm_engine import require
        from sopd.label_vllm import VllmTeacher

        require()
        settings = vllm_flags.settings_from(args)
        records = read_records(args.data)
        teacher = VllmTeacher(folder, settings, max_images=max(1, max(len(r.images) for _, r in records)))
        summary = label_with_vllm(teacher, args.data, args.out, max_new_tokens=args.max_new_tokens, min_confidence=args.min_confidence,
                                  require_parse=args.require_parse, chunk=args.workers or settings.max_num_seqs)
    except (OSError, ValueError, RuntimeError) as e:  # DataError, JournalError are ValueErrors; RuntimeError: no vllm
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary.line(args.out))
    return 0


def _main(args: argparse.Namespace) -> int:
    if args.engine == "vllm":
        return _vllm_main(args)
    code = score_store.run_and_report(
        lambda: label(args.teacher, args.data, args.out, max_new_tokens=args.max_new_tokens, min_confidence=args.min_confidence,
                      require_parse=args.require_parse, workers=args.workers or 16, timeout=args.timeout,
                      token=read_token(args.teacher_token_file), ca_cert=args.ca_cert, allow_insecure=args.allow_insecure),
        lambda summary: summary.line(args.out))
    if code != 0 or args.store_distributions is None:
        return code
    store = default_path(args.out) if args.store_distributions == "beside" else Path(args.store_distributions)
    return score_store.run_and_report(
        lambda: score_store.score_store(args.teacher, args.out, store, temperature=args.temperature, top_k=args.top_k,
                                        student=args.student, workers=args.workers or 16, timeout=args.timeout,
                                        token=read_token(args.teacher_token_file), shard_entries=args.shard_entries),
        lambda result: result[1].line(result[0]))

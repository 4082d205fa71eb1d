"""`sopd eval`: how well a student does the task. Greedy answers on a chat JSONL, parsed into the
five parts, scored by the paper's metrics.

Figures (all in `EvalResult`): Action accuracy (exact match of the parsed action; an unparseable
answer is wrong), macro-F1 and per-action accuracy (the classes are long-tailed), the confusion
matrix, the number of unparseable answers, and Per-cos / Rea-cos: the mean cosine of the
Sentence-BERT embeddings (models/sentence.py) of the generated vs reference perception and
reasoning parts, a missing generated part scoring 0. The gold action is parsed from each record's
reference answer; records without a reference (unlabelled prompts) or whose reference names no
action are skipped and counted.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from student_worker.data import Record, load_records
from student_worker.rollout import PromptPrefetch, SamplingConfig, StudentPrompt, generate, tokenizer_of
from student_worker.student import eos_and_pad
from task import metrics
from task.answer import ACTIONS, parse_answer


@dataclass
class EvalResult:
    """Every figure of one evaluation (`to_dict` is what `--json` prints)."""

    n: int  # examples scored
    accuracy: float
    macro_f1: float
    per_action_accuracy: dict[str, float | None]
    f1_per_action: dict[str, float | None]
    unparseable: int
    per_cos: float | None  # None when the encoder was not used
    rea_cos: float | None
    confusion: list[list[int]]  # [gold action][predicted action, then unparsed]
    skipped: int = 0  # records without a reference or without a gold action
    answers: list[dict] = field(default_factory=list, repr=False)  # per example: id, gold, pred, text

    def to_dict(self, with_answers: bool = False) -> dict:
        d = asdict(self)
        if not with_answers:
            d.pop("answers")
        return d

    def confusion_table(self) -> str:
        return metrics.confusion_table(np.array(self.confusion))

    def summary(self) -> str:
        cos = "" if self.per_cos is None else f", Per-cos {self.per_cos:.3f}, Rea-cos {self.rea_cos:.3f}"
        per = ", ".join(f"{a} {v:.2f}" for a, v in self.per_action_accuracy.items() if v is not None)
        return (f"{self.n} examples: Action accuracy {self.accuracy:.3f}, macro-F1 {self.macro_f1:.3f}{cos}, "
                f"unparseable {self.unparseable}" + (f", skipped {self.skipped}" if self.skipped else "")
                + f"\nper-action accuracy: {per}")


def greedy_answers(model, prompts: list[StudentPrompt], max_new_tokens: int, eos_ids, pad_id: int,
                   suppress_ids=()) -> list[list[int]]:
    """One greedy answer per prompt, cut after its first EOS: the rollouts' batched, left-padded
    `generate` (one call for all prompts) without seeds."""
    sampling = SamplingConfig(max_new_tokens=max_new_tokens, eos_ids=tuple(eos_ids), pad_id=pad_id,
                              suppress_ids=tuple(suppress_ids))
    return [answers[0] for answers in generate(model, prompts, sampling, None)]


@dataclass
class TaskCounts:
    """The sums every figure is a function of: add them over batches or ranks, then `result`."""

    confusion: np.ndarray  # [6, 7] int counts (metrics.confusion_matrix)
    cos: np.ndarray  # [4] perception cosine sum, its count, reasoning cosine sum, its count
    skipped: int = 0
    with_cosine: bool = True

    def vector(self) -> list[float]:
        """Flat, for an all-reduce (sum)."""
        return [*self.confusion.ravel().tolist(), *self.cos.tolist(), float(self.skipped)]

    def from_vector(self, v) -> "TaskCounts":
        k = self.confusion.size
        return TaskCounts(np.rint(np.asarray(v[:k])).astype(np.int64).reshape(self.confusion.shape),
                          np.asarray(v[k : k + 4], dtype=np.float64), int(round(v[k + 4])), self.with_cosine)

    def result(self, answers: list[dict] = ()) -> EvalResult:
        m = self.confusion
        if m.sum() == 0:
            raise ValueError(f"no record has a reference answer naming an action ({self.skipped} skipped)")
        per_sum, per_n, rea_sum, rea_n = self.cos.tolist()
        return EvalResult(
            n=int(m.sum()), accuracy=metrics.accuracy_of(m), macro_f1=metrics.macro_f1_of(m),
            per_action_accuracy=metrics.per_action_accuracy_of(m), f1_per_action=metrics.f1_of(m),
            unparseable=int(m[:, -1].sum()),
            per_cos=per_sum / per_n if self.with_cosine and per_n else None,
            rea_cos=rea_sum / rea_n if self.with_cosine and rea_n else None,
            confusion=m.tolist(), skipped=self.skipped, answers=list(answers),
        )


def count(records: list[Record], texts: list[str], encoder=None) -> tuple[TaskCounts, list[dict]]:
    """The sums for generated `texts` (one per record) against the records' references, and one
    row per scored example (source, gold, pred, text, problems)."""
    if len(records) != len(texts):
        raise ValueError(f"{len(records)} records but {len(texts)} answers")
    gold, pred, answers, refs, gens = [], [], [], [], []
    skipped = 0
    for record, text in zip(records, texts):
        ref = parse_answer(record.reference) if record.reference is not None else None
        if ref is None or ref.action is None:
            skipped += 1
            continue
        got = parse_answer(text)
        gold.append(ref.action)
        pred.append(got.action)
        refs.append(ref)
        gens.append(got)
        answers.append({"source": record.source, "gold": ref.action, "pred": got.action, "text": text,
                        "problems": list(got.problems)})
    confusion = metrics.confusion_matrix(gold, pred) if gold else np.zeros((len(ACTIONS), len(ACTIONS) + 1), np.int64)
    cos = np.zeros(4)
    if encoder is not None and gold:
        cos[0:2] = _part_cosine(encoder, refs, gens, "perception")
        cos[2:4] = _part_cosine(encoder, refs, gens, "reasoning")
    return TaskCounts(confusion, cos, skipped, with_cosine=encoder is not None), answers


def score(records: list[Record], texts: list[str], encoder=None) -> EvalResult:
    """The figures for generated `texts` (one per record) against the records' references."""
    counts, answers = count(records, texts, encoder)
    return counts.result(answers)


def _part_cosine(encoder, refs, gens, part: str) -> tuple[float, int]:
    """(sum, count) of the cosine over the examples whose reference has the part; a missing
    generated part scores 0."""
    pairs = [(r.part(part), g.part(part)) for r, g in zip(refs, gens) if r.part(part)]
    if not pairs:
        return 0.0, 0
    cos = metrics.cosine(encoder.encode([r for r, _ in pairs]), encoder.encode([g or " " for _, g in pairs]))
    cos[[not g for _, g in pairs]] = 0.0
    return float(cos.sum()), len(pairs)


def greedy_texts(model, processor, records: list[Record], *, max_new_tokens: int = 256, batch_size: int = 8,
                 progress: bool = True, suppress_ids=()) -> list[str]:
    """The greedy answer of `model` (an unwrapped HF model) to each record's prompt, as text.

    Vision placeholders and `<|im_start|>` are never generated (models/special_tokens.py), nor
    `suppress_ids` (e.g. ids the teacher's vocabulary lacks).
    """
    from models.special_tokens import forbidden_answer_ids

    tokenizer = tokenizer_of(processor)
    eos_ids, pad_id = eos_and_pad(model, tokenizer)  # the rollouts' own
    suppress = tuple(sorted(set(forbidden_answer_ids(tokenizer)) | set(suppress_ids)))
    was_training = model.training
    model.eval()
    texts: list[str] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(records), desc="eval", unit="answer", dynamic_ncols=True, file=sys.stderr)
    prefetch = PromptPrefetch(records, processor)  # the next chunk renders while this one generates
    try:
        for start in range(0, len(records), batch_size):
            chunk = list(range(start, min(start + batch_size, len(records))))
            upcoming = range(start + batch_size, min(start + 2 * batch_size, len(records)))
            prompts = prefetch.take(chunk, then=upcoming)
            for ids in greedy_answers(model, prompts, max_new_tokens, eos_ids, pad_id, suppress):
                texts.append(tokenizer.decode(ids, skip_special_tokens=True))
            if bar is not None:
                bar.update(len(chunk))
    finally:
        prefetch.close()
        if bar is not None:
            bar.close()
        model.train(was_training)
    return texts


def evaluate(model, processor, records: list[Record], *, max_new_tokens: int = 256, batch_size: int = 8,
             encoder=None, progress: bool = True) -> EvalResult:
    """Greedy answers for `records` from `model` (an unwrapped HF model), then `score`."""
    texts = greedy_texts(model, processor, records, max_new_tokens=max_new_tokens, batch_size=batch_size,
                         progress=progress)
    return score(records, texts, encoder)


def task_figures(model, processor, records: list[Record], *, max_new_tokens: int, batch_size: int, encoder=None,
                 suppress_ids=(), all_reduce=None) -> dict[str, float | int | None]:
    """For the trainer: greedy answers to `records` (this rank's share), the counts summed over
    ranks with `all_reduce` (list[float] -> list[float]; None in one process), and the figures
    as flat `task_*` keys for metrics.jsonl. Every rank must call it (FSDP: in step)."""
    texts = greedy_texts(model, processor, records, max_new_tokens=max_new_tokens, batch_size=batch_size,
                         progress=False, suppress_ids=suppress_ids)
    counts, _ = count(records, texts, encoder)
    if all_reduce is not None:
        counts = counts.from_vector(all_reduce(counts.vector()))
    r = counts.result()
    return {"task_accuracy": r.accuracy, "task_macro_f1": r.macro_f1, "task_per_cos": r.per_cos,
            "task_rea_cos": r.rea_cos, "task_unparseable": r.unparseable, "task_n": r.n}


def write_outputs(result: EvalResult, out: str | Path) -> None:
    """OUT/eval.json (every figure), answers.jsonl, confusion.txt and confusion.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    with (out / "answers.jsonl").open("w", encoding="utf-8") as fh:
        fh.writelines(json.dumps(a, ensure_ascii=False) + "\n" for a in result.answers)
    (out / "confusion.txt").write_text(result.confusion_table() + "\n")
    metrics.save_confusion_png(np.array(result.confusion), out / "confusion.png")


def run_cli(args: argparse.Namespace) -> int:
    from models.loading import load_model, load_processor, resolve_device

    torch.manual_seed(0)
    device = resolve_device(args.device)
    records = load_records(args.data, limit=args.limit)
    encoder = None
    if not args.no_cosine:
        from models.sentence import SentenceEncoder

        encoder = SentenceEncoder(device=device)
    model = load_model(args.model, device=device)
    processor = load_processor(args.model)
    result = evaluate(model, processor, records, max_new_tokens=args.max_new_tokens, batch_size=args.batch_size,
                      encoder=encoder, progress=not args.no_progress)
    if args.out:
        write_outputs(result, args.out)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(result.summary())
        print(result.confusion_table())
        if args.out:
            print(f"-> {args.out}/eval.json, answers.jsonl, confusion.txt, confusion.png")
    return 0


EXIT_CODES = """exit codes:
  0  done: the figures are printed (and written to --out)
  1  an error with its traceback: no model or data at the paths, or no record has a reference
     answer naming an action"""


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register `eval` on the top-level `sopd` subparsers."""
    p = subparsers.add_parser("eval", help="score a student on a chat JSONL (Action accuracy, macro-F1, Per-/Rea-cos)",
                              description=__doc__.split("\n\n")[0], epilog=EXIT_CODES,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="the student folder (a checkpoint's model or a preset)")
    p.add_argument("--data", required=True, help="chat JSONL (file or folder) with reference answers")
    p.add_argument("--max-new-tokens", type=int, default=256, help="answer budget; above the answers' length (default 256)")
    p.add_argument("--batch-size", type=int, default=8, help="prompts rendered and generated together (default 8)")
    p.add_argument("--limit", type=int, default=None, help="only the first N records")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ... (default auto: cuda when available)")
    p.add_argument("--no-cosine", action="store_true", help="skip Per-cos/Rea-cos (no Sentence-BERT load)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    p.add_argument("--out", type=Path, help="also write eval.json, answers.jsonl, confusion.txt/.png here")
    p.set_defaults(func=run_cli)
    return p


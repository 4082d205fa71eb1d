"""The remedies for distillation that does not transfer, each measured against SFT-only at one budget.

Every row continues the demo's warm start (or, where it says, its teacher-labelled data) with one
`sopd student train` command, for each seed, and is scored greedily on the test split. Each run and
each evaluation is cached under WORK/diagnose/ (benchmarks/diagnose_transfer.py's folder, whose
teacher labels it reuses), so a rerun redoes nothing that finished; `--rows` picks rows by regex.

    .venv/bin/python benchmarks/transfer_remedies.py --work runs/demo --rows . --write docs/RESULTS.md \
        --fresh-test runs/demo/data/fresh-seed424242/test.jsonl   # every row, each with its own seeds
    # --fresh-test without --rows rescores only the rows already scored on that split

The table gives mean ± sample sd over seeds and, for every row, its difference from the SFT-only row
of the same budget in standard errors of the difference (SE = sqrt(sd_a^2/n_a + sd_b^2/n_b)).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from diagnose_transfer import Bench, fmt, teacher_labels  # noqa: E402
from sopd import stages  # noqa: E402
from compare_methods import write_section  # noqa: E402
from student_worker.data import rebase_images  # noqa: E402

BEGIN, END = "<!-- transfer_remedies:begin -->", "<!-- transfer_remedies:end -->"


@dataclass(frozen=True)
class Row:
    """One continuation: its data (a key of `data_files`), its flags, and the SFT-only row it is
    judged against (same updates)."""

    name: str
    data: str
    flags: tuple[str, ...]
    baseline: str | None = None  # slug of the SFT-only row with the same budget
    seeds: tuple[int, ...] = (0,)  # the seeds it was run with (--seeds overrides)
    start: str | None = None  # slug of a row whose student (same seed) it continues; None: the warm start

    @property
    def needs_teacher(self) -> bool:
        from student_worker.loss import METHODS

        return METHODS[self.flags[self.flags.index("--method") + 1]].needs_teacher


def _flags(method: str, lr: float, steps: int, *more: str) -> tuple[str, ...]:
    return ("--method", method, "--lr", str(lr), "--max-steps", str(steps), *more)


ROWS: dict[str, Row] = {
    # SFT-only, its learning rate searched at the demo's 100 updates (lr 3e-4: diagnose_transfer.py's
    # sequence-level KD table, 3 seeds)
    "sft-lr1e-3": Row("SFT-only, lr 1e-3", "labelled", _flags("sft", 1e-3, 100)),
    "sft-lr3e-3": Row("SFT-only, lr 3e-3", "labelled", _flags("sft", 3e-3, 100)),
    # no labels: the teacher's greedy answers to the 1,000 unlabelled prompts, one pass = 125 updates
    "kd-tanswers-lr1e-3": Row("KD on the teacher's answers (no labels), lr 1e-3", "teacher_answers",
                              _flags("kd", 1e-3, 125), "sft-lr1e-3", seeds=(0, 1, 2)),
    "seqkd-tanswers-lr1e-3": Row("SFT on the teacher's answers (no labels), lr 1e-3", "teacher_answers",
                                 _flags("sft", 1e-3, 125), "sft-lr1e-3"),
    # three passes over the teacher's answers (375 updates), SFT-only at the same budget
    "sft-lr1e-3-375": Row("SFT-only, lr 1e-3, 375 updates", "labelled", _flags("sft", 1e-3, 375), seeds=(0, 1, 2, 3, 4)),
    # the baseline of the 375-update rows: its lr chosen on the validation split (`--validation`)
    "sft-lr3e-3-375": Row("SFT-only, lr 3e-3, 375 updates", "labelled", _flags("sft", 3e-3, 375), seeds=(0, 1, 2)),
    "sft-lr3e-4-375": Row("SFT-only, lr 3e-4, 375 updates", "labelled", _flags("sft", 3e-4, 375)),
    "sft-lr1e-3-375-constant": Row("SFT-only, lr 1e-3 constant (no decay), 375 updates", "labelled",
                                   _flags("sft", 1e-3, 375, "--schedule", "constant")),
    "kd-tanswers-lr3e-3-375": Row("KD on the teacher's answers (no labels), lr 3e-3, 375 updates", "teacher_answers",
                                  _flags("kd", 3e-3, 375), "sft-lr3e-3-375", seeds=(0, 1, 2)),
    "kd-tanswers-lr3e-3-625": Row("KD on the teacher's answers (no labels), lr 3e-3, 625 updates (five passes)", "teacher_answers",
                                  _flags("kd", 3e-3, 625), "sft-lr3e-3-375"),
    "sopd-mixed-f0.25-lr1e-3-375": Row("SOPD, a quarter on-policy, on the labels x5 + the teacher's answers, lr 1e-3, 375 updates "
                                       "(run before references were kept whole: the mask applied to them too)",
                                       "mixed", _flags("sopd", 1e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record", "--reference-divergence", "jsd"), "sft-lr3e-3-375"),
    "sopd-mixed-f0.25-lr3e-3-375": Row("SOPD, a quarter on-policy, on the labels x5 + the teacher's answers, lr 3e-3, 375 updates",
                                       "mixed", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record", "--reference-divergence", "jsd"), "sft-lr3e-3-375",
                                       seeds=(0, 1)),
    # taking the last row apart: no on-policy share; no labels; the on-policy share without labels
    "sopd-mixed-f0-lr3e-3-375": Row("SOPD's loss on the references only (no samples), labels x5 + the teacher's answers, lr 3e-3",
                                    "mixed", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0", "--reference-divergence", "jsd"), "sft-lr3e-3-375"),
    "kd-mixed-lr3e-3-375": Row("KD on the labels x5 + the teacher's answers, lr 3e-3", "mixed",
                               _flags("kd", 3e-3, 375), "sft-lr3e-3-375"),
    "sopd-tanswers-f0.25-lr3e-3-375": Row("SOPD, a quarter on-policy, on the teacher's answers only (no labels, no SFT term), lr 3e-3",
                                          "teacher_answers", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record", "--sft-weight", "0", "--reference-divergence", "jsd"),
                                          "sft-lr3e-3-375"),
    "sopd-tanswers-f0-lr3e-3-375": Row("SOPD's loss (JSD) on the teacher's answers only, no samples, lr 3e-3",
                                       "teacher_answers", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0", "--sft-weight", "0", "--reference-divergence", "jsd"),
                                       "sft-lr3e-3-375"),
    "sopd-tanswers-f0.25-prefix0.4-lr3e-3-375": Row(
        "SOPD, a quarter on-policy, the samples supervised on their first 40% only, on the teacher's answers, lr 3e-3",
        "teacher_answers", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record", "--sft-weight", "0", "--distill-prefix", "0.4", "--reference-divergence", "jsd"),
        "sft-lr3e-3-375"),
    # the divergence, the largest step above: forward KL with the on-policy quarter; JSD at lambda 1
    "fkl-tanswers-f0.25-lr3e-3-375": Row("forward KL, a quarter on-policy, on the teacher's answers (no labels), lr 3e-3",
                                         "teacher_answers", _flags("fkl", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record"),
                                         "sft-lr3e-3-375", seeds=(0, 1)),
    "sopd-tanswers-f0-t1-lr3e-3-375": Row("SOPD's loss (JSD) at lambda 1 on the teacher's answers only, no samples, lr 3e-3",
                                          "teacher_answers", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0", "--sft-weight", "0",
                                                                    "--temperature", "1", "--reference-divergence", "jsd"), "sft-lr3e-3-375"),
    # Rows above marked --reference-divergence jsd ran before sopd's references got forward KL.
    # SOPD as it ships: forward KL on the references (the teacher's answers), the paper's JSD and
    # mask on the student's own samples (a quarter of the records each epoch)
    "sopd-refkl-tanswers-f0.25-lr3e-3-375": Row(
        "SOPD (forward KL on references, JSD + mask on samples), a quarter on-policy, the teacher's answers (no labels, no SFT term)",
        "teacher_answers", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record", "--sft-weight", "0"), "sft-lr3e-3-375"),
    "sopd-refkl-mixed-f0.25-lr3e-3-375": Row(
        "SOPD (forward KL on references, JSD + mask on samples), a quarter on-policy, labels x5 + the teacher's answers",
        "mixed", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record"), "sft-lr3e-3-375"),
    # more prompts for the teacher to answer: 3,000 instead of 1,000, one pass at the same budget
    "kd-tanswers3k-lr3e-3-375": Row("KD on the teacher's answers to 3,000 prompts (no labels), lr 3e-3, 375 updates (one pass)",
                                    "teacher_answers_3k", _flags("kd", 3e-3, 375), "sft-lr3e-3-375"),
    "kd-tanswers3k-lr3e-3-1125": Row("KD on the teacher's answers to 3,000 prompts (no labels), lr 3e-3, 1,125 updates (three passes)",
                                     "teacher_answers_3k", _flags("kd", 3e-3, 1125), "sft-lr3e-3-1125", seeds=(0, 1, 2)),
    "sopd-refkl-mixed1-3k-f0.25-lr3e-3-1125": Row(
        "SOPD as it ships, on the labels once + the teacher's answers to 3,000 prompts, 1,125 updates (three passes)",
        "mixed1_3k", _flags("sopd", 3e-3, 1125, "--on-policy-fraction", "0.25", "--on-policy-draw", "record"), "sft-lr3e-3-1125", seeds=(0, 1, 2)),
    # SFT-only at the 1,125 updates of the two rows above, its lr searched; 3e-3 is its best there
    # and the two rows' baseline
    "sft-lr1e-3-1125": Row("SFT-only, lr 1e-3, 1,125 updates", "labelled", _flags("sft", 1e-3, 1125), seeds=(0, 1, 2)),
    "sft-lr3e-3-1125": Row("SFT-only, lr 3e-3, 1,125 updates", "labelled", _flags("sft", 3e-3, 1125), seeds=(0, 1, 2)),
    "sft-lr3e-4-1125": Row("SFT-only, lr 3e-4, 1,125 updates", "labelled", _flags("sft", 3e-4, 1125)),
    # does the teacher add anything once SFT-only has had 1,125 updates? 375 more from that student
    "plateau-kd-tanswers3k-lr1e-3-375": Row("From SFT-only at 1,125 updates (lr 3e-3, same seed): KD on the teacher's answers to 3,000 prompts, lr 1e-3, 375 more",
                                            "teacher_answers_3k", _flags("kd", 1e-3, 375), "plateau-sft-lr1e-3-375", start="sft-lr3e-3-1125", seeds=(0, 1, 2)),
    "plateau-sft-lr1e-3-375": Row("From SFT-only at 1,125 updates (lr 3e-3, same seed): SFT-only, lr 1e-3, 375 more", "labelled",
                                  _flags("sft", 1e-3, 375), start="sft-lr3e-3-1125", seeds=(0, 1, 2)),
    # the shipped SOPD row with the rollouts one step ahead (--async-rollouts 1): its s/step and whether it costs accuracy
    "sopd-refkl-mixed1-f0.25-lr3e-3-375-async": Row(
        "SOPD as it ships (the labels once + the teacher's answers), the rollouts one step ahead (`--async-rollouts 1`)",
        "mixed1", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record", "--async-rollouts", "1"), "sft-lr3e-3-375"),
    "kd-tconfident-lr3e-3-375": Row("KD on the teacher's confident half of its answers (no labels), lr 3e-3, 375 updates",
                                    "teacher_confident", _flags("kd", 3e-3, 375), "sft-lr3e-3-375"),
    "kd-tanswers-t1-lr3e-3-375": Row("KD at lambda 1 on the teacher's answers (no labels), lr 3e-3, 375 updates",
                                     "teacher_answers", _flags("kd", 3e-3, 375, "--temperature", "1"), "sft-lr3e-3-375"),
    "sopd-refkl-mixed1-f0.25-lr3e-3-375": Row(
        "SOPD (forward KL on references, JSD + mask on samples), a quarter on-policy, the labels once + the teacher's answers",
        "mixed1", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "record"), "sft-lr3e-3-375", seeds=(0, 1, 2, 3, 4)),
    # the on-policy share drawn per micro-batch (TRL's GKD draws lmbda per step): a quarter of the
    # steps sample their whole batch at once, the others none; the same share, fewer generate calls
    "sopd-batchdraw-mixed1-f0.25-lr3e-3-375": Row(
        "SOPD, a quarter of the steps on-policy (`--on-policy-draw batch`), the labels once + the teacher's answers",
        "mixed1", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "batch"), "sft-lr3e-3-375",
        seeds=(0, 1, 2)),
    # compare_methods' Table 2 put SOPD without its anchors ahead of SOPD (2.4 SE): the same row here,
    # for the fresh split's verdict
    "sopd-noanchor-batchdraw-mixed1-f0.25-lr3e-3-375": Row(
        "SOPD without its anchors (w 0, no SFT term), a quarter of the steps on-policy, the labels once + the teacher's answers",
        "mixed1", _flags("sopd", 3e-3, 375, "--on-policy-fraction", "0.25", "--on-policy-draw", "batch",
                         "--unselected-weight", "0", "--sft-weight", "0"), "sft-lr3e-3-375", seeds=(0, 1, 2)),
    "sopd-batchdraw-mixed1-3k-f0.25-lr3e-3-1125": Row(
        "SOPD, a quarter of the steps on-policy (`--on-policy-draw batch`), the labels once + the teacher's answers to 3,000 prompts, 1,125 updates",
        "mixed1_3k", _flags("sopd", 3e-3, 1125, "--on-policy-fraction", "0.25", "--on-policy-draw", "batch"), "sft-lr3e-3-1125",
        seeds=(0, 1, 2)),
    # the demo's recipe (no anchors, docs/DECISIONS.md) at the 1,125-update budget
    "sopd-noanchor-batchdraw-mixed1-3k-f0.25-lr3e-3-1125": Row(
        "SOPD without its anchors (w 0, no SFT term), a quarter of the steps on-policy, the labels once + the teacher's answers to 3,000 prompts, 1,125 updates",
        "mixed1_3k", _flags("sopd", 3e-3, 1125, "--on-policy-fraction", "0.25", "--on-policy-draw", "batch",
                            "--unselected-weight", "0", "--sft-weight", "0"), "sft-lr3e-3-1125", seeds=(0, 1, 2)),
}


def mixed_data(b: Bench, every: Path, copies: int = 5) -> Path:
    """The demo's labelled copies (its distillation data without the unlabelled prompts; `copies`
    1: the labels once) beside the teacher's greedy answers to those prompts, each marked with the
    `teacher` field that `sopd teacher label` writes (the divergence trains on them, the SFT term
    does not)."""
    folder = b.work / "data" / ("mixed" if copies == 5 else f"mixed-x{copies}")
    if not (folder / "teacher.jsonl").exists():
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for line in (every / "answers.jsonl").read_text().splitlines():
            r = rebase_images(json.loads(line), every, folder)
            r["teacher"] = {"model": "demo teacher (greedy)", "via": "benchmarks/diagnose_transfer.py teacher_labels"}
            rows.append(json.dumps(r))
        labelled = (b.files["distil"] / "student.jsonl").read_text().splitlines()
        (folder / "labelled.jsonl").write_text("\n".join(labelled[: len(labelled) * copies // 5]) + "\n")
        (folder / "teacher.jsonl").write_text("\n".join(rows) + "\n")
    return folder


EXTRA_SEED, EXTRA_PROMPTS = 777, 2000  # a seed no other data of the project uses


def more_teacher_answers(b: Bench, url: str, files: dict[str, Path]) -> Path:
    """The teacher's answers to 2,000 more prompts (`sopd data synth` from another seed, then
    `sopd teacher label`), beside its answers to the demo's 1,000: 3,000 prompts, no labels. Is
    transfer bound by the number of prompts the teacher answers? Both commands are cached stages."""

    synth = b.work / "data" / f"extra-seed{EXTRA_SEED}"
    stages.run(synth, ["data", "synth", "--out", str(synth), "--n", "10", "--unlabelled", str(EXTRA_PROMPTS),
                       "--seed", str(EXTRA_SEED), "--balance", "uniform", "--size", "112"], quiet=True)
    label = ["teacher", "label", "--data", str(synth / "unlabelled.jsonl"), "--out", str(synth / "labelled" / "teacher.jsonl"),
             "--max-new-tokens", str(b.cfg.max_new_tokens), "--workers", "16"]
    stages.run(synth / "labelled", [*label[:2], "--teacher", url, *label[2:]], key=label, quiet=True,
               inputs={"SERVED-TEACHER": b.models["teacher"]})
    folder = b.work / "data" / "teacher_answers_3k"
    if not (folder / "extra.jsonl").exists():
        folder.mkdir(parents=True, exist_ok=True)
        for name, src in (("demo.jsonl", files["teacher_answers"]), ("extra.jsonl", synth / "labelled" / "teacher.jsonl")):
            rows = [json.dumps(rebase_images(json.loads(line), src.parent, folder)) for line in src.read_text().splitlines()]
            (folder / name).write_text("\n".join(rows) + "\n")
    return folder


def more_mixed(b: Bench, url: str, files: dict[str, Path]) -> Path:
    """`mixed1` (the labels once + the teacher's answers to the demo's prompts) with the teacher's
    answers to the 2,000 more prompts of `more_teacher_answers` beside them."""
    folder = b.work / "data" / "mixed1-3k"
    if not (folder / "extra.jsonl").exists():
        extra = more_teacher_answers(b, url, files) / "extra.jsonl"
        folder.mkdir(parents=True, exist_ok=True)
        for f in ("labelled.jsonl", "teacher.jsonl"):  # a sibling folder: their ../synth paths hold
            (folder / f).write_text((files["mixed1"] / f).read_text())
        (folder / "extra.jsonl").write_text(extra.read_text())  # a sibling of its folder too
    return folder


def data_files(b: Bench) -> dict[str, Path]:
    every, confident = teacher_labels(b)
    return {"labelled": b.files["student"], "distil": b.files["distil"], "unlabelled": b.files["unlabelled"],
            "teacher_answers": every / "answers.jsonl", "teacher_answers+labelled": every,
            "teacher_confident": confident / "answers.jsonl", "teacher_confident+labelled": confident,
            "mixed": mixed_data(b, every), "mixed1": mixed_data(b, every, copies=1)}


def run_rows(b: Bench, slugs: list[str], seeds: list[int] | None) -> None:
    """Each row for `seeds` (default: the row's own), skipping what results.json holds."""
    out = b.results.setdefault("remedies", {})
    files = data_files(b)
    todo = [(s, seed) for s in slugs for seed in (seeds or ROWS[s].seeds) if f"{s}|{seed}" not in out]
    if not todo:
        return
    teacher = None
    if any(ROWS[s].needs_teacher for s, _ in todo):
        from teacher_server.serve import teacher_process

        teacher = teacher_process(b.models["teacher"], log=b.root / "serve-teacher-remedies.log", timeout=300)
    url = teacher.__enter__() if teacher else None
    try:
        if any(ROWS[s].data == "teacher_answers_3k" for s, _ in todo):
            files["teacher_answers_3k"] = more_teacher_answers(b, url, files)
        if any(ROWS[s].data == "mixed1_3k" for s, _ in todo):
            files["mixed1_3k"] = more_mixed(b, url, files)
        for slug, seed in todo:
            row = ROWS[slug]
            run = f"remedy-{slug}-seed{seed}"
            t0 = time.monotonic()
            start = b.models["warm"] if row.start is None else stages.model_of(b.root / "runs" / f"remedy-{row.start}-seed{seed}")
            model = b.train(run, start, files[row.data], list(row.flags), seed=seed,
                            teacher=url if row.needs_teacher else None,
                            teacher_model=b.models["teacher"] if row.needs_teacher else None)
            out[f"{slug}|{seed}"] = {**b.eval(run, model), "seconds": round(time.monotonic() - t0)}
            b.save()
            print(f"{slug} seed {seed}: Acc {out[f'{slug}|{seed}']['accuracy']:.3f}", flush=True)
    finally:
        if teacher:
            teacher.__exit__(None, None, None)


def fresh_split(b: Bench, test: Path, slugs: list[str], seeds: list[int] | None, *,
                name: str | None = None) -> tuple[dict, dict]:
    """The same students scored on another split: a test split from a `sopd data synth` of a seed
    the project never used, or (`name` "validation") the demo's validation split, where learning
    rates are chosen. (results like `remedies`, the teacher's and warm start's)."""

    name = name or test.parent.name
    evaluator = stages.Evaluator(test, limit=b.evaluator.limit, max_new_tokens=b.cfg.max_new_tokens)
    keep = ("accuracy", "macro_f1", "per_cos", "rea_cos", "unparseable", "n")
    root = b.root / "eval-fresh" / name
    out = b.results.setdefault("remedies_fresh", {}).setdefault(name, {})
    reference = {}
    for who in ("teacher", "warm"):
        r = evaluator(root / who, b.models[who])
        reference[who] = {k: r[k] for k in keep}
    # the rows of --rows and those already scored here (scoring every row is hours)
    scored = {key.rsplit("|", 1)[0] for key in out}
    for slug in [s for s in ROWS if s in scored or s in slugs]:
        for seed in seeds or ROWS[slug].seeds:
            run = b.root / "runs" / f"remedy-{slug}-seed{seed}"
            if f"{slug}|{seed}" not in out and (run / "stage.json").exists():
                r = evaluator(root / run.name, stages.model_of(run))
                out[f"{slug}|{seed}"] = {k: r[k] for k in keep}
                b.save()
    return out, reference


def table(res: dict, reference: dict) -> str:
    lines = ["| row | data | flags | seeds | Acc | vs the warm start (SE) | vs its SFT-only (SE of diff) | macro-F1 | Per-cos |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for name in ("teacher", "warm"):
        r = reference[name]
        lines.append(f"| ({'the teacher' if name == 'teacher' else 'the warm start'}) | | | | {r['accuracy']:.3f} | | | "
                     f"{r['macro_f1']:.3f} | {r['per_cos']:.3f} |")
    warm = reference["warm"]["accuracy"]

    def accs(slug):
        return [v["accuracy"] for k, v in res.items() if k.rsplit("|", 1)[0] == slug]

    for slug, row in ROWS.items():
        rs = [v for k, v in res.items() if k.rsplit("|", 1)[0] == slug]
        if not rs:
            continue
        a, diff = accs(slug), ""
        base = accs(row.baseline) if row.baseline else []
        if len(a) > 1 and len(base) > 1:
            se = np.sqrt(np.var(a, ddof=1) / len(a) + np.var(base, ddof=1) / len(base))
            d = np.mean(a) - np.mean(base)
            diff = f"{d:+.3f} ({d / se:+.1f} SE)" if se > 0 else f"{d:+.3f}"
        elif base:
            diff = f"{np.mean(a) - np.mean(base):+.3f} (1 seed)"
        lift = f"{np.mean(a) - warm:+.3f}"
        if len(a) > 1 and np.std(a, ddof=1) > 0:  # the warm start is one fixed model: only the seeds vary
            lift += f" ({(np.mean(a) - warm) / (np.std(a, ddof=1) / np.sqrt(len(a))):+.1f} SE)"
        lines.append(f"| {row.name} | {row.data} | `{' '.join(row.flags)}` | {len(rs)} | {fmt(a)} | {lift} | {diff} | "
                     f"{fmt([r['macro_f1'] for r in rs])} | {fmt([r['per_cos'] for r in rs])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "demo", help="the demo's run folder (reused)")
    ap.add_argument("--rows", default="", help="regex on the row slugs to run (default: none, only the table)")
    ap.add_argument("--seeds", default=None, help="comma-separated (default: each row's own)")
    ap.add_argument("--eval-records", type=int, default=300, help="test scenes scored (default 300)")
    ap.add_argument("--fresh-test", type=Path, default=None,
                    help="also score the rows' students on this test file (a split from an unused seed)")
    ap.add_argument("--validation", action="store_true",
                    help="also score the rows' students on the demo's validation split (where learning rates are chosen)")
    ap.add_argument("--write", type=Path, default=None, help="markdown file to write the table into (between markers)")
    ap.add_argument("--quick", action="store_true",
                    help="on `sopd demo --quick`'s data and models, each row cut to --max-steps (a smoke run, not a result)")
    ap.add_argument("--max-steps", type=int, default=None, help="with --quick: the updates of every row (default the row's own)")
    args = ap.parse_args(argv)
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    from sopd.demo import DemoConfig

    if args.max_steps is not None and not args.quick:
        ap.error("--max-steps is for --quick smoke runs: a row's budget is part of what it measures")
    b = Bench(args.work, args.eval_records, DemoConfig().steps, DemoConfig().lr, quick=args.quick)  # every row names its own
    if args.max_steps is not None:
        for slug, row in ROWS.items():
            flags = list(row.flags)
            flags[flags.index("--max-steps") + 1] = str(args.max_steps)
            ROWS[slug] = dataclasses.replace(row, flags=tuple(flags))
    reference = {n: b.eval(n, b.models[n]) for n in ("teacher", "warm")}
    slugs = [s for s in ROWS if args.rows and re.search(args.rows, s)]
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else None
    run_rows(b, slugs, seeds)
    text = (f"Produced by `benchmarks/transfer_remedies.py` on {platform.machine()} ({os.cpu_count()} cores, CPU "
            f"only), {time.strftime('%Y-%m-%d')}, from the demo's teacher and warm start; "
            f"{reference['teacher']['n']} test scenes, greedy answers; mean ± sample sd over seeds.\n\n"
            + table(b.results.get("remedies", {}), reference))
    splits = []  # (file, name, how the table names it)
    if args.fresh_test:
        name = args.fresh_test.parent.name
        splits.append((args.fresh_test.resolve(), name, f"a fresh test split (`{name}`, {{n}} scenes)"))
    if args.validation:
        splits.append((b.files["validation"], "validation", "the demo's validation split ({n} scenes, the end of the "
                       "training pool; where a row's learning rate is chosen)"))
    for path, name, title in splits:
        res, ref = fresh_split(b, path, slugs, seeds, name=name)
        text += f"\n\nThe same students on {title.format(n=ref['teacher']['n'])}:\n\n" + table(res, ref)
    print(text)
    if args.write:
        write_section(args.write, text, BEGIN, END)
        print(f"-> {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Why distillation does or does not move the demo's student towards its teacher: the measurements.

Five sections, each cached under WORK/diagnose/ (a rerun redoes nothing that finished), each a
table in docs/RESULTS.md (`--write`):

- identity: the served model against the same model run locally (max |log-prob difference| per
  token, tempered at lambda 2), then each model distilled into a served copy of itself, off-policy
  (kd) and on-policy (jsd, no SFT term): the loss must be ~0 and accuracy must not move;
- parts: where the knowledge sits, per answer part (benchmarks/transfer_parts.py): agreement,
  entropies, what each selection rule keeps, each part's share of the loss and of the gradient,
  and which action each model picks after the student's own text;
- labels: the student architecture's SFT plateau against its number of labels (data- or
  capacity-bound?);
- seqkd: the upper reference of transfer: SFT of the warm start on the teacher's own greedy
  answers to the unlabelled prompts (with and without a teacher-confidence filter), next to SFT on
  the labels alone, with the same updates;
- privileged: OPSD's teacher prompt (the test prompt with its reference answer appended, as
  `--teacher self` builds it) read by the teacher and the warm start, against the plain prompt:
  whether a "privileged" copy of the student knows more than the student.

    .venv/bin/python benchmarks/diagnose_transfer.py --work runs/demo --write docs/RESULTS.md

WORK is the demo's run folder: its data, teacher and warm start are reused (built when missing).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from sopd import stages  # noqa: E402
from sopd.demo import QUICK, STUDY, DemoConfig, prepare_models, train_stage  # noqa: E402
from compare_methods import write_section  # noqa: E402

BEGIN, END = "<!-- diagnose_transfer:begin -->", "<!-- diagnose_transfer:end -->"
SECTIONS = ("identity", "parts", "labels", "seqkd", "privileged")
# The continuations' budget: the demo's before the remedies (benchmarks/transfer_remedies.py), kept
# so that the diagnosis's tables stay what they measured.
DIAGNOSIS_STEPS, DIAGNOSIS_LR = 100, 3e-4


def fmt(values, digits: int = 3) -> str:
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values, ddof=1):.{digits}f}"


def _merge(into: dict, other: dict) -> None:
    """Add to `into`, in place, what `other` holds and it lacks, into nested dicts. In place,
    because callers keep references to sub-dicts of the results (a table being filled)."""
    for k, v in other.items():
        if k not in into:
            into[k] = v
        elif isinstance(v, dict) and isinstance(into[k], dict):
            _merge(into[k], v)


class Bench:
    """The demo's files and models, an evaluator on the test split, a results file."""

    def __init__(self, work: Path, eval_records: int, steps: int, lr: float, *, quick: bool = False):
        self.work = work.resolve()
        # STUDY: the 1,000 prompts its tables were measured on; QUICK: `sopd demo --quick`'s sizes, a smoke run
        demo = QUICK if quick else STUDY
        self.cfg = dataclasses.replace(demo, steps=steps, lr=lr)
        self.files, self.models = prepare_models(demo, self.work, quiet=True)
        self.root = self.work / "diagnose"
        self.root.mkdir(exist_ok=True)
        self.evaluator = stages.Evaluator(self.files["test"], limit=eval_records, max_new_tokens=self.cfg.max_new_tokens)
        self.path = self.root / "results.json"
        self.results = json.loads(self.path.read_text()) if self.path.exists() else {}

    def eval(self, name: str, model: Path) -> dict:
        r = self.evaluator(self.root / "eval" / name, model)
        return {k: r[k] for k in ("accuracy", "macro_f1", "per_cos", "rea_cos", "unparseable", "n")}

    def save(self) -> None:
        """Merge into the file under a lock: benchmark processes run side by side on one work
        folder, and a whole-file rewrite would drop the entries another one wrote meanwhile."""
        import fcntl

        with open(self.path.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            on_disk = json.loads(self.path.read_text()) if self.path.exists() else {}
            _merge(self.results, on_disk)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.results, indent=1) + "\n")
            tmp.replace(self.path)

    def train(self, name: str, start: Path, data: Path, flags: list[str], *, seed: int = 0, teacher: str | None = None,
              teacher_model: Path | None = None) -> Path:
        """`teacher_model`: the model served at `teacher`, so that the stage's cache knows its weights."""
        cfg = dataclasses.replace(self.cfg, seed=seed)
        return train_stage(cfg, self.root / "runs" / name, start, data, flags, name, teacher=teacher,
                           teacher_model=teacher_model, quiet=True)


# ---- identity ---------------------------------------------------------------------------------

def served_vs_local(url: str, model_dir: Path, records, temperature: float = 2.0) -> float:
    """max |served - local| tempered log-prob of the reference tokens over `records`."""
    import torch

    from models.distributions import tempered_logprobs
    from models.loading import load_model, load_processor
    from sopd.query import query
    from student_worker.rollout import tokenizer_of
    from transfer_parts import score

    model, proc = load_model(model_dir), load_processor(model_dir)
    tok = tokenizer_of(proc)
    answers = [tok(r.reference, add_special_tokens=False)["input_ids"] for r in records]
    local = score(model, proc, records, answers)
    worst = 0.0
    for r, ids, z in zip(records, answers, local):
        question = next(p["text"] for p in r.prompt[-1]["content"] if p.get("type") == "text")
        served = query(url, question, r.reference, image=r.images[0], top_k=1, temperature=temperature)["tokens"]
        lp = tempered_logprobs(z, temperature).gather(-1, torch.tensor(ids)[:, None])[:, 0]
        if len(served) != len(ids):
            raise RuntimeError(f"{r.source}: served {len(served)} tokens, local {len(ids)}")
        worst = max(worst, float(np.max(np.abs(np.array([t["logprob"] for t in served]) - lp.numpy()))))
    return worst


def identity(b: Bench, steps: int = 20) -> None:
    from student_worker.data import load_records
    from teacher_server.serve import teacher_process

    records = load_records(b.files["test"], limit=16)
    out = b.results.setdefault("identity", {})
    for who in ("warm", "teacher"):
        if all(f"{who}|{m}" in out for m in ("kd", "jsd")):
            continue
        model = b.models[who]
        labelled = b.files["student"] if who == "warm" else b.files["teacher"]
        before = b.eval(who, model)
        with teacher_process(model, log=b.root / f"serve-{who}.log", timeout=300) as url:
            out[f"{who}|served_vs_local"] = served_vs_local(url, model, records)
            for method in ("kd", "jsd"):
                flags = ["--method", method, "--lr", str(b.cfg.lr), "--max-steps", str(steps), "--sft-weight", "0"]
                data = labelled if method == "kd" else b.files["distil"]  # kd needs references
                trained = b.train(f"identity-{who}-{method}", model, data, flags, teacher=url, teacher_model=model)
                rows = stages.train_rows(b.root / "runs" / f"identity-{who}-{method}")
                out[f"{who}|{method}"] = {"before": before, "after": b.eval(f"identity-{who}-{method}", trained),
                                          "loss_first": rows[0]["loss"], "loss_max": max(r["loss"] for r in rows),
                                          "steps": len(rows)}
        b.save()


def identity_table(res: dict) -> str:
    lines = ["| model | served vs local, max abs log-prob diff (lambda 2) | distilled into itself | loss at step 10 (the first logged) | loss, max over logged steps | Acc before | Acc after |",
             "|---|---:|---|---:|---:|---:|---:|"]
    for who, name in (("warm", "student warm start (Qwen2.5-VL xs)"), ("teacher", "teacher (Qwen3-VL xs)")):
        for method, how in (("kd", "off-policy KD (reference answers)"), ("jsd", "on-policy JSD, all tokens")):
            r = res.get(f"{who}|{method}")
            if r is None:
                continue
            lines.append(f"| {name} | {res.get(f'{who}|served_vs_local', float('nan')):.1e} | {how} | {r['loss_first']:.1e} | "
                         f"{r['loss_max']:.1e} | {r['before']['accuracy']:.3f} | {r['after']['accuracy']:.3f} |")
    return "\n".join(lines)


# ---- parts ------------------------------------------------------------------------------------

def parts(b: Bench, n_records: int) -> None:
    from student_worker.data import load_records
    from transfer_parts import run

    records = load_records(b.files["test"], limit=n_records)
    b.results["parts"] = run(b.models["teacher"], b.models["warm"], records, max_new_tokens=b.cfg.max_new_tokens)
    b.results["parts"]["n_records"] = n_records
    b.save()


def parts_tables(res: dict) -> str:
    out = [f"tau (the automatic rule on the student's samples): {res['tau']:.3f} nats; {res['n_records']} test scenes.", ""]
    cols = [("positions", "positions", "{:d}"), ("teacher_top1_is_token", "teacher top-1 = token", "{:.2f}"),
            ("student_top1_is_token", "student top-1 = token", "{:.2f}"), ("top1_agree", "top-1s agree", "{:.2f}"),
            ("teacher_H_lam1", "H teacher l=1", "{:.3f}"), ("teacher_H_lam2", "H teacher l=2", "{:.3f}"),
            ("student_H_lam1", "H student l=1", "{:.3f}"), ("kept_entropy_rule", "kept: H > tau", "{:.2f}"),
            ("kept_disagree_rule", "kept: top-1s differ", "{:.2f}"), ("kept_entropy_or_disagree", "kept: either", "{:.2f}"),
            ("share_of_jsd", "share of JSD", "{:.2f}")]
    for kind, rows in res["parts"].items():
        grads = res["gradient_share"].get(kind, {})
        out += [f"**{kind}**", "", "| part | " + " | ".join(h for _, h, _ in cols) + (" | share of grad norm^2 |" if grads else " |"),
                "|---|" + "---:|" * (len(cols) + bool(grads))]
        for r in rows:
            cells = [f.format(r[k]) for k, _, f in cols]
            g = f" | {grads.get(r['part'], 0.0):.2f} |" if grads else " |"
            out.append(f"| {r['part']} | " + " | ".join(cells) + g)
        out.append("")
    out += ["**Which action each model picks after a given text** (the six actions scored as continuations of the text up to 'Action:')", "",
            "| text up to 'Action:' | model picking the action | Acc | n |", "|---|---|---:|---:|"]
    for r in res["actions"]:
        text = r["text up to 'Action:'"]
        out.append(f"| {text} | {r['model picking the action']} | {r['accuracy']:.3f} | {r['n']} |")
    return "\n".join(out)


# ---- labels -----------------------------------------------------------------------------------

def labels(b: Bench, counts: list[int], steps: int) -> None:
    from models.tiny import cached_tiny

    init = cached_tiny("student", DemoConfig().student_size)
    pool = b.files["teacher"].read_text().splitlines()
    out = b.results.setdefault("labels", {})
    for n in counts:
        path = b.files["teacher"].parent / f"labels_{n}.jsonl"
        path.write_text("\n".join(pool[:n]) + "\n")
        flags = ["--method", "sft", "--lr", str(DemoConfig().warm_lr), "--max-steps", str(steps)]
        model = b.train(f"labels-{n}", init, path, flags)
        out[str(n)] = {**b.eval(f"labels-{n}", model), "steps": steps}
        b.save()


def labels_table(res: dict, reference: dict) -> str:
    lines = ["| student (Qwen2.5-VL xs) trained by SFT from scratch on | steps | Acc | macro-F1 | Per-cos | unparseable |",
             "|---|---:|---:|---:|---:|---:|"]
    for n, r in sorted(res.items(), key=lambda kv: int(kv[0])):
        lines.append(f"| the first {n} labelled scenes | {r['steps']} | {r['accuracy']:.3f} | {r['macro_f1']:.3f} | {r['per_cos']:.3f} | {r['unparseable']}/{r['n']} |")
    t = reference["teacher"]
    lines.append(f"| (the teacher, Qwen3-VL xs, on 1,900) | {DemoConfig().teacher_steps} | {t['accuracy']:.3f} | {t['macro_f1']:.3f} | {t['per_cos']:.3f} | {t['unparseable']}/{t['n']} |")
    return "\n".join(lines)


# ---- seqkd ------------------------------------------------------------------------------------

def teacher_labels(b: Bench) -> tuple[Path, Path]:
    """The teacher's greedy answers to the unlabelled prompts as chat JSONL (all, and the
    confident half: parseable, mean token log-prob above the median)."""
    import torch

    from models.loading import load_model, load_processor
    from student_worker.data import load_records
    from student_worker.rollout import tokenizer_of
    from task.answer import parse_answer
    from transfer_parts import answers_of, score

    folder = b.work / "data" / "seqkd"
    every, confident = folder / "teacher_all" / "answers.jsonl", folder / "teacher_confident" / "answers.jsonl"
    if every.exists() and confident.exists():
        return every.parent, confident.parent
    src = b.files["unlabelled"]
    records = load_records(src)
    model, proc = load_model(b.models["teacher"]), load_processor(b.models["teacher"])
    tok = tokenizer_of(proc)
    answers = answers_of(model, proc, records, sample=False, max_new_tokens=b.cfg.max_new_tokens, batch_size=16)
    logits = score(model, proc, records, answers, batch_size=16)
    mean_lp = [float(torch.log_softmax(z, -1).gather(-1, torch.tensor(a)[:, None]).mean()) for z, a in zip(logits, answers)]
    texts = tok.batch_decode(answers, skip_special_tokens=True)
    lines = src.read_text().splitlines()
    ok = [parse_answer(t).ok for t in texts]
    median = float(np.median([m for m, o in zip(mean_lp, ok) if o]))
    labelled = b.files["student"].read_text().splitlines()
    for path, keep in ((every, [True] * len(lines)), (confident, [o and m >= median for o, m in zip(ok, mean_lp)])):
        path.parent.mkdir(parents=True, exist_ok=True)
        rows = []
        for line, text, k in zip(lines, texts, keep):
            if not k:
                continue
            rec = json.loads(line)
            rec["messages"] = [m for m in rec["messages"] if m["role"] != "assistant"] + [{"role": "assistant", "content": text}]
            rec["images"] = [str(Path("..") / ".." / "synth" / p) for p in rec["images"]]
            rows.append(json.dumps(rec))
        path.write_text("\n".join(rows) + "\n")
        # the student's own labels beside the teacher's, as the SFT-only row has them
        (path.parent / "labelled.jsonl").write_text("\n".join(
            json.dumps({**(r := json.loads(x)), "images": [str(Path("..") / ".." / "synth" / p) for p in r["images"]]})
            for x in labelled) + "\n")
    b.results.setdefault("seqkd", {})["teacher_labels"] = {"all": len(lines), "parseable": int(sum(ok)),
                                                          "confident": int(sum(1 for o, m in zip(ok, mean_lp) if o and m >= median))}
    b.save()
    return every.parent, confident.parent


def seqkd(b: Bench, seeds: list[int]) -> None:
    every, confident = teacher_labels(b)
    out = b.results.setdefault("seqkd", {})
    rows = {"SFT on the 200 labels (SFT-only)": ("sft", b.files["student"]),
            "SFT on the 200 labels + the teacher's answers to the 1,000 prompts (sequence-level KD)": ("seqkd", every),
            "... only the teacher's confident half": ("seqkd-confident", confident)}
    for name, (slug, data) in rows.items():
        for seed in seeds:
            key = f"{name}|{seed}"
            if key in out:
                continue
            run = f"{slug}-seed{seed}"
            model = b.train(run, b.models["warm"], data, ["--method", "sft", "--lr", str(b.cfg.lr), "--max-steps", str(b.cfg.steps)], seed=seed)
            out[key] = b.eval(run, model)
            b.save()


def seqkd_table(res: dict, reference: dict, steps: int) -> str:
    lines = [f"| continuation of the warm start ({steps} SFT updates, lr as the demo's) | seeds | Acc | macro-F1 | Per-cos | Rea-cos |",
             "|---|---:|---:|---:|---:|---:|"]
    for name in ("teacher", "warm"):
        r = reference[name]
        lines.append(f"| ({'the teacher' if name == 'teacher' else 'the warm start'}) | | {r['accuracy']:.3f} | {r['macro_f1']:.3f} | {r['per_cos']:.3f} | {r['rea_cos']:.3f} |")
    names = list(dict.fromkeys(k.rsplit("|", 1)[0] for k in res if "|" in k))
    for name in names:
        rs = [v for k, v in res.items() if k.rsplit("|", 1)[0] == name]
        lines.append(f"| {name} | {len(rs)} | " + " | ".join(fmt([r[m] for r in rs]) for m in ("accuracy", "macro_f1", "per_cos", "rea_cos")) + " |")
    if "teacher_labels" in res:
        t = res["teacher_labels"]
        lines += ["", f"The teacher's greedy answers: {t['parseable']}/{t['all']} parseable; the confident half keeps {t['confident']}."]
    return "\n".join(lines)


# ---- privileged -------------------------------------------------------------------------------

def privileged(b: Bench, n: int) -> None:
    """The teacher and the warm start greedy on the first `n` test prompts, plain and with the
    reference appended as OPSD's self-teacher sees it (`student_worker.teacher.PRIVILEGED_CONTEXT`)."""
    from student_worker.data import load_records, read_objects, rebase_images
    from student_worker.teacher import PRIVILEGED_CONTEXT

    folder = b.root / "data" / "privileged"
    test = folder / "test.jsonl"
    if not test.exists():
        folder.mkdir(parents=True, exist_ok=True)
        lines = []
        for (obj, base, _), record in zip(read_objects(b.files["test"]), load_records(b.files["test"]), strict=True):
            messages = obj["messages"][:-1]  # the reference turn stays last, as the evaluator expects
            last = max(i for i, m in enumerate(messages) if m["role"] == "user")
            hint = {"type": "text", "text": PRIVILEGED_CONTEXT.format(reference=record.reference)}
            messages = [{**m, "content": [*m["content"], hint]} if i == last else m for i, m in enumerate(messages)]
            lines.append(json.dumps(rebase_images({**obj, "messages": [*messages, obj["messages"][-1]]}, base, folder)))
        test.write_text("\n".join(lines) + "\n")
    out = b.results.setdefault("privileged", {}).setdefault(str(n), {})
    keep = ("accuracy", "unparseable", "n")
    for prompt, file in (("plain", b.files["test"]), ("privileged", test)):
        evaluator = stages.Evaluator(file, limit=n, max_new_tokens=b.cfg.max_new_tokens)
        for name in ("teacher", "warm"):
            if f"{name}|{prompt}" not in out:
                r = evaluator(b.root / f"eval-{prompt}-{n}" / name, b.models[name])
                out[f"{name}|{prompt}"] = {k: r[k] for k in keep}
                b.save()


def privileged_table(res: dict) -> str:
    lines = ["| model | test scenes | plain prompt: Acc | unparseable | the reference appended (OPSD's teacher prompt): Acc | unparseable |",
             "|---|---:|---:|---:|---:|---:|"]
    for n, r in sorted(res.items(), key=lambda kv: int(kv[0])):
        for name, label in (("teacher", "the teacher (Qwen3-VL xs)"), ("warm", "the warm start (Qwen2.5-VL xs), OPSD's self-teacher at step 0")):
            if f"{name}|plain" in r and f"{name}|privileged" in r:
                p, q = r[f"{name}|plain"], r[f"{name}|privileged"]
                lines.append(f"| {label} | {n} | {p['accuracy']:.3f} | {p['unparseable']}/{p['n']} | {q['accuracy']:.3f} | {q['unparseable']}/{q['n']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "demo", help="the demo's run folder (reused)")
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated, of {', '.join(SECTIONS)}")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--eval-records", type=int, default=300, help="test scenes scored (default 300)")
    ap.add_argument("--steps", type=int, default=DIAGNOSIS_STEPS, help="updates of each continuation")
    ap.add_argument("--parts-records", type=int, default=96, help="test scenes of the per-part analysis")
    ap.add_argument("--labels", default="200,500,1000,1900", help="label counts of the plateau section")
    ap.add_argument("--label-steps", type=int, default=800, help="SFT steps of each label count")
    ap.add_argument("--privileged-records", type=int, default=100,
                    help="test scenes of the privileged-prompt section (default 100, Table 1's)")
    ap.add_argument("--write", type=Path, default=None, help="markdown file to write the tables into (between markers)")
    ap.add_argument("--quick", action="store_true", help="on `sopd demo --quick`'s data and models (a smoke run, not a result)")
    args = ap.parse_args(argv)
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    t0 = time.monotonic()
    b = Bench(args.work, args.eval_records, args.steps, DIAGNOSIS_LR, quick=args.quick)
    reference = {n: b.eval(n, b.models[n]) for n in ("teacher", "warm")}
    todo = args.sections.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    if "identity" in todo:
        identity(b)
    if "parts" in todo and b.results.get("parts", {}).get("n_records") != args.parts_records:
        parts(b, args.parts_records)
    if "labels" in todo:
        labels(b, [int(n) for n in args.labels.split(",")], args.label_steps)
    if "seqkd" in todo:
        seqkd(b, seeds)
    if "privileged" in todo:
        privileged(b, args.privileged_records)
    text = [f"Produced by `benchmarks/diagnose_transfer.py` (last call: `{shlex.join(sys.argv[1:])}`) on "
            f"{platform.machine()} ({os.cpu_count()} cores, CPU only), {time.strftime('%Y-%m-%d')}, from the demo's "
            f"teacher and warm start; {reference['teacher']['n']} test scenes, greedy answers; mean ± sample sd over seeds.", ""]
    if "identity" in b.results:
        text += ["#### Identity checks", "", identity_table(b.results["identity"]), ""]
    if "parts" in b.results:
        text += ["#### Where the knowledge sits", "", parts_tables(b.results["parts"]), ""]
    if "labels" in b.results:
        text += ["#### Data- or capacity-bound", "", labels_table(b.results["labels"], reference), ""]
    if "seqkd" in b.results:
        text += ["#### The upper reference: sequence-level KD", "", seqkd_table(b.results["seqkd"], reference, args.steps), ""]
    if "privileged" in b.results:
        text += ["#### OPSD's teacher prompt, read by these models", "", privileged_table(b.results["privileged"]), ""]
    print("\n".join(text))
    if args.write:
        write_section(args.write, "\n".join(text), BEGIN, END)
        print(f"-> {args.write}")
    print(f"SUMMARY sections {','.join(todo)} in {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

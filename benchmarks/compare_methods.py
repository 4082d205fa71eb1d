"""The paper's comparison (its Tables 1-3) on the demo's task, from the same teacher and warm start.

Every method the trainer has continues the demo's warm-started student with the demo's budget
(`DemoConfig`: 375 updates, batch 8, lr 3e-3; SFT at its own searched lr, `sft_lr`), over several
seeds (the seed of the continuation: data order and rollouts), against the demo's SFT'd teacher
served by one `sopd teacher serve` process. Each run is scored on the held-out test split (the
demo's 300 scenes) with greedy answers as soon as it has trained. Rows:

- methods: SFT, off-policy KD (forward KL on the reference answers), OPD (reverse KL), on-policy
  forward KL, generalised JSD (beta 0.1 / 0.5 / 0.9), SKD (speculative KD), OPSD (on-policy
  self-distillation: the student, shown the reference answer, is its own teacher), SOPD;
- ablations: temperature JSD without the mask, the mask without JSD (entropy mask + reverse KL),
  SOPD without its anchors, SOPD with the quantile selection;
- sweeps: tau 0.5 / 1.0 / 1.5 / 2.0 nats, lambda 1 / 2 / 4.

A row's data and teacher follow from its method (`student_worker.loss.METHODS`), unless the row
says otherwise. SFT trains on the student's labelled set only (SFT-only: the same labels and
updates as everyone). Every method with a teacher gets SOPD's data in the demo: the labelled set
and the teacher's answers to the unlabelled prompts (`sopd teacher label`, the demo's stage 4);
the on-policy methods also get SOPD's on-policy schedule (`--on-policy-fraction 0.25
--on-policy-draw batch`: a quarter of the steps train on the student's own samples, the others
on those references, TRL GKD's lmbda), so that across rows only the loss differs. A row marked
`@unlabelled` sees the unlabelled prompts only, without the teacher's answers (every step
samples). A method with a divergence gets the served teacher, unless the row names its own
`--teacher` (OPSD's `--teacher self`: no service). Every stage is cached (`sopd/stages.py`):
rerunning the script redoes nothing that finished, so it resumes. The default work folder is the
demo's, so it reuses the demo's data, teacher, warm start and the teacher's answers.

    .venv/bin/python benchmarks/compare_methods.py --seeds 0,1,2 --jobs 2 --rows '^--method (?!sopd --(tau|temperature))' \
        --write docs/RESULTS.md     # Tables 1-2 (not the sweeps, not the @unlabelled rows)
    .venv/bin/python benchmarks/compare_methods.py --quick --work /tmp/cmp --rows opsd --seeds 0   # a row's command, at --quick's size
    .venv/bin/python benchmarks/compare_methods.py --tables-only --write docs/RESULTS.md     # the tables of the runs so far

Prints the tables and writes them (between markers) into --write, a plot next to it, and
WORK/compare/results.json.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import re
import shlex
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sopd import stages  # noqa: E402
from sopd.demo import QUICK, STUDY, DemoConfig, label_stage, prepare_models, train_stage  # noqa: E402
from student_worker.loss import METHODS  # noqa: E402

ROWS = [
    ("methods", "SFT", "--method sft"),
    ("methods", "off-policy KD (forward KL, reference answers)", "--method kd"),
    ("methods", "OPD (reverse KL)", "--method opd"),
    ("methods", "forward KL (on-policy)", "--method fkl"),
    ("methods", "GKD beta 0.1", "--method gkd --beta 0.1"),
    ("methods", "GKD beta 0.5", "--method gkd --beta 0.5"),
    ("methods", "GKD beta 0.9", "--method gkd --beta 0.9"),
    ("methods", "SKD (speculative KD: student drafts, teacher top-25 vets)", "--method skd"),
    ("methods", "OPSD (self-distillation, the reference in the teacher's prompt)", "--method opsd --teacher self"),
    ("methods", "SOPD", "--method sopd"),
    ("ablations", "temperature JSD, no mask", "--method jsd"),
    ("ablations", "mask, no JSD (entropy mask + reverse KL)", "--method rkl --selection entropy"),
    ("ablations", "SOPD without anchors (w 0, no SFT term)", "--method sopd --unselected-weight 0 --sft-weight 0"),
    ("ablations", "SOPD, quantile selection (rho 0.5)", "--method sopd --selection quantile --rho 0.5"),
    ("ablations", "SOPD (tau auto, lambda 2)", "--method sopd"),
    ("tau", "tau 0.5", "--method sopd --tau 0.5"),
    ("tau", "tau 1.0", "--method sopd --tau 1.0"),
    ("tau", "tau 1.5", "--method sopd --tau 1.5"),
    ("tau", "tau 2.0", "--method sopd --tau 2.0"),
    ("tau", "tau auto", "--method sopd"),
    ("lambda", "lambda 1", "--method sopd --temperature 1"),
    ("lambda", "lambda 2", "--method sopd"),
    ("lambda", "lambda 4", "--method sopd --temperature 4"),
    # Without a single label: the 1,000 unlabelled prompts only, no SFT term (the `@unlabelled`
    # data marker), the remedies the diagnosis points to, each against the same budget.
    ("remedies", "SOPD, no labels", "@unlabelled --method sopd --sft-weight 0"),
    ("remedies", "+ lambda 1", "@unlabelled --method sopd --sft-weight 0 --temperature 1"),
    ("remedies", "+ distil only the first 40% of each answer", "@unlabelled --method sopd --sft-weight 0 --distill-prefix 0.4"),
    ("remedies", "+ keep where the top-1s differ", "@unlabelled --method sopd --sft-weight 0 --selection entropy_or_disagree"),
    ("remedies", "forward KL on-policy, no labels", "@unlabelled --method fkl"),
    ("remedies", "speculative KD (K 25, drafts of 5), no labels", "@unlabelled --method skd"),
]
TITLES = {"methods": "Table 1: methods", "ablations": "Table 2: ablations of SOPD",
          "tau": "Table 3a: entropy threshold tau (nats, tempered teacher)", "lambda": "Table 3b: temperature lambda",
          "remedies": "Table 4: distillation without labels (the 1,000 unlabelled prompts, no SFT term)"}
UNLABELLED = "@unlabelled"  # a row marker: the run sees the unlabelled prompts only
BEGIN, END = "<!-- compare_methods:begin -->", "<!-- compare_methods:end -->"


def slug(flags: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", flags.replace("--method ", "")).strip("-")


def row_data(flags: str, files: dict) -> Path:
    """The row's training data: the `@unlabelled` prompts; the labelled set for SFT; else SOPD's
    data in the demo (the labelled set and the teacher's answers to the unlabelled prompts)."""
    if flags.startswith(UNLABELLED):
        return files["distil"] / "unlabelled.jsonl"
    return files["student"] if not METHODS[flag_value(flags, "--method")].needs_teacher else files["sopd"]


def flag_value(flags: str, name: str) -> str | None:
    words = shlex.split(flags.removeprefix(UNLABELLED))
    return words[words.index(name) + 1] if name in words else None


def row_command(cfg: DemoConfig, files: dict, flags: str, url: str) -> tuple[Path, list[str], str | None]:
    """(data, the `sopd student train` flags of the row, the served teacher's URL or None): the
    served teacher when the method has a divergence and the row names no `--teacher` of its own
    (`--teacher self`), which then samples as many answers per prompt as the served rows do."""
    own = shlex.split(flags.removeprefix(UNLABELLED))
    method = METHODS[flag_value(flags, "--method")]
    needs = method.needs_teacher
    args = own + ["--lr", str(cfg.lr if needs else cfg.sft_lr), "--max-steps", str(cfg.steps)]
    if method.on_policy and "--on-policy-fraction" not in own:
        args += ["--on-policy-fraction", str(cfg.on_policy_fraction), "--on-policy-draw", cfg.on_policy_draw]
    if needs and "--teacher" in own:
        args += ["--samples-per-prompt", str(cfg.samples_per_prompt)]  # train_stage adds it with a served teacher
    return row_data(flags, files), args, url if needs and "--teacher" not in own else None


def run_folder(work: Path, flags: str, seed: int) -> Path:
    """Where one row's run for one seed trains (its evaluation goes to the same name under eval/)."""
    return work / "compare" / "runs" / f"{slug(flags)}-seed{seed}"


def train_row(cfg: DemoConfig, work: Path, files: dict, warm: Path, flags: str, seed: int, url: str,
              teacher_model: Path | None = None) -> Path:
    """One row's `sopd student train` stage for one seed (`teacher_model`: the model behind `url`):
    the trained model."""
    data, args, teacher = row_command(cfg, files, flags, url)
    return train_stage(dataclasses.replace(cfg, seed=seed), run_folder(work, flags, seed), warm, data, args, "",
                       teacher=teacher, teacher_model=teacher_model if teacher else None, quiet=True)


def run_row(cfg: DemoConfig, work: Path, files: dict, models: dict, flags: str, seed: int, url: str,
            evaluator: stages.Evaluator, fresh: stages.Evaluator | None = None) -> dict:
    """Train one row for one seed and score it (and on the fresh split, `fresh`): its results.json entry."""
    t0 = time.monotonic()
    model = train_row(cfg, work, files, models["warm"], flags, seed, url, models["teacher"])
    folder = run_folder(work, flags, seed)
    r = evaluator(work / "compare" / "eval" / folder.name, model)
    entry = {**{k: r[k] for k in ("accuracy", "macro_f1", "per_cos", "rea_cos", "unparseable", "n")}, **run_facts(folder)}
    if fresh is not None:
        entry["fresh_accuracy"] = fresh(work / "compare" / "eval-fresh" / folder.name, model)["accuracy"]
    also = f", fresh split {entry['fresh_accuracy']:.3f}" if fresh is not None else ""
    print(f"  done {flags} seed {seed}: Acc {r['accuracy']:.3f}{also} ({time.monotonic() - t0:.0f} s)", flush=True)
    return entry


def run_facts(folder: Path) -> dict:
    """What a run's metrics and stage record say: selected fraction, wall time, collapse."""
    rows = stages.train_rows(folder)
    record = json.loads((folder / stages.STAGE_FILE).read_text())
    return {"selected": stages.mean_selected(folder),
            "seconds": record["seconds"], "collapsed": any(r.get("collapsed") for r in rows),
            "tau": rows[-1].get("tau") if rows else None}


def fmt(values: list[float | None], digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values, ddof=1):.{digits}f}"


def runs_of(results: dict, flags: str) -> list[dict]:
    """Every seed's result for one row, whichever invocation ran it (the file accumulates)."""
    return [v for k, v in sorted(results.items()) if k.rsplit("|", 1)[0] == flags]


def tables(results: dict, reference: dict, fresh: dict | None = None) -> str:
    """The markdown tables; `fresh`: the teacher's and the warm start's results on the fresh split,
    which adds the column of every row's accuracy there (its runs' `fresh_accuracy`)."""
    out = []
    extra = " Acc, fresh split |" if fresh else ""
    for table, title in TITLES.items():
        out += [f"### {title}", "",
                "| method | flags | seeds | Acc |" + extra + " macro-F1 | Per-cos | Rea-cos | unparseable | selected | wall s/run |",
                "|---|---|---:|---:|" + ("---:|" if fresh else "") + "---:|---:|---:|---:|---:|---:|"]
        for name in ("teacher", "warm"):
            r = reference[name]
            cell = f" {fresh[name]['accuracy']:.3f} |" if fresh else ""
            out.append(f"| {name_of(name)} | | | {r['accuracy']:.3f} |{cell} {r['macro_f1']:.3f} | {r['per_cos']:.3f} | "
                       f"{r['rea_cos']:.3f} | {r['unparseable']}/{r['n']} | | |")
        for t, name, flags in ROWS:
            if t != table:
                continue
            rs = runs_of(results, flags)
            if not rs:  # a row not run yet shows as one: the table lists every row of ROWS
                out.append(f"| {name} | `{flags}` | 0 | not run yet |" + (" |" if fresh else "") + " | | | | | |")
                continue
            unparsed = fmt([r["unparseable"] / r["n"] for r in rs], 2)
            cell = ""
            if fresh:
                scored = [r["fresh_accuracy"] for r in rs if "fresh_accuracy" in r]
                cell = f" {fmt(scored)}{'' if len(scored) == len(rs) else f' ({len(scored)} seeds)'} |"
            out.append(f"| {name} | `{flags}` | {len(rs)} | {fmt([r['accuracy'] for r in rs])} |{cell} {fmt([r['macro_f1'] for r in rs])} | "
                       f"{fmt([r['per_cos'] for r in rs])} | {fmt([r['rea_cos'] for r in rs])} | {unparsed} | "
                       f"{fmt([r['selected'] for r in rs], 2)} | {np.mean([r['seconds'] for r in rs]):.0f} |")
        out.append("")
    return "\n".join(out)


def name_of(name: str) -> str:
    return {"teacher": "teacher (SFT on the labelled pool)", "warm": "student warm start (the start of every row)"}[name]


def plot(results: dict, reference: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(t, n, f) for t, n, f in ROWS if runs_of(results, f) and t in ("methods", "ablations")]
    seen, labels, means, errs = set(), [], [], []
    for _, name, flags in rows:
        if flags in seen:
            continue
        seen.add(flags)
        accs = [r["accuracy"] for r in runs_of(results, flags)]
        labels.append(name)
        means.append(np.mean(accs))
        errs.append(np.std(accs, ddof=1) if len(accs) > 1 else 0.0)
    fig, ax = plt.subplots(figsize=(10, 0.45 * len(labels) + 1.5))
    y = np.arange(len(labels))
    ax.barh(y, means, xerr=errs, color="tab:blue", alpha=0.8)
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.axvline(reference["teacher"]["accuracy"], color="black", linestyle="--", label="teacher")
    ax.axvline(reference["warm"]["accuracy"], color="grey", linestyle=":", label="warm start")
    ax.set_xlabel("held-out Action accuracy (mean ± sd over seeds)")
    ax.set_xlim(0, 1)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)


def write_section(path: Path, text: str, begin: str = BEGIN, end: str = END) -> None:
    """TEXT between the markers BEGIN and END of PATH (appended with them when absent)."""
    old = path.read_text() if path.exists() else ""
    block = f"{begin}\n{text}\n{end}"
    if begin in old and end in old:
        new = old[: old.index(begin)] + block + old[old.index(end) + len(end):]
    else:
        new = old.rstrip() + "\n\n" + block + "\n"
    path.write_text(new)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "demo", help="the demo's run folder (reused)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--rows", default=".*", help="regex on the row flags: run only those")
    ap.add_argument("--steps", type=int, default=None, help="updates per run (default the demo's, 375)")
    ap.add_argument("--eval-records", type=int, default=None, help="test records scored (default the demo's, 300)")
    ap.add_argument("--jobs", type=int, default=2, help="training runs at once (one thread each)")
    ap.add_argument("--write", type=Path, default=None, help="markdown file to write the tables into (between markers)")
    ap.add_argument("--tables-only", action="store_true",
                    help="train nothing: print (and --write) the tables of the runs in WORK/compare/results.json")
    ap.add_argument("--fresh-test", type=Path, default=None, metavar="JSONL",
                    help="also score every run on this test file (a `sopd data synth` split from an unused seed): "
                         "a column of its own")
    ap.add_argument("--quick", action="store_true", help="the demo's --quick sizes (teacher, data, 2 updates): checks rows' commands run")
    args = ap.parse_args(argv)
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    demo = QUICK if args.quick else STUDY  # the tables' budget: 375 updates, the 1,000 prompts
    cfg = dataclasses.replace(demo, steps=args.steps or demo.steps, eval_records=args.eval_records or demo.eval_records)
    seeds = [int(s) for s in args.seeds.split(",")]
    t0 = time.monotonic()
    print(f"teacher and warm start in {args.work} (cached when the demo ran)", flush=True)
    args.work = args.work.resolve()  # the demo keys its stages by absolute paths
    files, models = prepare_models(demo, args.work, quiet=True)
    evaluator = stages.Evaluator(files["test"], limit=cfg.eval_records, max_new_tokens=cfg.max_new_tokens)
    work = args.work
    reference = {n: evaluator(work / "compare" / "eval" / n, models[n]) for n in ("teacher", "warm")}
    fresh = fresh_reference = None
    if args.fresh_test:
        fresh = stages.Evaluator(args.fresh_test.resolve(), limit=cfg.eval_records, max_new_tokens=cfg.max_new_tokens)
        fresh_reference = {n: fresh(work / "compare" / "eval-fresh" / n, models[n]) for n in ("teacher", "warm")}
    pattern = re.compile(args.rows)
    todo = [] if args.tables_only else list(dict.fromkeys(f for _, _, f in ROWS if pattern.search(f)))

    from teacher_server.serve import teacher_process

    results_path = work / "compare" / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    with (teacher_process(models["teacher"], log=work / "compare" / "teacher-serve.log", timeout=300)
          if todo else contextlib.nullcontext()) as url:
        if todo:  # SOPD's data in the demo (cached when the demo ran): the teacher's answers beside the labels
            files["sopd"] = label_stage(demo, work / "data" / "sopd", files, url, models["teacher"], store=False)
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            jobs = {(f, s): pool.submit(run_row, cfg, work, files, models, f, s, url, evaluator, fresh)
                    for f in todo for s in seeds}
            for (flags, seed), job in jobs.items():  # in submission order; each saved as it lands
                results[f"{flags}|{seed}"] = job.result()
                results_path.write_text(json.dumps(results, indent=1) + "\n")
    text = tables(results, reference, fresh_reference)
    print(text)
    if args.write:
        png = args.write.parent / "figures" / "compare_methods.png"
        plot(results, reference, png)
        header = (f"Produced by `benchmarks/compare_methods.py` (last call: `{shlex.join(sys.argv[1:])}`) on "
                  f"{platform.machine()} ({os.cpu_count()} cores, CPU only), {time.strftime('%Y-%m-%d')}: "
                  f"seeds per row in the table, "
                  f"{cfg.steps} updates per run from the demo's warm start (lr {cfg.lr}; SFT {cfg.sft_lr}), "
                  f"{reference['teacher']['n']} held-out test scenes, greedy answers"
                  + (f"; the fresh split's column: the same runs on {fresh_reference['teacher']['n']} scenes of "
                     f"`{args.fresh_test}`" if fresh_reference else "")
                  + ". Mean ± sample sd over seeds.\n\n"
                  f"![comparison](figures/{png.name})\n")
        write_section(args.write, header + "\n" + text)
        print(f"-> {args.write} and {png}")
    print(f"SUMMARY {len(todo)} rows x {len(seeds)} seeds in {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

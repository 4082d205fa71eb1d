"""`sopd demo` (`make demo`): selective on-policy distillation working on the navigation task.

The regime is the one where distillation has something to offer: the teacher knows more than the
labels the student gets. On a fresh machine, CPU only, with the tiny models of the real
architectures:

1. data: synthetic corridor scenes with rule-derived five-part answers (`sopd data synth`); a
   labelled pool for the teacher, a small labelled set for the student (like SNEI's few hundred
   pictures), 3,000 unlabelled prompts, a validation split for the curves and a held-out test split;
2. the teacher (tiny Qwen3-VL) is SFT'd on the labelled pool (`sopd student train --method sft`);
3. it is served by `sopd teacher serve` on loopback;
4. the student (tiny Qwen2.5-VL) is warm-started with a short SFT on its small labelled set;
5. the teacher answers the unlabelled prompts (`sopd teacher label --store-distributions`), and its
   distributions over its own answers are stored with them: SOPD trains on those answers without
   asking the teacher again, and the live teacher scores only the student's own samples. The
   time saved goes to transfer: from the warm start, with the same number of updates (1,125),
   SFT only on the labelled set, and SOPD on the labelled set and the teacher's 3,000 answers
   (the budget that reached 97% of the teacher in docs/RESULTS.md, "Distillation that lasts");
6. `sopd eval` of the teacher, the warm start and both students on the test split: one table,
   `report.md`, the curves and confusion matrices as PNGs under the run folder.

Every stage is one real command, printed before it runs and cached in the run folder (a finished
stage with the same command is not redone: a second run reuses data and teacher). `--quick` is
the same pipeline at smoke-test size, the initial student as its warm start (its numbers mean
nothing); `--fresh` redoes every stage.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from protocol.flags import DeprecatedAlias
from sopd import stages

METRICS = (("accuracy", "Acc"), ("macro_f1", "macro-F1"), ("per_cos", "Per-cos"), ("rea_cos", "Rea-cos"))


@dataclass(frozen=True)
class DemoConfig:
    """Sizes and budgets of one demo run (chosen by measurement: docs/RESULTS.md, "The demo's regime")."""

    scenes: int = 2500  # labelled scenes synthesised: 80% training pool, 20% the test split
    validation: int = 100  # taken from the end of the training pool: the curves, never the test split
    student_labelled: int = 50  # the student's labelled set: the first records of the pool (why 50: DECISIONS)
    unlabelled: int = 1000  # prompts without answers in the synth stage (what the benchmarks' tables read)
    more_prompts: int = 2000  # more unlabelled prompts, from another seed (`more_seed`): 3,000 for the teacher to answer
    more_seed: int = 777  # transfer_remedies.py's EXTRA_SEED: the very prompts its 3,000-prompt rows measured
    labelled_repeat: int = 5  # the labelled set's copies in data/distil (compare_methods' and the README's runs; SOPD's data has them once)
    image_size: int = 112
    balance: str = "uniform"  # six actions equally often: accuracy then means what it says
    teacher_size: str = "xs"
    student_size: str = "xs"
    teacher_steps: int = 800
    teacher_lr: float = 3e-3
    warm_steps: int = 400  # SFT to its plateau: a weak start's samples are mostly off the task's format
    warm_lr: float = 3e-3
    steps: int = 1125  # updates after the warm start, the same for SFT-only and SOPD: 3 passes over the 3,000 prompts
    lr: float = 3e-3  # SOPD's; each student at the learning rate that did best for it at this budget
    sft_lr: float = 3e-3  # SFT-only's, searched over 1e-3 / 3e-3 at 1,125 updates and chosen on the validation split
    # (docs/RESULTS.md, "Distillation that lasts": 0.513 ± 0.042 against 1e-3's 0.497 ± 0.025)
    on_policy_fraction: float = 0.25  # SOPD: the share of steps trained on the student's own samples
    on_policy_draw: str = "batch"  # drawn per micro-batch: a quarter of the steps sample, each its whole batch
    # SOPD's anchors (w and the SFT term) off: the three steps in four on the references already hold
    # the format, and without the anchors it did better in every comparison (docs/DECISIONS.md)
    unselected_weight: float = 0.0
    sft_weight: float = 0.0
    batch_size: int = 8
    samples_per_prompt: int = 2
    max_new_tokens: int = 160  # above the longest reference answer (117 tokens): no cut answers
    eval_every: int = 375  # the students' curves: 4 points (0, 375, 750, 1,125)
    teacher_eval_every: int = 200
    eval_records: int = 300  # of the test split
    # of the validation split, at each evaluation during training (0 = none): all 100, drawn with
    # +-2 standard errors, so that a gap the table resolves is not shown reversed by noise
    curve_records: int = 100
    seed: int = 0


# The smoke test pays for process starts (~10 s of imports each), not for steps: no evaluation
# during training, no warm-start stage (its command is the SFT-only stage's with other numbers),
# and no second synth stage for more prompts.
# The budget the benchmarks' tables at 375 updates were measured at (compare_methods.py,
# diagnose_transfer.py): the teacher's answers to the 1,000 unlabelled prompts, asked live.
STUDY = DemoConfig(steps=375, more_prompts=0, eval_every=125, curve_records=48)
QUICK = DemoConfig(scenes=60, validation=8, student_labelled=16, unlabelled=8, more_prompts=0, labelled_repeat=1, image_size=64,
                   teacher_steps=4, warm_steps=0, steps=2, batch_size=4, max_new_tokens=24, eval_records=8,
                   curve_records=0)


def prepare_data(cfg: DemoConfig, root: Path) -> dict[str, Path]:
    """Synthesise the scenes once, then cut the files every later stage reads."""
    data = root / "data"
    stages.run(data / "synth", ["data", "synth", "--out", str(data / "synth"), "--n", str(cfg.scenes),
                                "--unlabelled", str(cfg.unlabelled), "--size", str(cfg.image_size),
                                "--balance", cfg.balance, "--seed", str(cfg.seed)], quiet=True)
    synth = data / "synth"
    pool = (synth / "train.jsonl").read_text().splitlines()
    if len(pool) < cfg.validation + cfg.student_labelled:
        raise ValueError(f"{len(pool)} training scenes cannot hold {cfg.validation} validation and "
                         f"{cfg.student_labelled} student records: raise --scenes")
    teacher_pool, validation = pool[: len(pool) - cfg.validation], pool[len(pool) - cfg.validation:]
    # Paths in records resolve against the file's folder, so every cut lives next to images/.
    files = {"teacher": synth / "teacher.jsonl", "validation": synth / "validation.jsonl",
             "student": synth / "student_labelled.jsonl", "test": synth / "test.jsonl",
             "unlabelled": synth / "unlabelled.jsonl"}
    files["teacher"].write_text("\n".join(teacher_pool) + "\n")
    files["validation"].write_text("\n".join(validation) + "\n")
    files["student"].write_text("\n".join(teacher_pool[: cfg.student_labelled]) + "\n")
    # The distillation data: the student's labelled records and the unlabelled prompts together.
    distil = data / "distil"
    distil.mkdir(exist_ok=True)
    # The labelled set is repeated so that about half the prompts carry a reference (the SFT term):
    # measured, a student that meets a labelled prompt in one batch of six drifted off the format.
    labelled = [_rebase(line, synth, distil, copy) for copy in range(cfg.labelled_repeat)
                for line in files["student"].read_text().splitlines()]
    (distil / "student.jsonl").write_text("".join(line + "\n" for line in labelled))
    unlabelled = [_rebase(line, synth, distil) for line in files["unlabelled"].read_text().splitlines()]
    (distil / "unlabelled.jsonl").write_text("".join(line + "\n" for line in unlabelled))
    files["distil"] = distil
    files["prompts"] = distil / "unlabelled.jsonl"
    if not cfg.more_prompts:
        return files
    # What the teacher answers: the unlabelled prompts and as many more from another seed (their
    # scenes differ from every split's), side by side in one folder. The very command (and so the
    # cached stage) of transfer_remedies.py's 2,000 more prompts.
    more = data / f"extra-seed{cfg.more_seed}"
    stages.run(more, ["data", "synth", "--out", str(more), "--n", "10", "--unlabelled", str(cfg.more_prompts),
                      "--seed", str(cfg.more_seed), "--balance", cfg.balance, "--size", str(cfg.image_size)], quiet=True)
    prompts = data / f"prompts-{cfg.unlabelled + cfg.more_prompts}"
    prompts.mkdir(exist_ok=True)
    (prompts / "a-unlabelled.jsonl").write_text("".join(_rebase(line, synth, prompts) + "\n" for line in files["unlabelled"].read_text().splitlines()))
    (prompts / "b-more.jsonl").write_text("".join(_rebase(line, more, prompts, prefix="more-") + "\n"
                                                  for line in (more / "unlabelled.jsonl").read_text().splitlines()))
    files["prompts"] = prompts
    return files


def _rebase(line: str, src: Path, dst: Path, copy: int = 0, prefix: str = "") -> str:
    """A record of SRC/*.jsonl as written in DST (its image paths, a unique id per copy or prefix)."""
    from student_worker.data import rebase_images

    record = rebase_images(json.loads(line), src, dst)
    if copy:
        record["id"] = f"{record.get('id', 'record')}-copy{copy}"
    if prefix:
        record["id"] = prefix + record.get("id", "record")
    return json.dumps(record)


_SAY = threading.Lock()


def _say(msg: str) -> None:
    with _SAY:  # the two lanes print from two threads: one line each, never interleaved
        sys.stdout.write(f"[demo] {msg}\n")
        sys.stdout.flush()


def train_stage(cfg: DemoConfig, folder: Path, model: Path, data: Path, flags: list[str], title: str, *,
                teacher: str | None = None, teacher_model: Path | None = None, curves: Path | None = None,
                eval_every: int | None = None, quiet: bool = False, stream: bool = True) -> Path:
    """One `sopd student train` stage with the demo's common flags; returns the trained model.
    `teacher` is the served teacher's URL (kept out of the cache key: it changes per run), and
    `teacher_model` the model it serves (in the key by its weights: a retrained teacher redoes the stage);
    `curves` is the validation file the task figures are logged on, every `eval_every` steps
    (default the config's). `stream=False` prints the command but sends the output to its log only
    (a stage running beside another that streams)."""
    args = ["student", "train", "--model", str(model), "--data", str(data), "--out", str(folder), *flags,
            "--batch-size", str(cfg.batch_size), "--max-new-tokens", str(cfg.max_new_tokens), "--warmup", "0.05",
            "--seed", str(cfg.seed), "--save-every", "0", "--log-every", "10", "--no-progress"]
    if curves is not None and cfg.curve_records:
        args += ["--eval-data", str(curves), "--eval-every", str(eval_every or cfg.eval_every),
                 "--eval-max-records", str(cfg.curve_records), "--answer-format", "navigation"]
    key = list(args)
    if teacher is not None:
        args += ["--teacher", teacher, "--samples-per-prompt", str(cfg.samples_per_prompt)]
        key += ["--teacher", "SERVED-TEACHER", "--samples-per-prompt", str(cfg.samples_per_prompt)]
    served = {"SERVED-TEACHER": teacher_model} if teacher_model is not None else None
    if not quiet:
        log = folder.parent / f"{folder.name}.log"
        fresh = stages.cached(folder, key, served) is None
        state = "running" if fresh and stream else f"running beside, log {log}" if fresh else "cached, not redone"
        _say(f"{title} ({state}):\n       {shlex.join(['sopd', *args])}")
    done = stages.run(folder, args, key=key, quiet=quiet or not stream, inputs=served)
    if not quiet and not stream and not done["cached"]:
        _say(f"{title.split(':')[0]}: done in {done['seconds']:.0f} s")
    return stages.model_of(folder)


def _data(cfg: DemoConfig, root: Path, *, quiet: bool) -> tuple[dict[str, Path], dict[str, int]]:
    from models.tiny import cached_tiny

    root.mkdir(parents=True, exist_ok=True)
    for role, size in (("teacher", cfg.teacher_size), ("student", cfg.student_size)):
        cached_tiny(role, size)  # built here, before two lanes that share the cache start
    files = prepare_data(cfg, root)
    n = {k: sum(1 for _ in open(v)) for k, v in files.items() if v.is_file()}
    n["prompts"] = sum(1 for f in _jsonl(files["prompts"]) for _ in open(f))
    if not quiet:
        _say("data: " + ", ".join(f"{k} {c}" for k, c in n.items()) + f" records ({cfg.balance} actions, "
             f"{cfg.image_size}px) in {files['teacher'].parent}")
    return files, n


def _teacher_stage(cfg: DemoConfig, root: Path, files: dict[str, Path], n: dict[str, int], *, quiet: bool) -> Path:
    from models.tiny import cached_tiny

    return train_stage(cfg, root / "runs" / "teacher", cached_tiny("teacher", cfg.teacher_size), files["teacher"],
                       ["--method", "sft", "--lr", str(cfg.teacher_lr), "--max-steps", str(cfg.teacher_steps)],
                       f"1/5 teacher SFT: tiny Qwen3-VL ({cfg.teacher_size}) on {n['teacher']} labelled scenes",
                       curves=files["validation"], eval_every=cfg.teacher_eval_every, quiet=quiet)


def _warm_stage(cfg: DemoConfig, root: Path, files: dict[str, Path], n: dict[str, int], *, quiet: bool) -> Path:
    """Runs beside the teacher's stage: its output goes to its log only."""
    from models.tiny import cached_tiny

    student_init = cached_tiny("student", cfg.student_size)
    if not cfg.warm_steps:  # QUICK: the initial student is the warm start
        return student_init
    return train_stage(cfg, root / "runs" / "warm", student_init, files["student"],
                       ["--method", "sft", "--lr", str(cfg.warm_lr), "--max-steps", str(cfg.warm_steps)],
                       f"2/5 student warm start: tiny Qwen2.5-VL ({cfg.student_size}), SFT on {n['student']} labelled scenes",
                       quiet=quiet, stream=False)


def prepare_models(cfg: DemoConfig, root: Path, *, quiet: bool = False) -> tuple[dict[str, Path], dict[str, Path]]:
    """The data, the SFT'd teacher and the student's warm start: (files, models). The two trainings
    run at once, one core each (a stage's child is single-threaded: `sopd.stages`)."""
    files, n = _data(cfg, root, quiet=quiet)
    with ThreadPoolExecutor(1) as side:
        warm = side.submit(_warm_stage, cfg, root, files, n, quiet=quiet)
        teacher = _teacher_stage(cfg, root, files, n, quiet=quiet)
        return files, {"teacher": teacher, "warm": warm.result()}


def _jsonl(path: Path) -> list[Path]:
    return sorted(path.glob("*.jsonl")) if path.is_dir() else [path]


def label_stage(cfg: DemoConfig, folder: Path, files: dict[str, Path], url: str, teacher_model: Path, *,
                store: bool = True) -> Path:
    """SOPD's data and the teacher's store: the teacher's greedy answers to the unlabelled prompts
    (`sopd teacher label`, marked as the teacher's, so they get no SFT term) beside the student's
    labelled scenes, once, and with `--store-distributions` the teacher's tempered top-k over each
    of its answers, as the trainer would ask for it (temperature 2, k 20: the trainer's), in
    FOLDER/teacher.store. SOPD then trains on those answers without asking the teacher again.
    Every prompt has a reference; `--on-policy-fraction` decides, per batch and epoch, whether
    the student trains on it or on its own samples. One replica: the labels are then the same
    bytes on every run (two replicas form different batches, and the greedy answers of a few
    prompts change). Returns the data folder (its store: `store_of`). store=False: the labels
    alone, as the benchmarks' tables at 375 updates were measured."""
    args = ["teacher", "label", "--data", str(files["prompts"]), "--out", str(folder / "teacher.jsonl"),
            "--max-new-tokens", str(cfg.max_new_tokens)] + (["--store-distributions"] if store else [])
    n = sum(1 for f in _jsonl(files["prompts"]) for _ in open(f))
    _say(f"4/5 the teacher answers the {n} unlabelled prompts, and its distributions over its answers are stored with them:\n"
         f"       {shlex.join(['sopd', *args[:2], '--teacher', url, *args[2:]])}")
    stages.run(folder, [*args[:2], "--teacher", url, *args[2:]], key=args, quiet=True,
               inputs={"SERVED-TEACHER": teacher_model})
    labelled = files["student"].read_text().splitlines()
    (folder / "student.jsonl").write_text("".join(_rebase(line, files["student"].parent, folder) + "\n" for line in labelled))
    return folder


def store_of(data: Path) -> Path:
    """The teacher store `label_stage` writes beside its labels."""
    return data / "teacher.store"


def _query(url: str, files: dict[str, Path]) -> None:
    """The ad hoc query, on one held-out scene with its reference answer: where the teacher is unsure."""
    from sopd.query import query

    record = json.loads(files["test"].read_text().splitlines()[0])
    image = files["test"].parent / record["images"][0]
    answer = record["messages"][1]["content"]
    question = record["messages"][0]["content"][1]["text"]
    _say(f"the teacher's view of one held-out answer (tokens above tau are what SOPD trains on):\n"
         f"       sopd teacher query --teacher {url} --image {image} --prompt {shlex.quote(question)} "
         f"--answer {shlex.quote(answer.splitlines()[0][:40] + '...')} --top-k 3")
    result = query(url, question, answer, image=image, top_k=3, temperature=2.0)
    tokens = result["tokens"]
    unsure = sorted(range(len(tokens)), key=lambda i: -tokens[i]["entropy"])[:8]
    print(f"       {len(tokens)} answer tokens; the {len(unsure)} with the highest tempered entropy:")
    for i in sorted(unsure):
        t = tokens[i]
        alts = "  ".join(f"{txt!r} {math.exp(a['logprob']):.2f}" for txt, a in zip(t["_top_text"], t["top"]))
        print(f"       #{i:<3} {t['text']!r:<14} entropy {t['entropy']:.3f}  p {math.exp(t['logprob']):.2f}  top: {alts}")


def run_demo(cfg: DemoConfig, root: Path) -> dict:
    """Every stage; returns the results that `write_report` turns into report.md.

    Two lanes, one core each (every stage's child is single-threaded, and so is each in-process
    evaluation): the teacher's lane (SFT, serving, labelling, SOPD against it) is the long one and
    streams its output; the student's lane (warm start, SFT-only, their evaluations) runs beside
    it, into its logs. Each model is evaluated as soon as it is trained."""
    import torch

    t0 = time.monotonic()
    _say(f"run folder {root}; building or reusing the tiny models and the data")
    files, n = _data(cfg, root, quiet=False)
    runs = root / "runs"
    evaluator = stages.Evaluator(files["test"], limit=cfg.eval_records, max_new_tokens=cfg.max_new_tokens)
    models: dict[str, Path] = {}

    def evaluate(name: str) -> dict:
        _say(f"5/5 evaluating {name} on {min(cfg.eval_records, n['test'])} held-out test scenes (greedy answers):\n"
             f"       {shlex.join(['sopd', *evaluator.command(models[name])])}")
        result = evaluator(root / "eval" / name, models[name])
        # per scene, in the test file's order: what the paired comparisons of `verdict` need
        answers = [json.loads(line) for line in (root / "eval" / name / "answers.jsonl").read_text().splitlines()]
        return {**result, "correct": [int(a["pred"] == a["gold"]) for a in answers]}

    def student_lane() -> dict[str, dict]:
        models["warm"] = _warm_stage(cfg, root, files, n, quiet=False)
        warm_ready.set()
        models["sft"] = train_stage(cfg, runs / "sft", models["warm"], files["student"],
                                    ["--method", "sft", "--lr", str(cfg.sft_lr), "--max-steps", str(cfg.steps)],
                                    f"3/5 SFT-only student: {cfg.steps} more steps on the same {n['student']} labelled scenes",
                                    curves=files["validation"], stream=False)
        return {name: evaluate(name) for name in ("warm", "sft")}

    from teacher_server.serve import teacher_process

    warm_ready = threading.Event()
    with ThreadPoolExecutor(2, initializer=torch.set_num_threads, initargs=(1,)) as lanes:
        side = lanes.submit(student_lane)
        models["teacher"] = _teacher_stage(cfg, root, files, n, quiet=False)
        # on the core the student's lane has given up by now, while the teacher labels on the other
        ends = {"teacher": lanes.submit(evaluate, "teacher")}
        _say(f"4/5 serving the teacher: sopd teacher serve --model {models['teacher']} --port 0 (loopback)")
        with teacher_process(models["teacher"], log=root / "teacher-serve.log", timeout=300) as url:
            _say(f"teacher ready at {url}")
            _query(url, files)
            # its own folder: benchmarks/compare_methods.py keeps data/sopd (STUDY's 1,000 answers, no store)
            data = label_stage(cfg, root / "data" / f"sopd-{n['prompts']}", files, url, models["teacher"])
            while not warm_ready.wait(5):
                if side.done():  # the student's lane failed before its warm start: raise its error
                    side.result()
            models["sopd"] = train_stage(
                cfg, runs / "sopd", models["warm"], data,
                ["--method", "sopd", "--lr", str(cfg.lr), "--max-steps", str(cfg.steps),
                 "--on-policy-fraction", str(cfg.on_policy_fraction), "--on-policy-draw", cfg.on_policy_draw,
                 "--unselected-weight", str(cfg.unselected_weight), "--sft-weight", str(cfg.sft_weight),
                 "--teacher-store", str(store_of(data))],
                f"4/5 SOPD student: {cfg.steps} steps from the warm start, on {n['student']} labelled + "
                f"{n['prompts']} teacher-labelled prompts (their teacher replies read from its store; the live "
                f"teacher scores the student's own samples), "
                f"{cfg.on_policy_fraction:.0%} of the steps on the student's own samples, w {cfg.unselected_weight:g}, "
                f"SFT-term weight {cfg.sft_weight:g}", teacher=url,
                teacher_model=models["teacher"], curves=files["validation"])
        ends["sopd"] = lanes.submit(evaluate, "sopd")
        results = {"teacher": ends["teacher"].result(), **side.result(), "sopd": ends["sopd"].result()}
    return {"config": dataclasses.asdict(cfg), "results": results, "runs": {k: str(v) for k, v in models.items()},
            "seconds": round(time.monotonic() - t0), "selected": stages.mean_selected(runs / "sopd"),
            "scorings": scorings(runs / "sopd"), "stage_seconds": stage_seconds(root)}


def scorings(run_dir: Path) -> dict[str, int]:
    """The teacher replies SOPD's logged steps asked the live teacher for and read from the store."""
    rows = stages.train_rows(run_dir)
    return {kind: int(sum(r.get(f"teacher_{kind}") or 0 for r in rows)) for kind in ("live", "stored")}


def stage_seconds(root: Path) -> dict[str, float]:
    """Each stage's own seconds (its stage.json) as this run found or made it."""
    out = {}
    for record in sorted(root.glob("*/*/stage.json")):
        out[f"{record.parent.parent.name}/{record.parent.name}"] = json.loads(record.read_text()).get("seconds")
    return out


NAMES = {"teacher": "teacher (Qwen3-VL, SFT on the labelled pool)", "warm": "student warm start (SFT)",
         "sft": "student, SFT only (same updates)", "sopd": "student, SOPD (warm start + distillation)"}


def table(results: dict[str, dict]) -> str:
    """The markdown table the demo prints (and its test parses)."""
    lines = ["| model | " + " | ".join(h for _, h in METRICS) + " | unparseable |",
             "|---|" + "---:|" * (len(METRICS) + 1)]
    for name, r in results.items():
        cells = ["-" if r.get(k) is None else f"{r[k]:.3f}" for k, _ in METRICS]
        lines.append(f"| {NAMES.get(name, name)} | " + " | ".join(cells) + f" | {r['unparseable']}/{r['n']} |")
    return "\n".join(lines)


def paired(a: list[int], b: list[int]) -> tuple[float, float]:
    """(mean, standard error) of the per-scene difference a_i - b_i of two models' correctness (0/1)
    on the same scenes: the paired test, far tighter than comparing two independent accuracies,
    because most scenes are right (or wrong) for both."""
    if len(a) != len(b) or len(a) < 2:
        raise ValueError(f"paired scores need the same scenes, at least 2: got {len(a)} and {len(b)}")
    d = [x - y for x, y in zip(a, b)]
    mean = sum(d) / len(d)
    return mean, math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d))


def verdict(results: dict[str, dict]) -> list[str]:
    """The claims the demo exists to show, checked on the numbers it printed: a difference is
    resolved when it exceeds two standard errors of the paired per-scene difference (`paired`,
    each result's `correct`), and called a tie otherwise."""
    t, w, s, d = (results[k]["accuracy"] for k in ("teacher", "warm", "sft", "sopd"))
    n = results["sopd"]["n"]

    def compare(a: str, b: str) -> tuple[str, bool]:
        """(the difference as printed, whether it exceeds two standard errors)."""
        diff, se = paired(results[a]["correct"], results[b]["correct"])
        return (f"{diff:+.3f}, {diff / se:+.1f} SE", abs(diff) > 2 * se) if se else (f"{diff:+.3f}", diff != 0)

    (ts, ts_clear), (dw, dw_clear), (ds, ds_clear) = compare("teacher", "sft"), compare("sopd", "warm"), compare("sopd", "sft")
    out = [f"teacher vs SFT-only student, Action accuracy: {t:.3f} vs {s:.3f} ({ts}) -> "
           + ("the teacher knows more than the student's labels teach" if t > s else "NOT shown: the teacher is not ahead")
           + ("" if ts_clear else f" (within noise on {n} scenes)")]
    moved = abs(t - d) < abs(t - w)
    out.append(f"SOPD student from its warm start: {w:.3f} -> {d:.3f} ({dw}; teacher {t:.3f}) -> "
               + ("moved towards the teacher" if moved else "did NOT move towards the teacher")
               + ("" if dw_clear else f" (within noise on {n} scenes)")
               + (f"; {d / t:.0%} of the teacher's accuracy" if t else ""))
    if ds_clear:
        tail = "SOPD ahead" if d > s else "SFT-only ahead"
    else:
        tail = f"a tie on {n} scenes (the difference is under two standard errors)"
    out.append(f"SOPD vs SFT-only with the same updates: {d:.3f} vs {s:.3f} ({ds}) -> {tail}")
    return out


def write_report(summary: dict, root: Path) -> Path:
    """report.md and figures/ (curves, confusion matrices) under the run folder."""
    import numpy as np

    from task.metrics import save_confusion_png

    figures = root / "figures"
    figures.mkdir(exist_ok=True)
    results = summary["results"]
    for name, r in results.items():
        save_confusion_png(np.array(r["confusion"]), figures / f"confusion-{name}.png", title=f"{NAMES[name]}")
    cfg = summary["config"]
    _plot_curves(root / "runs", results, figures / "curves.png", min(cfg["curve_records"], cfg["validation"]))
    lines = [
        "# sopd demo report", "",
        f"Held-out test split, {results['teacher']['n']} scenes, greedy answers (`sopd eval`). "
        f"Wall time {summary['seconds']} s on this machine (cached stages are not redone).", "",
        table(results), "",
        *[f"- {v}" for v in verdict(results)],
        f"- SOPD selected {summary['selected']:.1%} of the answer tokens of its own samples per step on average (tau auto)."
        if summary["selected"] is not None else "- SOPD selected fraction: not logged.",
        *([f"- SOPD's teacher replies on its logged steps: {summary['scorings']['stored']} read from the teacher store "
           f"(the teacher's answers, scored once when they were written), {summary['scorings']['live']} asked of the live "
           "teacher (the student's own samples, and the labelled scenes)."] if summary.get("scorings") else []), "",
        "## What ran", "",
        f"- teacher: {cfg['teacher_steps']} SFT steps at lr {cfg['teacher_lr']} on the labelled pool;",
        f"- student warm start: {cfg['warm_steps']} SFT steps at lr {cfg['warm_lr']} on {cfg['student_labelled']} labelled scenes;",
        f"- then {cfg['steps']} steps: SFT only on the same labelled scenes (lr {cfg['sft_lr']}), or SOPD (lr {cfg['lr']}) "
        f"on them and the teacher's answers to {cfg['unlabelled'] + cfg.get('more_prompts', 0)} unlabelled prompts "
        f"(`sopd teacher label --store-distributions`: the teacher's replies to its answers read from its store, the live "
        f"teacher asked about the rest), "
        f"{cfg['on_policy_fraction']:.0%} of the {'steps' if cfg.get('on_policy_draw') == 'batch' else 'records each epoch'} "
        f"on the student's own samples ({cfg['samples_per_prompt']} a prompt); SOPD's unselected weight w "
        f"{cfg.get('unselected_weight', 'at its default')}, SFT-term weight {cfg.get('sft_weight', 'at its default')}.",
        "- each stage's exact command is in its `stage.json` and at the top of its log (`runs/*.log`).", "",
        "## Figures", "",
        "![curves](figures/curves.png)", "",
        *[f"![{n}](figures/confusion-{n}.png)" for n in results], "",
        "Curves are on the validation split (never the test split); the table is on the test split.",
    ]
    (root / "report.md").write_text("\n".join(lines) + "\n")
    (root / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return root / "report.md"


def _plot_curves(runs: Path, results: dict, png: Path, curve_n: int) -> None:
    """Five panels: the students' validation accuracy (+-2 binomial standard errors over the
    `curve_n` scenes); SFT-only's cross-entropy and SOPD's divergence, each on its own axis (they
    are different losses); the tokens SOPD's mask selected on the student's own samples (its
    steps on references keep every token, so they are left out); the teacher's SFT."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(23, 3.9))
    colours = {"sft": "tab:orange", "sopd": "tab:green"}
    for name in ("sft", "sopd"):
        pts = [(r["step"], r["task_accuracy"]) for r in stages.train_rows(runs / name, "eval") if r.get("task_accuracy") is not None]
        if pts:
            steps, acc = zip(*pts)
            bars = [2 * math.sqrt(a * (1 - a) / curve_n) if curve_n else 0.0 for a in acc]
            axes[0].errorbar(steps, acc, yerr=bars, marker="o", capsize=3, color=colours[name], label=NAMES[name])
    for name, style in (("teacher", "--"), ("warm", ":")):
        axes[0].axhline(results[name]["accuracy"], color="grey", linestyle=style, label=f"{NAMES[name]} (test)")
    axes[0].set(title=f"students: Action accuracy, {curve_n} validation scenes (+-2 SE)", xlabel="step after the warm start", ylim=(0, 1))
    axes[0].legend(fontsize=7)
    sft = stages.train_rows(runs / "sft")
    axes[1].plot([r["step"] for r in sft], [r["loss"] for r in sft], color=colours["sft"])
    axes[1].set(title="SFT-only: cross-entropy (training)", xlabel="step", yscale="log")
    sopd = stages.train_rows(runs / "sopd")
    for label, rows, marker in (("steps on references (forward KL)", [r for r in sopd if not r.get("sampled_frac")], "."),
                                ("steps on its own samples (masked JSD)", [r for r in sopd if r.get("sampled_frac")], "x")):
        axes[2].plot([r["step"] for r in rows], [r["loss"] for r in rows], marker, color=colours["sopd"], label=label,
                     alpha=0.8 if marker == "x" else 0.5)
    axes[2].set(title="SOPD: divergence (training)", xlabel="step", yscale="log")
    axes[2].legend(fontsize=7)
    own = [r for r in sopd if r.get("sampled_frac") and r.get("selected_frac") is not None]
    axes[3].plot([r["step"] for r in own], [r["selected_frac"] for r in own], "x", color=colours["sopd"])
    axes[3].set(title="SOPD: tokens selected on its own samples (H > tau)", xlabel="step", ylim=(0, 1))
    teacher = [(r["step"], r["task_accuracy"]) for r in stages.train_rows(runs / "teacher", "eval") if r.get("task_accuracy") is not None]
    if teacher:
        axes[4].plot(*zip(*teacher), marker="o", color="black")
    axes[4].set(title="teacher SFT: Action accuracy (validation)", xlabel="step", ylim=(0, 1))
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def run_cli(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    cfg = QUICK if args.quick else DemoConfig()
    cfg = dataclasses.replace(cfg, seed=args.seed)
    # Absolute, so a stage's cache key (its command line) is the same from any working directory.
    root = (args.out or Path("runs") / ("demo-quick" if args.quick else "demo")).resolve()
    if args.fresh:
        import shutil

        shutil.rmtree(root, ignore_errors=True)
    try:
        summary = run_demo(cfg, root)
    except stages.StageError as e:
        print(f"[demo] error: {e}", file=sys.stderr)
        return 1
    report = write_report(summary, root)
    print()
    print(table(summary["results"]))
    print()
    for line in verdict(summary["results"]):
        _say(line)
    _say(f"report: {report}; figures: {root / 'figures'} (curves.png, confusion-*.png); "
         f"runs and logs: {root / 'runs'}; done in {summary['seconds']} s")
    if args.quick:
        _say("--quick is a smoke test: its models are barely trained, so its numbers mean nothing")
    return 0


def add_cli(groups) -> argparse.ArgumentParser:
    """Register `demo` on the top-level `sopd` subparsers."""
    p = groups.add_parser("demo", help="the end-to-end demo: teacher SFT, SOPD against the served teacher, evaluation",
                          description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                          epilog="exit codes:\n  0  every stage ran; the report is written\n"
                                 "  1  a stage failed (the message names it and its log)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (default runs/demo, or runs/demo-quick)")
    p.add_argument("--dir", dest="out", type=Path, action=DeprecatedAlias, new="--out", metavar="DIR")
    p.add_argument("--quick", action="store_true", help="the same pipeline at smoke-test size (under 3 minutes)")
    p.add_argument("--fresh", action="store_true", help="redo every stage (default: reuse finished ones)")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and every run (default 0)")
    p.set_defaults(func=run_cli)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sopd")
    add_cli(parser.add_subparsers(dest="group", required=True))
    return run_cli(parser.parse_args(["demo", *(argv or [])]))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Training visibility: what a step sums and reports, one JSONL line per step, a tqdm bar, and a
PNG of the curves at the end.

Only rank 0 writes (and reports to the trackers of `--report-to`, `tracking.py`); the other ranks get a logger whose methods do nothing, so the loop calls it
unconditionally. Each line is a flat JSON object with `kind` ("train" or "eval") and `step`.
On resume the file is cut back to the resumed step, so every step appears once even when a
killed run had logged steps past its last checkpoint.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path


@dataclass
class StepTotals:
    """Sums over this rank's micro-batches; all-reduced once per step."""

    loss_sum: float = 0.0  # the whole objective (the SFT anchor's CE alone is sft_sum)
    n_selected: float = 0.0
    weighted_count: float = 0.0  # n_selected + w * the rest: what the "selected" normaliser counts
    n_tokens: float = 0.0
    entropy_sum: float = 0.0
    n_answers: float = 0.0
    n_sampled: float = 0.0  # of n_answers, the student's own samples (the rest: reference answers)
    teacher_ms: float = 0.0  # request latency, summed over requests
    n_requests: float = 0.0
    wait_ms: float = 0.0  # time the student sat idle waiting for the teacher
    rollout_ms: float = 0.0
    sft_sum: float = 0.0  # the SFT anchor: cross entropy summed over reference tokens
    sft_tokens: float = 0.0
    anchor_count: float = 0.0  # sft_weight * sft_tokens: the anchor's share of the normaliser
    rep_sum: float = 0.0  # rollout health, summed over answers (see collapse.py)
    cut_sum: float = 0.0
    nll_sum: float = 0.0  # -log q(y) of the sampled tokens, summed
    parse_sum: float = 0.0  # answers the task parser reads (--answer-format)
    skd_replaced: float = 0.0  # skd: drafted tokens the teacher replaced, drafted tokens, teacher calls
    skd_drafted: float = 0.0
    skd_calls: float = 0.0
    n_stored: float = 0.0  # prompts whose teacher reply came from --teacher-store (n_requests: those asked live)

    gap_sum: float = 0.0  # --rollout-engine vllm: |log q_engine - log q_trainer| summed over sampled tokens
    gap_tokens: float = 0.0

    def as_list(self) -> list[float]:
        return list(vars(self).values())

    def report(self, *, count: float, world_size: int, elapsed_s: float, has_teacher: bool, cpu_s: float) -> dict:
        """The step's metrics from the global (all-reduced) totals; ``count`` is the loss normaliser;
        ``cpu_s``: this rank's process CPU time over the step, every thread's."""
        return {
            "loss": self.loss_sum / count,
            "n_selected": int(self.n_selected),
            "n_tokens": int(self.n_tokens),
            "selected_frac": self.n_selected / max(self.n_tokens, 1.0),
            "teacher_entropy": self.entropy_sum / self.n_tokens if has_teacher and self.n_tokens else None,
            "answer_len": self.n_tokens / max(self.n_answers, 1.0),
            "sampled_frac": self.n_sampled / self.n_answers if self.n_answers else None,
            "teacher_ms": self.teacher_ms / self.n_requests if self.n_requests else None,
            # the step's scorings: asked of the live teacher, or read from the teacher store
            "teacher_live": int(self.n_requests) if has_teacher else None,
            "teacher_stored": int(self.n_stored) if has_teacher else None,
            "teacher_wait_ms": self.wait_ms / world_size if self.n_requests else None,
            "rollout_ms": self.rollout_ms / world_size,
            # the rollouts' on-policy check (an engine with weights of its own: vllm)
            "rollout_logprob_gap": self.gap_sum / self.gap_tokens if self.gap_tokens else None,
            "step_ms": elapsed_s * 1e3,
            "cpu_ms": cpu_s * 1e3,
            "tokens_per_s": self.n_tokens / elapsed_s,
            "sft_loss": self.sft_sum / self.sft_tokens if self.sft_tokens else None,
            "repetition": self.rep_sum / self.n_sampled if self.n_sampled else None,
            "truncated": self.cut_sum / self.n_sampled if self.n_sampled else None,
            "student_nll": self.nll_sum / self.n_tokens if self.nll_sum and self.n_tokens else None,
            "skd_replaced_frac": self.skd_replaced / self.skd_drafted if self.skd_drafted else None,
            "skd_calls_per_answer": self.skd_calls / self.n_answers if self.skd_calls and self.n_answers else None,
        }


# The curves drawn at the end, in this order, when the log has them.
CURVES = (
    ("loss", "loss"),
    ("eval_loss", "held-out divergence"),
    ("selected_frac", "selected-token fraction"),
    ("tau", "tau in use (nats)"),
    ("sft_loss", "SFT anchor (mean CE)"),
    ("repetition", "rollouts: repeated 3-grams"),
    ("task_accuracy", "held-out action accuracy"),
    ("task_macro_f1", "held-out macro-F1"),
    ("teacher_entropy", "mean teacher entropy (nats)"),
    ("teacher_ms", "teacher latency (ms)"),
    ("tokens_per_s", "answer tokens / s"),
    ("lr", "learning rate"),
    ("grad_norm", "gradient norm"),
)


def read_jsonl(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a kill: everything before it is good
    return out


class MetricsLogger:
    def __init__(self, path: str | Path, *, total_steps: int, start_step: int = 0, progress: bool = True,
                 lines: bool = True, trackers=None):
        """progress: a tqdm bar; without one, `lines` prints one plain line per logged row (what a
        pipe, a SLURM log or `sopd demo` wants: no carriage returns). trackers: where each row also
        goes, with the values written here (`tracking.Trackers`; None: the file only)."""
        self.path = Path(path)
        self.total_steps, self.lines, self.trackers = total_steps, lines, trackers
        self.path.parent.mkdir(parents=True, exist_ok=True)
        kept = [r for r in read_jsonl(self.path) if r.get("step", 0) <= start_step] if start_step else []
        with self.path.open("w") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in kept)
        self._fh = self.path.open("a", buffering=1)  # line-buffered: a kill keeps every full line
        self._bar = None
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=total_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True)

    def log(self, record: dict) -> None:
        row = {k: _clean(v) for k, v in record.items()}
        self._fh.write(json.dumps(row) + "\n")
        if self.trackers is not None:
            self.trackers.log(row)
        if self._bar is not None and record.get("kind") == "train":
            # postfix first: update() redraws, so the bar shows this step's numbers, not the last
            extra = {"tau": f"{record['tau']:.3g}"} if record.get("tau") is not None else {}
            self._bar.set_postfix(loss=f"{record['loss']:.4f}", sel=f"{record.get('selected_frac', 1.0):.2f}", **extra, refresh=False)
            self._bar.update(record["step"] - self._bar.n)
        elif self._bar is not None and record.get("kind") == "eval":
            self._bar.write(f"step {record['step']}: eval_loss {record['eval_loss']:.4f}")
        elif self._bar is None and self.lines:
            print(progress_line(record, self.total_steps), flush=True)

    def write(self, text: str) -> None:
        """A message that does not break the progress bar."""
        if self._bar is not None:
            self._bar.write(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._fh.close()
        if self.trackers is not None:
            self.trackers.close()


def progress_line(record: dict, total_steps: int) -> str:
    """One row of metrics.jsonl as a short line: the step and what moved."""
    if record.get("kind") == "eval":
        task = "" if record.get("task_accuracy") is None else (
            f", held-out Action accuracy {record['task_accuracy']:.3f}, macro-F1 {record['task_macro_f1']:.3f},"
            f" unparseable {record['task_unparseable']}/{record['task_n']}")
        loss = "" if record.get("eval_loss") is None else f" eval_loss {record['eval_loss']:.4f}"
        return f"step {record.get('step')}/{total_steps} eval:{loss}{task}"
    parts = [f"step {record.get('step')}/{total_steps}"]
    if record.get("loss") is not None:
        parts.append(f"loss {record['loss']:.4f}")
    if record.get("tau") is not None:
        parts.append(f"selected {record['selected_frac']:.2f}, tau {record['tau']:.3g}")
    if record.get("step_ms") is not None:
        parts.append(f"{record['step_ms'] / 1000:.2f} s/step")
    return ", ".join(parts)


class NullLogger:
    """What ranks other than 0 get."""

    def log(self, record: dict) -> None:
        pass

    def write(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no inf/nan
    return v


def plot_curves(jsonl: str | Path, png: str | Path) -> Path | None:
    """Draw every known curve the log holds, one panel each; None when there is nothing to draw."""
    import matplotlib

    matplotlib.use("Agg")  # no display; must precede pyplot
    import matplotlib.pyplot as plt

    records = read_jsonl(jsonl)
    panels = []
    for key, title in CURVES:
        points = [(r["step"], r[key]) for r in records if r.get(key) is not None]
        if points:
            panels.append((title, points))
    if not panels:
        return None
    cols = min(4, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, (title, points) in zip(axes.flat, panels):
        xs, ys = zip(*points)
        ax.plot(xs, ys, marker="o" if len(xs) < 30 else None, markersize=3)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    # Fixed margins, not tight_layout: that measures every tick label first, a third of the
    # plot's cost, paid at the end of every run (measured; the panels' sizes never change).
    w, h = 4 * cols, 3 * rows  # margins in inches: 0.9 left for tick labels, 0.5 below for "step"
    fig.subplots_adjust(left=0.9 / w, right=1 - 0.2 / w, bottom=0.5 / h, top=1 - 0.3 / h, wspace=0.3, hspace=0.5)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return Path(png)

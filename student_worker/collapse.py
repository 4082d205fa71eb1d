"""The collapse guard: watch the student's own rollouts and say when they start to degenerate.

A selective loss trains only some positions of the student's own samples; the rest are free to
drift, and a small student without a language prior can drift into a degenerate loop
("Action: Action: M: M: ...", "poveoveove...") within a few dozen steps. By then the teacher is
scoring prefixes it has never seen, and the run cannot recover. The guard watches what every
step already has, rollout statistics, against the run's own first steps:

- repetition: the share of an answer's token 3-grams that repeat an earlier 3-gram of it;
- truncation: the share of answers that hit max_new_tokens without EOS;
- student NLL: the mean -log q(y) of the sampled tokens, an estimate of the student's entropy
  (a collapse drives it towards 0). Alone it is no symptom: a student distilled from a confident
  teacher becomes confident too, which is what distillation is for (the demo's SOPD ran 300 healthy
  steps below the band). It counts only beside another symptom;
- parse rate: the share of answers the task parser reads (when a parser is configured).

A step is *unhealthy* when any signal leaves its band around the baseline (the mean of the first
`baseline_steps` steps); the guard warns on the first unhealthy step (each kind of reason at most
once in `quiet_steps` steps) and reports "collapse" once
`patience` steps in a row are unhealthy, so a trainer can stop with a checkpoint before it is
complete.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch


def repetition(tokens: Sequence[int], n: int = 3) -> float:
    """Share of the n-grams of one answer that already occurred earlier in it (0 = none)."""
    grams = [tuple(tokens[i:i + n]) for i in range(len(tokens) - n + 1)]
    if not grams:
        return 0.0
    return 1.0 - len(set(grams)) / len(grams)


@torch.no_grad()
def sampled_nll(logits: torch.Tensor, targets: torch.Tensor, chunk: int = 256) -> torch.Tensor:
    """[N, V] student logits, [N] sampled tokens -> [N] -log softmax(z)[y] in fp32, chunked over
    rows so the real vocabulary never needs a second [N, V] copy."""
    out = []
    for z, y in zip(logits.split(chunk), targets.split(chunk)):
        z = z.float()
        out.append(z.logsumexp(-1) - z.gather(-1, y[:, None]).squeeze(-1))
    return torch.cat(out) if out else logits.new_zeros(0, dtype=torch.float32)


@dataclass
class RolloutStats:
    """One step's rollout statistics (means over the step's answers)."""

    repetition: float
    truncated: float
    nll: float | None = None
    parse_rate: float | None = None

    @classmethod
    def of(cls, answers: Sequence[Sequence[int]], max_new_tokens: int, eos_ids: Sequence[int],
           nll: float | None = None, texts: Sequence[str] | None = None,
           parser: Callable[[str], bool] | None = None) -> RolloutStats:
        """The statistics of one set of answers (see `rollout_sums`)."""
        rep, cut, parsed = rollout_sums(answers, max_new_tokens, eos_ids, texts=texts, parser=parser)
        return cls.from_sums(len(answers), repetition=rep, truncated=cut, nll=nll, parsed=parsed)

    @classmethod
    def from_sums(cls, n_answers: float, *, repetition: float, truncated: float, nll: float | None = None,
                  parsed: float | None = None) -> RolloutStats:
        """The means of `rollout_sums` over ``n_answers`` answers (summed over micro-batches and
        ranks first, as the trainer does)."""
        n = max(1.0, n_answers)
        return cls(repetition=repetition / n, truncated=truncated / n, nll=nll,
                   parse_rate=parsed / n if parsed is not None else None)


def rollout_sums(answers: Sequence[Sequence[int]], max_new_tokens: int, eos_ids: Sequence[int], *,
                 texts: Sequence[str] | None = None,
                 parser: Callable[[str], bool] | None = None) -> tuple[float, float, float | None]:
    """The per-answer rules, summed over ``answers``: (repetition, truncated, parsed).

    truncated: an answer that hit max_new_tokens without ending in EOS; parsed: the ``texts``
    (the answers decoded) that ``parser`` reads, None without a parser.
    """
    eos = set(eos_ids)
    rep = sum(repetition(list(a)) for a in answers)
    cut = sum(len(a) >= max_new_tokens and (not a or a[-1] not in eos) for a in answers)
    parsed = None
    if parser is not None and texts is not None:
        parsed = sum(bool(parser(t)) for t in texts)
    return float(rep), float(cut), parsed


@dataclass
class CollapseGuard:
    """Bands around the run's own baseline; `check(stats)` -> (reasons, collapsed)."""

    baseline_steps: int = 5
    patience: int = 3
    max_repetition_rise: float = 0.25  # absolute rise of the repeated-3-gram share
    max_truncation_rise: float = 0.4
    min_nll_ratio: float = 0.2  # NLL below 0.2x baseline: the student became (near) deterministic
    max_parse_drop: float = 0.3
    quiet_steps: int = 100  # a kind of warning already given is not repeated within this many steps
    history: list[RolloutStats] = field(default_factory=list)
    unhealthy_run: int = 0
    warned: dict[str, int] = field(default_factory=dict)  # kind of reason -> step it was last reported

    def _baseline(self) -> RolloutStats | None:
        if len(self.history) < self.baseline_steps:
            return None
        first = self.history[: self.baseline_steps]

        def mean(name):
            vals = [getattr(s, name) for s in first if getattr(s, name) is not None]
            return sum(vals) / len(vals) if vals else None

        return RolloutStats(mean("repetition"), mean("truncated"), mean("nll"), mean("parse_rate"))

    def check(self, stats: RolloutStats) -> tuple[list[str], bool]:
        """Record one step; returns what is out of band (empty = healthy) and whether the run
        has been unhealthy for `patience` steps in a row."""
        base = self._baseline()
        self.history.append(stats)
        if base is None:
            return [], False
        reasons = []
        if stats.repetition > base.repetition + self.max_repetition_rise:
            reasons.append(f"repeated 3-grams {stats.repetition:.2f} (baseline {base.repetition:.2f})")
        if stats.truncated > base.truncated + self.max_truncation_rise:
            reasons.append(f"answers cut at max_new_tokens {stats.truncated:.2f} (baseline {base.truncated:.2f})")
        if stats.parse_rate is not None and base.parse_rate is not None and stats.parse_rate < base.parse_rate - self.max_parse_drop:
            reasons.append(f"parse rate {stats.parse_rate:.2f} (baseline {base.parse_rate:.2f})")
        if reasons and stats.nll is not None and base.nll is not None and base.nll > 0 and stats.nll < self.min_nll_ratio * base.nll:
            reasons.append(f"student NLL {stats.nll:.3f} (baseline {base.nll:.3f}): sampling became deterministic")
        self.unhealthy_run = self.unhealthy_run + 1 if reasons else 0
        return reasons, self.unhealthy_run >= self.patience

    def to_report(self, reasons: list[str], step: int) -> list[str]:
        """The reasons worth a warning at `step`: those of a kind not reported in the last
        `quiet_steps` steps. A distilled student's own samples can sit just outside a band for
        hundreds of steps (its NLL falls as it takes on a confident teacher's answers), and a
        warning every few steps buries the one that matters."""
        fresh = []
        for reason in reasons:
            kind = re.split(r"\d", reason, maxsplit=1)[0].strip()
            if step - self.warned.get(kind, -self.quiet_steps) >= self.quiet_steps:
                self.warned[kind] = step
                fresh.append(reason)
        return fresh

    def state_dict(self) -> dict:
        return {"history": [vars(s) for s in self.history], "unhealthy_run": self.unhealthy_run, "warned": self.warned}

    def load_state_dict(self, state: dict) -> None:
        self.history = [RolloutStats(**s) for s in state["history"]]
        self.unhealthy_run = int(state["unhealthy_run"])
        self.warned = dict(state.get("warned", {}))  # absent in checkpoints written before it

"""The trainer's objective: the method's divergence on the selected positions, the anchors for what
it leaves out, and the one loss normaliser.

One micro-batch gives one summed loss and its counts; the trainer sums the counts over the step
(all ranks, all micro-batches) and divides the gradients once by `normalizer(...)` of them, so
gradient accumulation and DDP give the step of one process on the whole batch. This module is the
normaliser's only home: the loss functions return sums. Every token counts with its weight:

    loss = (sum_sel D_i + w sum_rest D_i + a sum_ref CE_j) / (n_sel + w n_rest + a n_ref)

- D is the method's divergence (`divergences.distillation_loss`), selection (`selection.py`) by
  the teacher's entropy against tau: a number, or `AutoTau` (the split between template and informative
  positions, an EMA over the previous steps' entropies of every rank, so every rank selects alike
  and a step does not depend on how it is cut into micro-batches);
- w (`unselected_weight`) anchors the positions the mask leaves out; w = 0 is the paper's loss;
- the SFT anchor: cross entropy on the reference answers of the micro-batch's labelled records
  (n_ref tokens), weight a (`sft_weight`): a reference token counts like a selected one at a = 1.
  Unlabelled records add nothing. It rides in the student's one forward (extra rows), so DDP
  sees one backward.

The loss is a weighted mean, so its scale does not jump when the selected fraction changes.
`--normalize tokens` divides by every answer token instead, `sum` not at all; sft (no teacher)
always divides by its answer tokens.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from student_worker import distributed as dist_utils
from student_worker.loss.divergences import DistillationResult, DivergenceConfig, answer_prefix, distillation_loss, sft_loss
from student_worker.loss.methods import METHODS
from student_worker.loss.selection import TAU_RULES
from student_worker.loss.targets import TeacherTargets
from student_worker.loss.tau import AutoTau, split_threshold

NORMALIZE = ("selected", "tokens", "sum")
"""The normaliser's modes (`--normalize`)."""


def normalizer(mode: str, weighted_count: float, n_tokens: float, anchor_count: float = 0.0) -> float:
    """The one loss normaliser: what a step's summed loss (and its gradients) is divided by.

    mode "selected": the weighted count of selected tokens (n_sel + w n_rest); "tokens": every
    answer token; "sum": 1. The SFT anchor's weighted reference tokens (a n_ref) are added to
    either count. Never below 1, so an empty selection gives a 0 loss, not a NaN.
    """
    if mode not in NORMALIZE:
        raise ValueError(f"normalize must be one of {', '.join(NORMALIZE)}, got {mode!r}")
    if mode == "sum":
        return 1.0
    return max(1.0, (weighted_count if mode == "selected" else n_tokens) + anchor_count)


class Objective:
    """The loss of one micro-batch, built once from the config; `state_dict` goes into checkpoints."""

    def __init__(self, cfg):
        """cfg: the run's `config.TrainConfig` (not imported: the config takes its choices from
        this package, and the one-way imports keep it so)."""
        method = METHODS[cfg.method]
        self.div: DivergenceConfig | None = None
        self.auto_tau: AutoTau | None = None
        self.sft_weight = cfg.effective_sft_weight
        self.prefix = cfg.distill_prefix  # the share of each answer the selection may keep
        # sft's one count is its answer tokens, whatever --normalize says
        self.normalize = cfg.normalize if method.needs_teacher else "tokens"
        if method.needs_teacher:
            select = method.select if cfg.selection == "auto" else cfg.selection
            tau = cfg.tau_nats
            self.div = DivergenceConfig.for_method(
                cfg.method, temperature=cfg.temperature, tau=tau if tau is not None else 0.0, rho=cfg.rho, beta=cfg.beta,
                select=select, unselected_weight=cfg.effective_unselected_weight if select != "all" else 0.0,
                reference_divergence=cfg.effective_reference_divergence)
            if select in TAU_RULES and tau is None:
                self.auto_tau = AutoTau()
        self._step_entropies: list[np.ndarray] = []

    @property
    def tau(self) -> float | None:
        """The tau in use (None before the first automatic one, and when nothing selects by tau)."""
        if self.div is None or self.div.select not in TAU_RULES:
            return None
        return self.auto_tau.tau if self.auto_tau is not None else self.div.tau

    def distill(self, logits: torch.Tensor, targets: TeacherTargets, *, train: bool = True,
                lengths: list[int] | None = None, references: list[bool] | None = None) -> DistillationResult:
        """The divergence part. The automatic tau of a step is the EMA of the splits of the steps
        before it (`end_step`), so it does not depend on how the step is cut into micro-batches or
        ranks; the first step, with no history, counts every position (tau = 0). A held-out
        evaluation reads it without moving it (before any step: that batch's own split).
        `references` (one flag per answer, with `lengths`): the answers that are references, not
        the student's samples (`--on-policy-fraction` < 1); every position of those is kept."""
        div, pool = self.div, None
        if div.select == "quantile" or (self.auto_tau is not None and not train and self.auto_tau.tau is None):
            # Every rank's entropies (their order does not matter), so DDP selects as one process.
            pool = torch.from_numpy(np.concatenate(dist_utils.all_gather_object(targets.entropy.float().numpy())))
        if self.auto_tau is not None:
            if train:
                self._step_entropies.append(targets.entropy.float().numpy())
                tau = self.auto_tau.tau if self.auto_tau.tau is not None else 0.0
            else:
                tau = self.auto_tau.tau if self.auto_tau.tau is not None else split_threshold(pool.numpy())
            div = dataclasses.replace(div, tau=float(tau))
        eligible = None
        if self.prefix < 1.0 and lengths is not None:
            eligible = answer_prefix(lengths, self.prefix, logits.device)
        whole = None
        if references is not None and any(references) and (div.select != "all" or div.splits_references):
            whole = torch.cat([torch.full((n,), bool(r), dtype=torch.bool) for n, r in zip(lengths, references)]).to(logits.device)
        return distillation_loss(logits, targets, div, quantile_pool=pool if div.select == "quantile" else None,
                                 eligible=eligible, whole=whole)

    def count(self, weighted_count: float, n_tokens: float, anchor_count: float = 0.0) -> float:
        """This run's normaliser of summed counts (see `normalizer`)."""
        return normalizer(self.normalize, weighted_count, n_tokens, anchor_count)

    def begin_step(self) -> None:
        """Before a step's first micro-batch: forget what an abandoned step collected."""
        self._step_entropies = []

    def end_step(self) -> None:
        """After the step's last micro-batch: move the automatic tau with the whole step's
        entropies (every rank's micro-batches). Collective: every rank calls it."""
        if self.auto_tau is None:
            return
        local = np.concatenate(self._step_entropies) if self._step_entropies else np.zeros(0, np.float32)
        self._step_entropies = []
        everything = np.concatenate(dist_utils.all_gather_object(local))
        if everything.size:
            self.auto_tau.update(everything)

    def anchor(self, logits: torch.Tensor, reference_ids: torch.Tensor) -> tuple[torch.Tensor, float, float, int]:
        """The SFT anchor of a micro-batch's reference rows: ([] a * CE sum, CE sum, a * n_ref, n_ref)."""
        result = sft_loss(logits, reference_ids)
        return (self.sft_weight * result.loss_sum, float(result.loss_sum.detach()),
                self.sft_weight * result.n_tokens, result.n_tokens)

    def state_dict(self) -> dict:
        return {"auto_tau": self.auto_tau.state_dict() if self.auto_tau is not None else None}

    def load_state_dict(self, state: dict | None) -> None:
        if state and state.get("auto_tau") and self.auto_tau is not None:
            self.auto_tau.load_state_dict(state["auto_tau"])

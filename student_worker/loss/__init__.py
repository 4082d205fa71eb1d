"""The loss stack of the student trainer: which method, which positions, which divergence, one sum.

Each seam is one module, read in this order; the next method, selection rule or weighting lands in
the module that owns its part:

- `methods.py`: the method table (`METHODS`): a method's divergence, selection and anchors;
- `targets.py`: the teacher's tempered distributions (`TeacherTargets`) and their k + 1 bins;
- `selection.py`: which positions are trained (`select_tokens` and its rules);
- `tau.py`: the automatic tau (`AutoTau`, `split_threshold`);
- `divergences.py`: the divergences (`DIVERGENCES`), their config, and the chunked, masked sum
  (`distillation_loss`, `sft_loss`): sums and counts, never divided;
- `objective.py`: the trainer's objective (`Objective`), which combines them with the anchors,
  and the one loss normaliser (`normalizer`).

This package imports nothing of rollouts, teachers, checkpoints or the trainer
(tests/test_layering.py): it is tensors in, sums and counts out.
"""

from models.distributions import tempered_logprobs
from student_worker.loss.divergences import (
    DIVERGENCES,
    DistillationResult,
    DivergenceConfig,
    distillation_loss,
    divergence_per_position,
    forward_kl,
    generalized_jsd,
    jsd,
    reverse_kl,
    sft_loss,
)
from student_worker.loss.methods import METHODS, Method
from student_worker.loss.objective import NORMALIZE, Objective, normalizer
from student_worker.loss.selection import SELECTIONS, select_all, select_entropy_above, select_quantile, select_tokens
from student_worker.loss.targets import (
    LOG_FLOOR,
    TeacherTargets,
    renormalize_logprobs,
    tail_logprob_from_topk,
    teacher_bins,
    teacher_entropy,
    topk_bins,
)
from student_worker.loss.tau import AutoTau, split_threshold

__all__ = [
    "DIVERGENCES",
    "LOG_FLOOR",
    "METHODS",
    "NORMALIZE",
    "SELECTIONS",
    "AutoTau",
    "DistillationResult",
    "DivergenceConfig",
    "Method",
    "Objective",
    "TeacherTargets",
    "distillation_loss",
    "divergence_per_position",
    "forward_kl",
    "generalized_jsd",
    "jsd",
    "normalizer",
    "renormalize_logprobs",
    "reverse_kl",
    "select_all",
    "select_entropy_above",
    "select_quantile",
    "select_tokens",
    "sft_loss",
    "split_threshold",
    "tail_logprob_from_topk",
    "teacher_bins",
    "teacher_entropy",
    "tempered_logprobs",
    "topk_bins",
]

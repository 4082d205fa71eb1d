"""The divergences and the chunked, masked distillation loss: sums and counts (pure torch).

Shapes: ``N`` answer positions (all answers of a batch concatenated), ``V`` vocabulary, ``k`` top-k.
Position ``i`` is the distribution that predicts answer token ``i``.

The teacher arrives already tempered, ``log_softmax(z_t / temperature)``, as `targets.TeacherTargets`: the
full ``[N, V]`` log-probs, or top-k ids and log-probs plus the log of the remaining tail mass. The
student's raw logits are tempered here with the same ``temperature`` (the paper's lambda) and upcast to fp32 (fp64 stays fp64,
so gradcheck works). On the top-k form every divergence is computed on ``k + 1`` bins (the k
teacher tokens + one tail bin): a lower bound of the full-vocabulary value (grouping bins never
increases a divergence), exact when the tail is empty.

Entry points (the loss package's `__init__` exports them):

- `distillation_loss(student_logits, targets, config)`: selection (`selection.select_tokens`) ->
  chunked divergence -> the sum and the counts, as a `DistillationResult`. It never divides: the
  one normaliser is `objective.normalizer`, applied once per step over every rank and micro-batch.
- `sft_loss(student_logits, target_ids)`: plain cross entropy with the same result type.
- `divergence_per_position`: the per-token divergence, unchunked (the reference for the chunked
  path); the divergences themselves (`forward_kl`, `reverse_kl`, `generalized_jsd`, `jsd`) and
  their table `DIVERGENCES`: a new divergence is one function and one row there.

Conventions that hold everywhere here:

- Divergence functions take ``(student_logprobs, teacher_logprobs)`` (the torchtune/TRL argument
  order) and return one fp32 value per row; P is the teacher, Q the student.
- Log-probs are floored at ``LOG_FLOOR = -1e4`` nats before use. ``exp(-1e4)`` is exactly 0 in
  fp32 and fp64, so ``0 * log 0 = 0`` comes out without NaN in values or gradients. The one visible
  effect: where the teacher puts exactly zero mass and the student does not, reverse KL is large
  and finite (about ``q * 1e4``) instead of ``+inf``; JSD and forward KL are unaffected.
- The teacher target is renormalised after the upcast, so the fp16 rounding of the wire cannot make
  a divergence negative.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from models.distributions import compute_dtype, tempered_logprobs
from student_worker.loss.methods import METHODS
from student_worker.loss.selection import SELECTIONS, select_tokens, valid_or_all
from student_worker.loss.targets import (
    TeacherTargets,
    entropy_of,
    floor_logprobs,
    renormalize_logprobs,
    teacher_bins,
    topk_bins,
)

DivergenceName = Literal["jsd", "generalized_jsd", "forward_kl", "reverse_kl"]


# --------------------------------------------------------------------------------------------------
# Divergences: (student_logprobs [N, B], teacher_logprobs [N, B]) -> [N], P = teacher, Q = student
# --------------------------------------------------------------------------------------------------


def _kl(logp: Tensor, logq: Tensor) -> Tensor:
    """sum_b p_b (log p_b - log q_b) over the last dim; inputs already floored."""
    return (logp.exp() * (logp - logq)).sum(-1)


def forward_kl(student_logprobs: Tensor, teacher_logprobs: Tensor) -> Tensor:
    """KL(P || Q) = sum_b p_b log(p_b / q_b): mass-covering. [N, B], [N, B] -> [N]."""
    return _kl(floor_logprobs(teacher_logprobs), floor_logprobs(student_logprobs))


def reverse_kl(student_logprobs: Tensor, teacher_logprobs: Tensor) -> Tensor:
    """KL(Q || P) = sum_b q_b log(q_b / p_b): mode-seeking, the OPD objective. [N, B] x2 -> [N]."""
    return _kl(floor_logprobs(student_logprobs), floor_logprobs(teacher_logprobs))


def generalized_jsd(student_logprobs: Tensor, teacher_logprobs: Tensor, beta: float = 0.5) -> Tensor:
    """Generalised JSD of Agarwal et al. (GKD, arXiv 2306.13649 eq. 1). [N, B], [N, B] -> [N].

    JSD(beta) = beta * KL(P || M) + (1 - beta) * KL(Q || M),  M = beta * P + (1 - beta) * Q,
    with P the teacher and Q the student: docs/METHOD.md's formula, and the convention of TRL's
    ``GKDTrainer.generalized_jsd_loss`` (beta weights the teacher, both in the mixture and on
    KL(teacher || M); the mixture is formed in log space).

    Endpoints, as TRL special-cases them: beta = 0 returns forward KL(P || Q) and beta = 1 returns
    reverse KL(Q || P). The formula itself tends to 0 at both ends (M collapses onto Q resp. P);
    forward/reverse KL are the limits of JSD(beta) / beta and JSD(beta) / (1 - beta). So the loss
    scale jumps at the endpoints: JSD(1e-3) is about 1e-3 * KL(P || Q), not KL(P || Q).
    beta = 0.5 is `jsd`. M is computed in log space with logaddexp (no [2, N, B] stack).
    """
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    if beta == 0.0:
        return forward_kl(student_logprobs, teacher_logprobs)
    if beta == 1.0:
        return reverse_kl(student_logprobs, teacher_logprobs)
    lp, lq = floor_logprobs(teacher_logprobs), floor_logprobs(student_logprobs)
    log_m = torch.logaddexp(lp + math.log(beta), lq + math.log1p(-beta))
    return beta * _kl(lp, log_m) + (1.0 - beta) * _kl(lq, log_m)


def jsd(student_logprobs: Tensor, teacher_logprobs: Tensor) -> Tensor:
    """The paper's (temperature) JSD: 1/2 KL(P || M) + 1/2 KL(Q || M), M = (P + Q) / 2. -> [N]."""
    return generalized_jsd(student_logprobs, teacher_logprobs, 0.5)


DIVERGENCES: dict[str, Callable[[Tensor, Tensor, float], Tensor]] = {
    # name -> (student_logprobs [N, B], teacher_logprobs [N, B], beta) -> [N]
    "jsd": lambda s, t, beta: jsd(s, t),
    "generalized_jsd": generalized_jsd,
    "forward_kl": lambda s, t, beta: forward_kl(s, t),
    "reverse_kl": lambda s, t, beta: reverse_kl(s, t),
}


@dataclass(frozen=True)
class DivergenceConfig:
    """How the per-token distillation loss is computed. Validated on construction.

    divergence: "jsd" | "generalized_jsd" | "forward_kl" | "reverse_kl"
    beta: generalized_jsd weight, 0 = forward KL ... 1 = reverse KL (see `generalized_jsd`)
    temperature: lambda, applied to the student logits; must equal the teacher's (checked when
        the targets carry their temperature)
    select: "all" | "entropy" (teacher entropy > tau) | "quantile" (the top rho of the entropies) |
        "entropy_or_disagree" (entropy > tau, or the student's top-1 is not the teacher's)
    tau: entropy threshold in nats, on the tempered teacher distribution
    rho: fraction of valid positions kept by "quantile"
    unselected_weight: w, the weight of the valid positions the selection leaves out. 0 is the
        paper's loss (only selected positions count). With w > 0 the loss is
        (sum_sel D + w sum_rest D) / (n_sel + w n_rest): the rest anchors what the mask leaves
        free, and the normaliser (`objective.normalizer`, fed `weighted_count`) counts it with
        the same weight, so the loss keeps its scale when the selected fraction changes.
    chunk_size: positions per chunk; peak extra memory is a few [chunk_size, V] fp32 tensors.
        None = one pass with ordinary autograd (memory O(N V), but double backward works).
    reference_divergence: the divergence on the positions passed as ``whole`` to
        `distillation_loss` (the reference answers of an on-policy batch); None = ``divergence``
    """

    divergence: DivergenceName = "jsd"
    beta: float = 0.5
    temperature: float = 2.0
    select: str = "entropy"
    tau: float = 1.5
    rho: float = 0.5
    unselected_weight: float = 0.0
    chunk_size: int | None = 256
    reference_divergence: DivergenceName | None = None

    def __post_init__(self) -> None:
        for name in ("divergence", "reference_divergence"):
            value = getattr(self, name)
            if value not in DIVERGENCES and not (name == "reference_divergence" and value is None):
                raise ValueError(f"{name} must be one of {sorted(DIVERGENCES)}, got {value!r}")
        if self.select not in SELECTIONS:
            raise ValueError(f"select must be one of {', '.join(SELECTIONS)}, got {self.select!r}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta}")
        if not (self.temperature > 0.0 and math.isfinite(self.temperature)):
            raise ValueError(f"temperature must be a positive number, got {self.temperature}")
        if not 0.0 <= self.rho <= 1.0:
            raise ValueError(f"rho must be in [0, 1], got {self.rho}")
        if math.isnan(self.tau):
            raise ValueError("tau must be a number (nats), got nan")
        if not 0.0 <= self.unselected_weight <= 1.0:
            raise ValueError(f"unselected_weight must be in [0, 1], got {self.unselected_weight}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 or None, got {self.chunk_size}")

    @property
    def splits_references(self) -> bool:
        """Reference positions (``whole``) get a divergence of their own."""
        return self.reference_divergence not in (None, self.divergence)

    @classmethod
    def for_method(cls, method: str, **overrides: Any) -> DivergenceConfig:
        """The config of a named method (`methods.METHODS`), e.g. ``for_method("gkd", beta=0.9)``."""
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {sorted(METHODS)}")
        row = METHODS[method]
        if not row.needs_teacher:
            raise ValueError(f"{method} has no teacher divergence: use sft_loss(student_logits, target_ids)")
        return cls(**{"divergence": row.divergence, "select": row.select,
                      "reference_divergence": row.reference_divergence, **overrides})


@dataclass
class DistillationResult:
    """What one loss call returns.

    loss_sum: [] sum of the selected per-token values, the rest at weight w (carries the
        gradient): the caller divides once by `objective.normalizer` of the counts, summed over
        every call of the step (ranks, micro-batches)
    n_selected / n_tokens: selected / valid positions in this call
    weighted_count: n_selected + w * (n_tokens - n_selected), what the "selected" normaliser
        counts (w = ``unselected_weight``; equal to n_selected when w = 0)
    mean_teacher_entropy: over valid positions, None when the entropy is unknown
    mask: [N] bool, the selected positions
    per_token: [N] detached per-token values (fp32; fp64 for fp64 logits, unweighted), 0 where not
        computed (unselected positions when w = 0, padding)
    """

    loss_sum: Tensor
    n_selected: int
    n_tokens: int
    mean_teacher_entropy: float | None
    mask: Tensor
    per_token: Tensor
    weighted_count: float = 0.0

    def __post_init__(self) -> None:
        if not self.weighted_count:
            self.weighted_count = float(self.n_selected)


# --------------------------------------------------------------------------------------------------
# Per-position divergence and the chunked row-sum
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _RowFn:
    """The per-row divergence: (z [n, V] raw student logits, *teacher tensors at those rows) -> [n]."""

    divergence: str
    beta: float
    temperature: float

    def __call__(self, z: Tensor, *teacher: Tensor) -> Tensor:
        student = tempered_logprobs(z, self.temperature)
        if len(teacher) == 3:  # top-k form: (ids, logprobs, tail)
            ids, topk_lp, tail = teacher
            student, target = topk_bins(student, ids), teacher_bins(topk_lp, tail, student.dtype)
        else:
            target = renormalize_logprobs(teacher[0], student.dtype)
        return DIVERGENCES[self.divergence](student, target, self.beta)


def divergence_per_position(student_logits: Tensor, targets: TeacherTargets, config: DivergenceConfig) -> Tensor:
    """[N, V] raw student logits + targets -> [N] fp32 divergence at every position, unchunked.

    Ordinary autograd over the whole batch: the reference for the chunked path, and fine for small V.
    """
    return _RowFn(config.divergence, config.beta, config.temperature)(student_logits, *targets.tensors())


def _chunk_loop(
    logits: Tensor,
    rows: Tensor,
    chunk_size: int,
    row_fn: Callable[..., Tensor],
    row_args: tuple[Tensor, ...],
    grad: Tensor | None,
) -> Tensor:
    """row_fn over ``rows`` a chunk at a time -> values [N] (0 outside ``rows``), no graph kept.

    With ``grad`` [N, V] given, each chunk's gradient of sum(values) is written into it as well.
    """
    values = torch.zeros(logits.shape[0], dtype=compute_dtype(logits.dtype), device=logits.device)
    # a contiguous selection (e.g. select="all") is read through views, not [chunk, V] copies
    first = int(rows[0]) if rows.numel() else 0
    contiguous = int(rows[-1]) - first + 1 == rows.numel() if rows.numel() else True
    for lo in range(0, rows.numel(), chunk_size):
        chunk = rows[lo : lo + chunk_size]
        if contiguous:
            z = logits.detach()[first + lo : first + lo + chunk.numel()]
            args = [a[first + lo : first + lo + chunk.numel()] for a in row_args]
        else:
            z = logits.detach().index_select(0, chunk)
            args = [a.index_select(0, chunk) for a in row_args]
        if grad is None:
            with torch.no_grad():
                v = row_fn(z, *args)
        else:
            with torch.enable_grad():
                z.requires_grad_(True)
                v = row_fn(z, *args)
                (g,) = torch.autograd.grad(v.sum(), z)
            grad.index_copy_(0, chunk, g)
        values.index_copy_(0, chunk, v.detach())
        del z, v  # free this chunk's graph before the next one
    return values


class _ChunkedRowSum(torch.autograd.Function):
    """sum over ``rows`` of row_fn(logits[rows]), a chunk of rows at a time.

    The gradient of each chunk is computed in the forward pass (a local forward + backward) and
    written into one [N, V] buffer in the logits' dtype: that buffer *is* the logits' gradient, so
    no [chunk, V] fp32 intermediate outlives its chunk and nothing is recomputed. backward scales the
    buffer in place by the incoming scalar and hands it over, so the graph can be backpropagated
    once (retain_graph cannot reuse it; use chunk_size=None for that).
    """

    @staticmethod
    def forward(ctx, logits: Tensor, rows: Tensor, chunk_size: int, row_fn: Callable[..., Tensor], *row_args: Tensor):
        ctx.n_args = len(row_args)
        ctx.grad = torch.zeros_like(logits)
        values = _chunk_loop(logits, rows, chunk_size, row_fn, row_args, ctx.grad)
        ctx.mark_non_differentiable(values)
        return values.sum(), values

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_sum: Tensor, _grad_values: Tensor):
        grad = ctx.grad
        if grad is None:
            raise RuntimeError(
                "the chunked distillation loss can be backpropagated once; recompute it, or set "
                "chunk_size=None for ordinary autograd (retain_graph, double backward)"
            )
        ctx.grad = None
        grad.mul_(grad_sum)  # in place (0-dim fp32 scale, no bf16 rounding of it): now the logits' gradient
        return (grad, None, None, None) + (None,) * ctx.n_args


def _row_sum(
    row_fn: Callable[..., Tensor], logits: Tensor, rows: Tensor, row_args: tuple[Tensor, ...], chunk_size: int | None
) -> tuple[Tensor, Tensor]:
    """-> (loss_sum [], per_token [N] detached, 0 outside ``rows``)."""
    if chunk_size is not None:
        if torch.is_grad_enabled() and logits.requires_grad:
            return _ChunkedRowSum.apply(logits, rows, chunk_size, row_fn, *row_args)
        values = _chunk_loop(logits, rows, chunk_size, row_fn, row_args, grad=None)  # eval: no gradient work
        return values.sum(), values
    n = logits.shape[0]
    if rows.numel() != n:  # the index_select copy is skipped when every row is used
        logits = logits.index_select(0, rows)
        row_args = tuple(a.index_select(0, rows) for a in row_args)
    v = row_fn(logits, *row_args)
    per_token = torch.zeros(n, dtype=v.dtype, device=v.device).index_copy_(0, rows, v.detach())
    return v.sum(), per_token


# --------------------------------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------------------------------


def distillation_loss(
    student_logits: Tensor,
    targets: TeacherTargets,
    config: DivergenceConfig | None = None,
    *,
    valid: Tensor | None = None,
    quantile_pool: Tensor | None = None,
    eligible: Tensor | None = None,
    whole: Tensor | None = None,
    **overrides: Any,
) -> DistillationResult:
    """The masked distillation loss of one batch: its sum and its counts (`DistillationResult`).

    student_logits [N, V] raw (any float dtype; tempered by ``config.temperature`` and upcast here),
    targets: the teacher at the same N positions, valid [N] bool (False = padding, never counted).
    quantile_pool [M]: for select="quantile", the entropies its fraction is taken over (the trainer
    passes every rank's, so the fraction is of the global batch); default this batch's own.
    eligible [N] bool: the positions the selection may keep (`answer_prefix`); the others count
    like unselected ones, at ``unselected_weight``. whole [N] bool: positions kept whatever the
    selection says (the reference answers of an on-policy batch: every token of a chosen answer is
    the knowledge; the mask is for the student's own samples), under ``config.reference_divergence``
    when it is set. ``overrides`` replace config fields:
    ``distillation_loss(logits, targets, tau=2.0)``.

    1. select positions (on the teacher only, so unselected rows are never computed);
    2. per-token divergence of the selected rows, ``config.chunk_size`` rows at a time;
    3. loss_sum and the counts (the caller divides once, by `objective.normalizer`).
    """
    config = dataclasses.replace(config or DivergenceConfig(), **overrides)
    n, vocab = student_logits.shape
    if targets.num_positions != n:
        raise ValueError(f"targets cover {targets.num_positions} positions but the logits have {n}")
    if targets.temperature is not None and not math.isclose(targets.temperature, config.temperature, rel_tol=1e-6):
        raise ValueError(
            f"the teacher tempered at {targets.temperature} but the loss at temperature={config.temperature}: "
            "request the same temperature from the teacher, or set the loss's to it"
        )
    if targets.is_topk:
        if n and int(targets.topk_ids.max()) >= vocab:
            raise ValueError(f"topk_ids reach {int(targets.topk_ids.max())} but the student vocabulary has {vocab}")
    elif targets.logprobs.shape[1] != vocab:
        raise ValueError(f"teacher logprobs have V={targets.logprobs.shape[1]} but the student has V={vocab}")
    targets = targets.to(student_logits.device)
    valid = valid_or_all(valid, n, student_logits.device)

    # 1. selection
    entropy = entropy_of(targets, config.chunk_size)
    disagree = None
    if config.select == "entropy_or_disagree":
        disagree = student_logits.detach().argmax(-1) != targets.top1()
    mask = select_tokens(config.select, valid, entropy, tau=config.tau, rho=config.rho, quantile_pool=quantile_pool,
                         disagree=disagree)
    if eligible is not None:
        mask = mask & eligible.to(mask.device, torch.bool)
    if whole is not None:
        mask = mask | (whole.to(mask.device, torch.bool) & valid)
    reference = None
    if whole is not None and config.splits_references:
        reference = whole.to(mask.device, torch.bool) & valid
    rows = (mask & ~reference if reference is not None else mask).nonzero().squeeze(1)  # host sync: the chunk loop needs the count

    # 2. divergences
    row_fn = _RowFn(config.divergence, config.beta, config.temperature)
    loss_sum, per_token = _row_sum(row_fn, student_logits, rows, targets.tensors(), config.chunk_size)
    n_selected, n_tokens = int(mask.sum()), int(valid.sum())
    if reference is not None:
        ref_rows = reference.nonzero().squeeze(1)
        if ref_rows.numel():
            ref_fn = _RowFn(config.reference_divergence, config.beta, config.temperature)
            ref_sum, ref_tokens = _row_sum(ref_fn, student_logits, ref_rows, targets.tensors(), config.chunk_size)
            loss_sum, per_token = loss_sum + ref_sum, per_token + ref_tokens
    weighted = float(n_selected)
    if config.unselected_weight > 0:
        # 2b. the anchor: the positions the mask leaves out, at weight w
        rest = (valid & ~mask).nonzero().squeeze(1)
        if rest.numel():
            rest_sum, rest_tokens = _row_sum(row_fn, student_logits, rest, targets.tensors(), config.chunk_size)
            loss_sum = loss_sum + config.unselected_weight * rest_sum
            per_token = per_token + rest_tokens
        weighted += config.unselected_weight * int(rest.numel())

    # 3. the report (no division here)
    mean_entropy = None
    if entropy is not None and n_tokens:
        mean_entropy = float(entropy[valid].to(compute_dtype(entropy.dtype)).mean())
    return DistillationResult(
        loss_sum=loss_sum,
        n_selected=n_selected,
        n_tokens=n_tokens,
        mean_teacher_entropy=mean_entropy,
        mask=mask,
        per_token=per_token,
        weighted_count=weighted,
    )


def _cross_entropy_rows(z: Tensor, target_ids: Tensor) -> Tensor:
    return F.cross_entropy(z.to(compute_dtype(z.dtype)), target_ids.long(), reduction="none")


def sft_loss(
    student_logits: Tensor,
    target_ids: Tensor,
    *,
    valid: Tensor | None = None,
    chunk_size: int | None = 256,
) -> DistillationResult:
    """Cross entropy (temperature 1) against ``target_ids`` [N]: its sum over valid tokens.

    student_logits [N, V]; negative ids (e.g. -100) count as padding. Same chunking as the
    distillation loss; n_selected == n_tokens and mean_teacher_entropy is None.
    """
    n = student_logits.shape[0]
    if tuple(target_ids.shape) != (n,):
        raise ValueError(f"target_ids must be [N] = [{n}], got shape {tuple(target_ids.shape)}")
    target_ids = target_ids.to(student_logits.device)
    mask = valid_or_all(valid, n, student_logits.device) & (target_ids >= 0)
    rows = mask.nonzero().squeeze(1)
    safe_ids = target_ids.clamp(min=0)
    loss_sum, per_token = _row_sum(_cross_entropy_rows, student_logits, rows, (safe_ids,), chunk_size)
    n_tokens = int(rows.numel())
    return DistillationResult(loss_sum=loss_sum, n_selected=n_tokens, n_tokens=n_tokens, mean_teacher_entropy=None,
                              mask=mask, per_token=per_token)


def answer_prefix(lengths: list[int], share: float, device: torch.device | str | None = None) -> Tensor:
    """[sum(lengths)] bool: the first ceil(share * L) positions of each answer of length L.

    Supervision late in a weak student's own answer is the least reliable (its prefix has left
    what the teacher knows), and on the navigation task the teacher's knowledge sits in the first
    part (Perception): the rest is read off the text before it (docs/RESULTS.md, the diagnosis)."""
    return torch.cat([torch.arange(n, device=device) < math.ceil(share * n - 1e-9) for n in lengths]) if lengths \
        else torch.zeros(0, dtype=torch.bool, device=device)

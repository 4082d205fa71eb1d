"""The teacher's side of the loss: its targets and their k + 1 bins.

Shapes: ``N`` answer positions (all answers of a batch concatenated), ``V`` vocabulary, ``k`` top-k.

- `TeacherTargets`: the tempered teacher distributions at the N positions (full or top-k form),
  built from the teacher's replies by `TeacherTargets.from_replies`;
- the bins: `topk_bins` (student log-probs on the teacher's k + 1 bins), `teacher_bins`,
  `renormalize_logprobs`, `teacher_entropy`, `entropy_of`.

Which positions are trained is `selection.py`.

Log-probs are floored at ``LOG_FLOOR = -1e4`` nats before use: ``exp(-1e4)`` is exactly 0 in fp32
and fp64, so ``0 * log 0 = 0`` comes out without NaN in values or gradients.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from models import distributions
from models.distributions import compute_dtype

LOG_FLOOR = -1.0e4
"""Log-probs below this are treated as zero mass (exp(-1e4) == 0 in fp32 and fp64)."""


def floor_logprobs(logp: Tensor) -> Tensor:
    return logp.clamp(min=LOG_FLOOR)


def _log1mexp(x: Tensor) -> Tensor:
    """log(1 - exp(x)) for x <= 0, accurate at both ends (Maechler 2012); -inf at x == 0."""
    x = x.clamp(max=0.0)
    return torch.where(x > -math.log(2.0), torch.log(-torch.expm1(x)), torch.log1p(-torch.exp(x)))


# --------------------------------------------------------------------------------------------------
# Teacher targets
# --------------------------------------------------------------------------------------------------


@dataclass
class TeacherTargets:
    """The teacher's tempered distributions at the N answer positions, in one of two forms.

    Full form: ``logprobs`` [N, V] = log_softmax(z_t / temperature).
    Top-k form: ``topk_ids`` [N, k] (int32/int64, unique per row: checked), ``topk_logprobs`` [N, k]
    (any float dtype, fp16 on the wire) and ``tail_logprob`` [N] = log(1 - sum exp(topk_logprobs)),
    -inf when the tail is empty; computed from ``topk_logprobs`` when left out (less accurate after
    fp16 rounding).

    Either form may carry ``entropy`` [N] (the exact full-vocabulary tempered entropy, needed by the
    entropy selections on the top-k form), ``sampled_logprob`` [N] (the tempered teacher log-prob of
    the token the student sampled) and ``temperature`` (checked against the loss's ``temperature``).
    Tensors are detached (a target is a constant of the loss) and keep the dtype they arrive in; the
    loss upcasts chunk by chunk.
    """

    logprobs: Tensor | None = None
    topk_ids: Tensor | None = None
    topk_logprobs: Tensor | None = None
    tail_logprob: Tensor | None = None
    entropy: Tensor | None = None
    sampled_logprob: Tensor | None = None
    temperature: float | None = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                setattr(self, f.name, value.detach())
        has_full = self.logprobs is not None
        has_topk = self.topk_ids is not None or self.topk_logprobs is not None
        if has_full == has_topk:
            raise ValueError(
                "TeacherTargets needs exactly one form: `logprobs` [N, V], or `topk_ids` + "
                "`topk_logprobs` [N, k] (+ `tail_logprob` [N])"
            )
        if has_full:
            if self.logprobs.dim() != 2:
                raise ValueError(f"logprobs must be [N, V], got shape {tuple(self.logprobs.shape)}")
            n = self.logprobs.shape[0]
        else:
            if self.topk_ids is None or self.topk_logprobs is None:
                raise ValueError("the top-k form needs both `topk_ids` and `topk_logprobs`")
            if self.topk_ids.dim() != 2 or self.topk_ids.shape != self.topk_logprobs.shape:
                raise ValueError(
                    f"topk_ids {tuple(self.topk_ids.shape)} and topk_logprobs "
                    f"{tuple(self.topk_logprobs.shape)} must both be [N, k]"
                )
            if self.topk_ids.dtype not in (torch.int32, torch.int64):
                raise ValueError(f"topk_ids must be int32 or int64, got {self.topk_ids.dtype}")
            _check_unique_rows(self.topk_ids)
            n = self.topk_ids.shape[0]
            if self.tail_logprob is None:
                self.tail_logprob = tail_logprob_from_topk(self.topk_logprobs)
        for name in ("tail_logprob", "entropy", "sampled_logprob"):
            value = getattr(self, name)
            if value is not None and tuple(value.shape) != (n,):
                raise ValueError(f"{name} must be [N] = [{n}], got shape {tuple(value.shape)}")

    @classmethod
    def from_replies(cls, replies: Sequence, *, full: bool) -> TeacherTargets:
        """The teacher's `ScoreReply`s of one batch, concatenated in answer order: the full form
        when ``full`` (the replies carry `full_logprobs`), else the top-k form."""
        def cat(name: str) -> Tensor:
            return torch.from_numpy(np.concatenate([getattr(r, name) for r in replies]))

        common = dict(entropy=cat("entropy"), sampled_logprob=cat("sampled_logprob"), temperature=replies[0].temperature)
        if full:
            return cls(logprobs=cat("full_logprobs"), **common)
        return cls(topk_ids=cat("topk_ids"), topk_logprobs=cat("topk_logprobs"), tail_logprob=cat("tail_logprob"), **common)

    @property
    def is_topk(self) -> bool:
        return self.logprobs is None

    @property
    def num_positions(self) -> int:
        return (self.logprobs if self.logprobs is not None else self.topk_ids).shape[0]

    def tensors(self) -> tuple[Tensor, ...]:
        """The per-position tensors the divergence reads: (logprobs,) or (ids, logprobs, tail)."""
        if self.is_topk:
            return (self.topk_ids, self.topk_logprobs, self.tail_logprob)
        return (self.logprobs,)

    def to(self, device: torch.device | str, *, non_blocking: bool = False) -> TeacherTargets:
        """A copy with every tensor on ``device`` (dtypes kept: fp16 stays fp16 until the loss)."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def top1(self) -> Tensor:
        """[N] the teacher's most probable token at each position."""
        if self.is_topk:
            return self.topk_ids.gather(1, self.topk_logprobs.float().argmax(1, keepdim=True))[:, 0].long()
        return self.logprobs.argmax(1)

    def index_select(self, rows: Tensor) -> TeacherTargets:
        """The targets at positions ``rows`` [n] (int64)."""
        return self._map(lambda t: t.index_select(0, rows))

    def _map(self, fn: Callable[[Tensor], Tensor]) -> TeacherTargets:
        # A row-wise copy keeps what __post_init__ checked, so the checks (a sort of the top-k
        # ids) are not run again on every move to the device.
        out = copy.copy(self)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                setattr(out, f.name, fn(value))
        return out


def _check_unique_rows(topk_ids: Tensor) -> None:
    """A repeated id would count its token's mass twice in the k + 1 bins (and leave one bin empty)."""
    if topk_ids.shape[1] < 2:
        return
    ordered = topk_ids.sort(dim=-1).values
    repeats = ordered[:, 1:] == ordered[:, :-1]
    if bool(repeats.any()):  # host sync, once per batch: [N, k] comparisons are cheap next to the loss
        row, col = (int(v) for v in repeats.nonzero()[0])
        raise ValueError(
            f"topk_ids row {row} names token {int(ordered[row, col])} twice: a top-k row must hold k different ids"
        )


def tail_logprob_from_topk(topk_logprobs: Tensor) -> Tensor:
    """[N, k] -> [N] fp32: log(1 - sum_j exp(topk_logprobs_j)), -inf when the top-k hold all mass."""
    lse = topk_logprobs.to(compute_dtype(topk_logprobs.dtype)).logsumexp(-1)
    return _log1mexp(lse)


# --------------------------------------------------------------------------------------------------
# Bins
# --------------------------------------------------------------------------------------------------


def renormalize_logprobs(logprobs: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """[..., B] log-probs (any dtype, -inf allowed) -> floored and renormalised in ``dtype``.

    Wire rounding (fp16) leaves the mass off by ~1e-3; renormalising makes every divergence >= 0.
    """
    x = floor_logprobs(logprobs.to(dtype))
    return x - x.logsumexp(-1, keepdim=True)


def topk_bins(student_logprobs: Tensor, topk_ids: Tensor) -> Tensor:
    """Student log-probs on the teacher's k + 1 bins.

    student_logprobs [N, V] tempered log-probs, topk_ids [N, k] unique per row -> [N, k + 1]:
    the log-probs gathered at ``topk_ids`` and, last, the tail log(sum_{j not in top-k} q_j).
    The tail is a logsumexp over the non-top-k entries (not log(1 - sum): that loses all precision
    when the top-k hold almost all mass); it is -inf when k = V. The -inf row's NaN gradient lands
    only on masked entries, which masked_fill's backward sets to 0.
    """
    ids = topk_ids.long()
    gathered = student_logprobs.gather(-1, ids)
    in_topk = torch.zeros_like(student_logprobs, dtype=torch.bool).scatter_(-1, ids, True)
    tail = student_logprobs.masked_fill(in_topk, float("-inf")).logsumexp(-1, keepdim=True)
    return torch.cat([gathered, tail], dim=-1)


def teacher_bins(topk_logprobs: Tensor, tail_logprob: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """[N, k] top-k log-probs + [N] tail -> [N, k + 1] renormalised teacher log-probs in ``dtype``."""
    bins = torch.cat([topk_logprobs.to(dtype), tail_logprob.to(dtype).unsqueeze(-1)], dim=-1)
    return renormalize_logprobs(bins, dtype)


def teacher_entropy(logprobs: Tensor, *, chunk_size: int | None = None) -> Tensor:
    """[N, B] teacher log-probs -> [N] entropy -sum p log p in fp32 (no grad; chunked over rows)."""
    dtype = compute_dtype(logprobs.dtype)
    with torch.no_grad():
        parts = []
        for block in logprobs.split(chunk_size or max(1, logprobs.shape[0]), dim=0):
            lp = renormalize_logprobs(block, dtype)
            parts.append(distributions.entropy(lp))
        return torch.cat(parts) if parts else logprobs.new_zeros(0, dtype=dtype)


def entropy_of(targets: TeacherTargets, chunk_size: int | None = None) -> Tensor | None:
    """The teacher entropy [N]: as sent, else computed from full logprobs, else None."""
    if targets.entropy is not None:
        return targets.entropy
    if targets.logprobs is not None:
        return teacher_entropy(targets.logprobs, chunk_size=chunk_size)
    return None

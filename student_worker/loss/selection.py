"""Which positions are trained: each rule returns an [N] bool mask that is False on padding.

- `select_all`: every valid position (opd, kd, the ablations);
- `select_entropy_above`: the SOPD mask, teacher entropy strictly above tau;
- `select_quantile`: the top rho of the teacher's entropies, ties kept;
- `select_entropy_or_disagree`: the SOPD mask, plus the positions where the student's top-1 is
  not the teacher's: where the teacher is sure and the student is wrong, which the entropy mask
  alone leaves out (and where a student trained from scratch still has the most to learn);
- `select_tokens`: the dispatch on a rule's name, what the loss calls. A new rule is one function
  here and one branch of `select_tokens` (and its name in `SELECTIONS`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

SELECTIONS = ("all", "entropy", "quantile", "entropy_or_disagree")
"""The rules `select_tokens` knows (config.py adds "auto": the method's own)."""
TAU_RULES = ("entropy", "entropy_or_disagree")
"""The rules that read tau (and so the automatic one, when tau is auto)."""


def select_tokens(rule: str, valid: Tensor, entropy: Tensor | None, *, tau: float, rho: float,
                  quantile_pool: Tensor | None = None, disagree: Tensor | None = None) -> Tensor:
    """Dispatch on ``rule`` (one of `SELECTIONS`): valid [N] bool, entropy [N] or None -> [N] bool.

    tau: the "entropy" threshold (nats); rho: the "quantile" fraction; quantile_pool: for
    "quantile", the entropies the fraction is taken over (see `select_quantile`); disagree [N]
    bool: for "entropy_or_disagree", where the two models' top-1 tokens differ.
    """
    if rule == "all":
        return select_all(valid.shape[0], valid)
    if entropy is None:
        raise ValueError(
            f"select={rule!r} needs the teacher entropy: ask the teacher for it "
            "(TeacherTargets.entropy) or send full logprobs; or use select='all'"
        )
    if rule == "entropy":
        return select_entropy_above(entropy, tau, valid)
    if rule == "quantile":
        return select_quantile(entropy, rho, valid, pool=quantile_pool)
    if rule == "entropy_or_disagree":
        if disagree is None:
            raise ValueError("select='entropy_or_disagree' needs where the top-1 tokens differ (disagree=)")
        return select_entropy_or_disagree(entropy, tau, disagree, valid)
    raise ValueError(f"select must be one of {', '.join(SELECTIONS)}, got {rule!r}")


def valid_or_all(valid: Tensor | None, n: int, device: torch.device) -> Tensor:
    """``valid`` [N] as bool on ``device``, or all True when None."""
    if valid is None:
        return torch.ones(n, dtype=torch.bool, device=device)
    if tuple(valid.shape) != (n,):
        raise ValueError(f"valid must be [N] = [{n}], got shape {tuple(valid.shape)}")
    return valid.to(device=device, dtype=torch.bool)


def select_all(num_positions: int, valid: Tensor | None = None, *, device: torch.device | str | None = None) -> Tensor:
    """Every valid position. -> [N] bool."""
    if valid is not None:
        return valid_or_all(valid, num_positions, valid.device)
    return torch.ones(num_positions, dtype=torch.bool, device=device)


def select_entropy_above(entropy: Tensor, tau: float, valid: Tensor | None = None) -> Tensor:
    """The SOPD mask: valid positions whose teacher entropy is strictly above ``tau``. [N] -> [N] bool."""
    return (entropy > tau) & valid_or_all(valid, entropy.shape[0], entropy.device)


def quantile_threshold(entropy: Tensor, rho: float) -> float:
    """The entropy of the ceil(rho * n)-th highest of ``entropy`` [n]; +inf when that count is 0."""
    count = min(entropy.numel(), math.ceil(rho * entropy.numel() - 1e-9)) if rho > 0 else 0
    if count == 0:
        return math.inf
    return float(entropy.float().topk(count).values[-1])


def select_quantile(entropy: Tensor, rho: float, valid: Tensor | None = None, *, pool: Tensor | None = None) -> Tensor:
    """The top ``rho`` of the teacher's entropies: valid positions whose entropy is at least the
    ceil(rho * n)-th highest of ``pool``. [N] -> [N] bool.

    pool [M]: the entropies the fraction is taken over; default this call's valid positions. The
    trainer passes every rank's positions of the global micro-batch, so each rank gets its share of
    the one-process mask. An adaptive threshold that does not depend on vocabulary size or
    temperature; at least one position is kept when rho > 0 and any is valid.

    Ties at the threshold are all kept (so a little more than rho may be selected): the mask then
    depends only on the values, not on the order of positions, which differs between one process
    and several ranks.
    """
    keep = valid_or_all(valid, entropy.shape[0], entropy.device)
    if pool is None:
        pool = entropy[keep]
    threshold = quantile_threshold(pool, rho)
    return (entropy.float() >= threshold) & keep


def select_entropy_or_disagree(entropy: Tensor, tau: float, disagree: Tensor, valid: Tensor | None = None) -> Tensor:
    """The SOPD mask or a disagreement: teacher entropy > ``tau``, or ``disagree`` [N] bool (the
    student's top-1 token is not the teacher's). [N] -> [N] bool."""
    return ((entropy > tau) | disagree.to(entropy.device, torch.bool)) & valid_or_all(valid, entropy.shape[0], entropy.device)

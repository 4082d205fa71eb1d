"""Tempered distributions: the one definition of log_softmax(z / T) and its entropy.

The teacher's reply, the student's divergences and the tiny presets' calibration all read the same
two numbers per position, so they are computed here once. Both are fp32 (fp64 is kept), whatever
the logits' dtype, and safe at -inf logits (masked or suppressed vocabulary rows): an entry with
zero probability contributes 0 to the entropy, not 0 * -inf = NaN.
"""

from __future__ import annotations

import torch
from torch import Tensor


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """fp32 for bf16/fp16/fp32 inputs; fp64 stays fp64."""
    return torch.promote_types(dtype, torch.float32)


def tempered_logprobs(logits: Tensor, temperature: float) -> Tensor:
    """[..., V] raw logits (any float dtype) -> [..., V] log_softmax(z / T) in fp32 (fp64 kept)."""
    z = logits.to(compute_dtype(logits.dtype))
    return torch.log_softmax(z / temperature, dim=-1)


def entropy(logprobs: Tensor) -> Tensor:
    """[..., V] normalised log-probs -> [...] entropy -sum p log p (nats), 0 where p = 0."""
    p = logprobs.exp()
    return -(p * logprobs.masked_fill(p == 0, 0.0)).sum(-1)


def tempered_entropy(logits: Tensor, temperature: float) -> Tensor:
    """[..., V] raw logits -> [...] entropy of softmax(z / T), fp32."""
    return entropy(tempered_logprobs(logits, temperature))

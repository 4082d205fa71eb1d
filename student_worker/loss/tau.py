"""The automatic tau: where the teacher's entropies split into template tokens and informative ones.

A fixed tau only means something in the regime it was tuned in: the paper's 1.5 nats suits an 8B
teacher over 151,936 tokens at lambda 2, while a confident small teacher puts every template token
below 0.07 nats and its few informative tokens (the word that needs the picture) at 0.2-0.8. What
carries over between regimes is the *shape*: a large group of near-deterministic positions and a
small group where the teacher spreads its mass.

The split is Otsu's threshold (the one that maximises the between-group variance) on sqrt(H).
The scale matters, measured on a served tiny teacher scoring a warm student's samples (entropies
from 1e-24 to 0.8 nats, 3.5% informative):
- log(H): the template group spans twenty decades, so any split lands inside it (a mixture fit
  there selected 22-35% of the positions, and the run collapsed);
- H: works on that batch (3.0% selected) but on wider template groups misses ~10% of the
  informative positions;
- sqrt(H): 3.4% selected on that batch, and on synthetic mixtures with 1-60% informative
  positions it keeps >= 99% of them and <= 0.2% of the template ones.
Otsu needs no parameter in nats; on a batch with one mode it still splits inside its spread
(the more uncertain part), never selecting nothing or everything.

Per-batch splits are noisy (a micro-batch may hold a dozen informative positions), so the tau in
use is an exponential moving average of the splits, in log space, and it is part of the checkpoint
(`state_dict`), so a resumed run selects the very same tokens.
"""

from __future__ import annotations

import math

import numpy as np

TINY = 1e-12  # nats: the floor of a tau kept in log space


def split_threshold(entropy: np.ndarray, bins: int = 256) -> float:
    """[N] entropies (nats) -> tau (nats): Otsu's split of sqrt(H); select H > tau.

    With fewer than two distinct values there is nothing to split: tau is the largest entropy
    (nothing selected).
    """
    x = np.sqrt(np.clip(np.asarray(entropy, dtype=np.float64).ravel(), 0.0, None))
    if x.size < 2 or np.ptp(x) < 1e-12:
        return float(x.max() ** 2) if x.size else 0.0
    hist, edges = np.histogram(x, bins=bins)
    centers = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(hist)  # positions at or below each bin
    w1 = x.size - w0
    m0 = np.cumsum(hist * centers)
    between = w0 * w1 * (m0 / np.maximum(w0, 1) - (m0[-1] - m0) / np.maximum(w1, 1)) ** 2
    between[w1 == 0] = -1.0
    # Across an empty gap between the groups the variance is flat: take the gap's middle, so
    # positions just above the lower group's largest value are not selected by the next batch.
    best = np.flatnonzero(between >= between.max() * (1 - 1e-12))
    return float(edges[int(best[len(best) // 2]) + 1] ** 2)


class AutoTau:
    """tau = EMA (in log space) of the per-micro-batch split of the teacher's entropies.

    `update(entropy)` takes the global micro-batch's entropies (every rank's: all ranks must select
    with the same tau) and returns the tau for that micro-batch.
    """

    def __init__(self, momentum: float = 0.9):
        if not 0 <= momentum < 1:
            raise ValueError(f"momentum must be in [0, 1), got {momentum}")
        self.momentum = momentum
        self.log_tau: float | None = None

    @property
    def tau(self) -> float | None:
        return None if self.log_tau is None else math.exp(self.log_tau)

    def update(self, entropy: np.ndarray) -> float:
        split = math.log(max(split_threshold(entropy), TINY))
        self.log_tau = split if self.log_tau is None else self.momentum * self.log_tau + (1 - self.momentum) * split
        return self.tau

    def state_dict(self) -> dict:
        return {"momentum": self.momentum, "log_tau": self.log_tau}

    def load_state_dict(self, state: dict) -> None:
        self.momentum, self.log_tau = float(state["momentum"]), state["log_tau"]

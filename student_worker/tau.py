"""The automatic tau: where the teacher's entropies split into template tokens and informative ones.

A fixed tau only means something in the regime it was tuned in: the paper's 1.5 nats suits an 8B
teacher over 151,936 tokens at lambda 2, while a confident small teacher puts every template token
near 0 nats and its few informative tokens near 0.5. What is stable across regimes is the *shape*:
a mass of near-deterministic positions (format, copied words) and a second mode of positions where
the teacher spreads its mass. The split between them is found on log-entropies (the template mode
spans decades near 0, so a linear scale would put every threshold inside it) by a mixture fit:
here a two-component Gaussian mixture, whose boundary is where a position is as likely to
belong to either group. It needs no parameter in nats, and a batch with one mode only (nothing
to tell apart) selects every position.

Per batch thresholds are noisy (a batch of 16 answers may hold a few dozen informative positions),
so the tau in use is an exponential moving average of the per-batch split in log space, and it is
part of the checkpoint (`state_dict`) so a resumed run selects the very same tokens.
"""

from __future__ import annotations

import math

import numpy as np

LOG_EPS = 1e-6  # nats; entropies below this are all "deterministic" (fp16 replies round to ~1e-7)


def _fit_two_gaussians(x: np.ndarray, hi_percentile: float, iters: int):
    """EM for a 1-D two-Gaussian mixture; returns (log-likelihood, pi, mu, var)."""
    mu = np.array([np.percentile(x, 25), np.percentile(x, hi_percentile)])
    var = np.full(2, max(np.var(x) / 4, 1e-6))
    pi = np.array([1 - (100 - hi_percentile) / 50, (100 - hi_percentile) / 50])
    for _ in range(iters):
        logp = -0.5 * (x[:, None] - mu) ** 2 / var - 0.5 * np.log(2 * np.pi * var) + np.log(pi)
        top = logp.max(1, keepdims=True)
        r = np.exp(logp - top)
        total = r.sum(1, keepdims=True)
        r /= total
        n = r.sum(0) + 1e-12
        mu_new = (r * x[:, None]).sum(0) / n
        var = np.maximum((r * (x[:, None] - mu_new) ** 2).sum(0) / n, 1e-6)
        pi = np.clip(n / x.size, 1e-6, 1.0)
        done = np.abs(mu_new - mu).max() < 1e-6
        mu = mu_new
        if done:
            break
    logp = -0.5 * (x[:, None] - mu) ** 2 / var - 0.5 * np.log(2 * np.pi * var) + np.log(pi)
    top = logp.max(1, keepdims=True)
    loglik = float((top[:, 0] + np.log(np.exp(logp - top).sum(1))).sum())
    return loglik, pi, mu, var


def split_threshold(entropy: np.ndarray, iters: int = 200) -> float:
    """[N] entropies (nats) -> tau (nats): the boundary of a two-Gaussian mixture on log(H + eps).

    EM on the log-entropies (the better of two starts, the upper mean at the 97th or the 99.5th
    percentile, so that a group of 1% is found too); tau is where the two weighted component
    densities are equal, between the two means. A mixture fits the very unequal group sizes of
    this problem (a few percent informative positions), where Otsu's between-class variance split
    lands inside the large group. When the components are not separated (Ashman's D < 2: one
    mode, no template mass to drop), tau is 0: every position counts.
    """
    x = np.log(np.asarray(entropy, dtype=np.float64).ravel() + LOG_EPS)
    if x.size < 2 or np.ptp(x) < 1e-9:
        return 0.0
    _, pi, mu, var = max((_fit_two_gaussians(x, q, iters) for q in (97.0, 99.5)), key=lambda fit: fit[0])
    lo, hi = np.argsort(mu)
    if np.sqrt(2.0) * abs(mu[hi] - mu[lo]) / np.sqrt(var[lo] + var[hi]) < 2:  # Ashman's D
        return 0.0
    # Equal weighted densities: a x^2 + b x + c = 0, the root between the means.
    a = 0.5 / var[hi] - 0.5 / var[lo]
    b = mu[lo] / var[lo] - mu[hi] / var[hi]
    c = (0.5 * mu[hi] ** 2 / var[hi] - 0.5 * mu[lo] ** 2 / var[lo]
         + 0.5 * np.log(var[hi] / var[lo]) - np.log(pi[hi] / pi[lo]))
    roots = np.array([-c / b]) if abs(a) < 1e-12 else (-b + np.array([-1.0, 1.0]) * np.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
    inside = roots[(roots >= mu[lo]) & (roots <= mu[hi])]
    boundary = float(inside[0]) if inside.size else float((mu[lo] + mu[hi]) / 2)
    return float(max(np.exp(boundary) - LOG_EPS, 0.0))


class AutoTau:
    """tau = EMA (in log space) of the per-batch mixture split of the teacher's entropies.

    `update(entropy)` takes the global micro-batch's entropies (all ranks: every rank must select
    with the same tau) and returns the tau to use for that micro-batch.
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
        split = math.log(max(split_threshold(entropy), LOG_EPS))
        self.log_tau = split if self.log_tau is None else self.momentum * self.log_tau + (1 - self.momentum) * split
        return self.tau

    def state_dict(self) -> dict:
        return {"momentum": self.momentum, "log_tau": self.log_tau}

    def load_state_dict(self, state: dict) -> None:
        self.momentum, self.log_tau = float(state["momentum"]), state["log_tau"]

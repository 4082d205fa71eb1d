"""The automatic tau on synthetic entropy mixtures, and the collapse guard on made-up rollouts."""

import numpy as np
import pytest
import torch

from student_worker.collapse import CollapseGuard, RolloutStats, repetition, sampled_nll
from student_worker.loss import AutoTau, split_threshold


def _mixture(n: int, informative: float, seed: int = 0, template_at: float = 0.01, informative_at: float = 0.5):
    """Template positions log-normal around `template_at` nats (wide: a decade either side),
    informative ones around `informative_at`; returns (entropies, is_informative)."""
    rng = np.random.default_rng(seed)
    k = int(round(informative * n))
    h = np.concatenate([np.exp(rng.normal(np.log(template_at), 1.0, n - k)),
                        np.exp(rng.normal(np.log(informative_at), 0.4, k))])
    return h, np.arange(n) >= n - k


@pytest.mark.parametrize("informative", [0.01, 0.04, 0.1, 0.3, 0.6])
def test_auto_tau_splits_template_from_informative(informative):
    h, truth = _mixture(2000, informative)
    tau = split_threshold(h)
    selected = h > tau
    # between the modes, and nearly every informative position kept, nearly no template one
    assert 0.01 < tau < 0.5
    assert selected[truth].mean() >= 0.9
    assert selected[~truth].mean() <= 0.02


def test_auto_tau_follows_the_regime_not_a_fixed_number():
    """The same shape at another scale (a large teacher over a big vocabulary) moves tau with it."""
    small, _ = _mixture(1500, 0.1, template_at=0.01, informative_at=0.5)
    large, _ = _mixture(1500, 0.1, template_at=0.3, informative_at=3.0)
    assert split_threshold(large) > 3 * split_threshold(small)


def test_auto_tau_on_a_confident_teacher_with_entropies_spread_over_decades():
    """The measured shape of a confident tiny teacher: a third of the positions at fp32's floor,
    the template spread from 1e-12 to 0.07 nats, 3.5% informative positions at 0.2-0.8."""
    rng = np.random.default_rng(4)
    floor = np.full(300, 1e-22)
    template = 10 ** rng.uniform(-12, np.log10(0.07), 560)
    informative = rng.uniform(0.2, 0.8, 32)
    h = np.concatenate([floor, template, informative])
    selected = h > split_threshold(h)
    assert selected[-32:].all()
    assert selected[:-32].sum() <= 5


def test_auto_tau_on_one_mode_splits_inside_it():
    rng = np.random.default_rng(1)
    h = np.exp(rng.normal(np.log(2.0), 0.3, 1000))
    assert 0.05 < (h > split_threshold(h)).mean() < 0.95
    assert (np.full(50, 0.7) > split_threshold(np.full(50, 0.7))).sum() == 0  # nothing to split
    assert split_threshold(np.array([])) == 0.0


def test_auto_tau_is_an_ema_in_log_space_and_resumes():
    a = AutoTau(momentum=0.5)
    h1, _ = _mixture(800, 0.1, seed=1)
    h2, _ = _mixture(800, 0.1, seed=2, template_at=0.02, informative_at=1.0)
    t1 = a.update(h1)
    assert t1 == pytest.approx(split_threshold(h1))
    t2 = a.update(h2)
    assert t2 == pytest.approx(np.sqrt(t1 * split_threshold(h2)), rel=1e-6)  # geometric mean at 0.5
    b = AutoTau()
    b.load_state_dict(a.state_dict())
    h3, _ = _mixture(800, 0.2, seed=3)
    assert b.update(h3) == a.update(h3)


def test_repetition_and_nll():
    assert repetition([1, 2, 3, 4, 5, 6]) == 0.0
    assert repetition([7, 8, 7, 8, 7, 8, 7, 8]) == pytest.approx(1 - 2 / 6)
    z = torch.tensor([[0.0, 0.0], [10.0, -10.0]])
    nll = sampled_nll(z, torch.tensor([0, 0]), chunk=1)
    assert nll[0].item() == pytest.approx(np.log(2.0))
    assert nll[1].item() == pytest.approx(np.log1p(np.exp(-20.0)), abs=1e-7)


def _healthy(rng, n=16):
    answers = [list(rng.integers(10, 400, size=int(rng.integers(20, 30)))) + [2] for _ in range(n)]
    return RolloutStats.of(answers, max_new_tokens=40, eos_ids=[2], nll=float(rng.uniform(0.9, 1.1)),
                           texts=["Perception: x. Action: Stop."] * n, parser=lambda t: "Action:" in t)


def test_guard_stays_quiet_on_healthy_rollouts():
    rng = np.random.default_rng(0)
    guard = CollapseGuard()
    for _ in range(40):
        reasons, collapsed = guard.check(_healthy(rng))
        assert reasons == [] and not collapsed


def test_a_confident_student_alone_is_healthy_a_confident_loop_is_not():
    """The NLL falls as a student takes on a confident teacher's answers: that alone is what
    distillation is for; beside a symptom (here the answers start to repeat) it is reported too."""
    rng = np.random.default_rng(0)
    guard = CollapseGuard(patience=3)
    for _ in range(6):
        guard.check(_healthy(rng))
    confident = _healthy(rng)
    confident.nll = 0.01
    assert guard.check(confident) == ([], False)
    confident.repetition = 0.9
    reasons, _ = guard.check(confident)
    assert [r.split()[0] for r in reasons] == ["repeated", "student"]


def test_guard_fires_on_a_degenerate_rollout():
    rng = np.random.default_rng(0)
    guard = CollapseGuard(patience=3)
    for _ in range(6):
        guard.check(_healthy(rng))
    loop = [[5, 6, 7] * 13 + [5]] * 16  # "poveoveove...": a 3-token loop up to max_new_tokens
    degenerate = RolloutStats.of(loop, max_new_tokens=40, eos_ids=[2], nll=0.05,
                                 texts=["P Action:poveoveove"] * 16, parser=lambda t: "Perception:" in t)
    results = [guard.check(degenerate) for _ in range(3)]
    reasons = results[0][0]
    assert any("repeated" in r for r in reasons) and any("cut" in r for r in reasons)
    assert any("NLL" in r for r in reasons) and any("parse rate" in r for r in reasons)
    assert [c for _, c in results] == [False, False, True]
    restored = CollapseGuard(patience=3)
    restored.load_state_dict(guard.state_dict())
    assert restored.check(degenerate)[1]


def test_guard_reports_each_kind_of_reason_once_in_its_quiet_steps():
    """A distilled student's NLL can sit below its band for hundreds of steps: one warning for it,
    not one every few steps; a kind not yet reported still is, and a resumed guard remembers."""
    guard = CollapseGuard(quiet_steps=100)
    nll = ["student NLL 0.082 (baseline 0.452): sampling became deterministic"]
    assert guard.to_report(nll, 10) == nll
    assert guard.to_report(["student NLL 0.079 (baseline 0.452): sampling became deterministic"], 12) == []
    both = ["student NLL 0.07 (baseline 0.452): x", "parse rate 0.50 (baseline 0.97)"]
    assert guard.to_report(both, 50) == both[1:]
    restored = CollapseGuard(quiet_steps=100)
    restored.load_state_dict(guard.state_dict())
    assert restored.to_report(nll, 109) == [] and restored.to_report(nll, 110) == nll

"""The anchors of SOPD that teaches: the unselected weight w, its normalisation, the SFT term, and
the automatic tau as the trainer's objective uses it."""

import math

import numpy as np
import pytest
import torch

from student_worker.config import TrainConfig
from student_worker.loss import DivergenceConfig, Objective, TeacherTargets, distillation_loss, jsd, normalizer, tempered_logprobs

REQUIRED = dict(model="m", teacher="http://t:8000", data="d.jsonl", out="o")


def _case(n=12, vocab=7, seed=0, lam=2.0):
    g = torch.Generator().manual_seed(seed)
    z = (3 * torch.randn(n, vocab, generator=g, dtype=torch.float64)).requires_grad_()
    teacher = torch.log_softmax(3 * torch.randn(n, vocab, generator=g, dtype=torch.float64) / lam, -1)
    return z, TeacherTargets(logprobs=teacher)


def _mean(result):
    """One call's loss, divided as the trainer divides a step's sum (`loss.normalizer`)."""
    return result.loss_sum / normalizer("selected", result.weighted_count, result.n_tokens)


def _by_hand(z, teacher, tau, w, lam=2.0):
    """(sum_sel JSD + w sum_rest JSD) / (n_sel + w n_rest), written out row by row."""
    per = jsd(tempered_logprobs(z, lam), teacher)
    h = -(teacher.exp() * teacher).sum(-1)
    sel = h > tau
    return (per[sel].sum() + w * per[~sel].sum()) / (sel.sum() + w * (~sel).sum())


@pytest.mark.parametrize("chunk", [None, 3])
def test_w_zero_is_the_papers_loss_exactly(chunk):
    z, t = _case()
    paper = distillation_loss(z, t, DivergenceConfig(tau=1.0, chunk_size=chunk))
    w0 = distillation_loss(z, t, DivergenceConfig(tau=1.0, chunk_size=chunk, unselected_weight=0.0))
    assert torch.equal(_mean(paper), _mean(w0)) and torch.equal(paper.loss_sum, w0.loss_sum)
    assert w0.weighted_count == paper.n_selected
    # and the paper's loss is the mean JSD over the selected positions
    assert float(_mean(w0).detach()) == pytest.approx(float(_by_hand(z, t.logprobs, 1.0, 0.0).detach()), rel=1e-12)


@pytest.mark.parametrize("chunk", [None, 4])
def test_w_weights_the_rest_and_its_count(chunk):
    z, t = _case(seed=1)
    r = distillation_loss(z, t, DivergenceConfig(tau=1.0, unselected_weight=0.25, chunk_size=chunk))
    want = _by_hand(z, t.logprobs, 1.0, 0.25)
    assert float(_mean(r).detach()) == pytest.approx(float(want.detach()), rel=1e-12)
    assert r.weighted_count == pytest.approx(r.n_selected + 0.25 * (r.n_tokens - r.n_selected))
    (g,) = torch.autograd.grad(_mean(r), z)
    (g_want,) = torch.autograd.grad(want, z)
    torch.testing.assert_close(g, g_want)
    assert (g.abs().sum(-1) > 0).all()  # every position gets a gradient: nothing is left free


def test_normalisation_keeps_the_scale_when_the_selected_fraction_changes():
    """Equal per-token values give the same loss whatever tau selects (w > 0); with w = 0 it is
    the same too, but a selection of nothing gives 0: the anchor keeps it from vanishing."""
    n, vocab = 10, 5
    teacher = torch.log_softmax(torch.randn(1, vocab, dtype=torch.float64).repeat(n, 1), -1)
    z = torch.randn(1, vocab, dtype=torch.float64).repeat(n, 1)
    # entropies differ only through an exactly-zero-mass tail, which changes nothing else: scale
    # the entropy used for selection by building targets that carry their own entropy
    entropy = torch.linspace(0.1, 2.0, n, dtype=torch.float64)
    t = TeacherTargets(logprobs=teacher, entropy=entropy)
    losses = [float(_mean(distillation_loss(z, t, DivergenceConfig(tau=tau, unselected_weight=0.1))))
              for tau in (0.0, 0.5, 1.0, 1.9, 5.0)]
    assert max(losses) == pytest.approx(min(losses), rel=1e-12)
    assert float(_mean(distillation_loss(z, t, DivergenceConfig(tau=5.0)))) == 0.0


def test_objective_defaults_and_the_paper_preset():
    sopd = Objective(TrainConfig(**REQUIRED).validate())
    assert sopd.auto_tau is not None and sopd.div.unselected_weight == 0.1 and sopd.sft_weight == 1.0
    paper = Objective(TrainConfig.from_dict({**REQUIRED, "preset": "paper"}).validate())
    assert paper.auto_tau is None and paper.tau == 1.5 and paper.div.unselected_weight == 0.0 and paper.sft_weight == 0.0
    jsd_all = Objective(TrainConfig(**REQUIRED, method="jsd").validate())
    assert jsd_all.tau is None and jsd_all.div.unselected_weight == 0.0 and jsd_all.sft_weight == 0.0


def _mixture_targets(n, informative, seed):
    rng = np.random.default_rng(seed)
    k = int(informative * n)
    h = np.concatenate([10 ** rng.uniform(-12, -2, n - k), rng.uniform(0.3, 0.8, k)])
    lp = torch.log_softmax(torch.randn(n, 6, dtype=torch.float64), -1)
    return TeacherTargets(logprobs=lp, entropy=torch.from_numpy(h))


def test_auto_tau_trains_everything_first_then_the_split_of_the_steps_before():
    obj = Objective(TrainConfig(**REQUIRED).validate())
    z = torch.randn(200, 6, dtype=torch.float64)
    obj.begin_step()
    first = obj.distill(z, _mixture_targets(200, 0.05, 0))
    assert obj.tau is None and first.n_selected == 200  # no history: every position counts
    obj.end_step()
    assert 0.01 < obj.tau < 0.3
    obj.begin_step()
    second = obj.distill(z, _mixture_targets(200, 0.05, 1))
    assert second.n_selected == 10  # the informative 5%, at the tau of the step before
    tau = obj.tau
    held_out = obj.distill(z, _mixture_targets(200, 0.3, 2), train=False)  # evaluation does not move it
    assert obj.tau == tau and held_out.n_selected == 60
    state = obj.state_dict()
    again = Objective(TrainConfig(**REQUIRED).validate())
    again.load_state_dict(state)
    assert again.tau == tau


def test_sft_anchor_counts_each_reference_token_with_weight_a():
    obj = Objective(TrainConfig(**REQUIRED, sft_weight=0.5).validate())
    logits = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    ids = torch.tensor([1, 2, 3, 4])
    scaled, ce_sum, count, n = obj.anchor(logits, ids)
    want = float(torch.nn.functional.cross_entropy(logits, ids, reduction="sum").detach())
    assert float(scaled.detach()) == pytest.approx(0.5 * want) and ce_sum == pytest.approx(want)
    assert (count, n) == (2.0, 4)
    assert math.isfinite(float(scaled.detach()))


def test_distill_prefix_keeps_only_each_answers_first_share():
    """answer_prefix marks the first ceil(share * L) positions of each answer; the loss then keeps
    nothing after them (they count at w like unselected positions)."""
    import torch

    from student_worker.loss import DivergenceConfig, TeacherTargets, distillation_loss
    from student_worker.loss.divergences import answer_prefix

    assert answer_prefix([4, 3], 0.5).tolist() == [True, True, False, False, True, True, False]
    assert answer_prefix([4], 1.0).tolist() == [True] * 4
    g = torch.Generator().manual_seed(0)
    logprobs = torch.log_softmax(torch.randn(7, 5, generator=g), -1)
    targets = TeacherTargets(logprobs=logprobs, entropy=-(logprobs.exp() * logprobs).sum(-1),
                             sampled_logprob=logprobs[:, 0], temperature=1.0)
    student = torch.randn(7, 5, generator=g)
    cfg = DivergenceConfig(divergence="jsd", select="all", temperature=1.0, unselected_weight=0.1)
    whole = distillation_loss(student, targets, cfg)
    early = distillation_loss(student, targets, cfg, eligible=answer_prefix([4, 3], 0.5))
    assert early.mask.tolist() == [True, True, False, False, True, True, False]
    per = whole.per_token
    assert float(early.loss_sum.detach()) == pytest.approx(float(per[early.mask].sum() + 0.1 * per[~early.mask].sum()), rel=1e-6)
    assert early.weighted_count == pytest.approx(4 + 0.1 * 3)


def test_reference_answers_are_kept_whole_and_the_mask_is_for_samples():
    """On an on-policy batch with references (`--on-policy-fraction` < 1), the entropy mask
    selects among the sampled answers only; every position of a reference answer counts."""
    import torch

    from student_worker.loss import DivergenceConfig, TeacherTargets, distillation_loss

    g = torch.Generator().manual_seed(1)
    logprobs = torch.log_softmax(torch.randn(7, 5, generator=g), -1)
    entropy = -(logprobs.exp() * logprobs).sum(-1)
    targets = TeacherTargets(logprobs=logprobs, entropy=entropy, sampled_logprob=logprobs[:, 0], temperature=1.0)
    student = torch.randn(7, 5, generator=g)
    cfg = DivergenceConfig(divergence="jsd", select="entropy", tau=float(entropy.max()) + 1, temperature=1.0)
    whole = torch.tensor([False] * 4 + [True] * 3)  # answer 1 sampled (4 tokens), answer 2 a reference (3)
    assert distillation_loss(student, targets, cfg).n_selected == 0  # tau above every entropy
    kept = distillation_loss(student, targets, cfg, whole=whole)
    assert kept.mask.tolist() == whole.tolist() and kept.n_selected == 3
    every = distillation_loss(student, targets, cfg, select="all")
    assert float(kept.loss_sum.detach()) == pytest.approx(float(every.per_token[whole].sum()), rel=1e-6)


@pytest.mark.parametrize("chunk", [None, 2])
def test_reference_answers_take_the_reference_divergence_and_samples_keep_theirs(chunk):
    """sopd's default: forward KL on the references of an on-policy batch, JSD (masked, w) on the
    samples. Each part equals its divergence written out by hand, and the gradient is the sum."""
    from student_worker.loss import forward_kl

    z, targets = _case(n=9, seed=3)
    h = -(targets.logprobs.exp() * targets.logprobs).sum(-1)
    tau = float(h.median())
    whole = torch.tensor([False] * 5 + [True] * 4)  # a sampled answer of 5 tokens, a reference of 4
    cfg = DivergenceConfig(divergence="jsd", select="entropy", tau=tau, unselected_weight=0.1, chunk_size=chunk,
                           reference_divergence="forward_kl")
    got = distillation_loss(z, targets, cfg, whole=whole)
    student = tempered_logprobs(z, 2.0)
    js, kl = jsd(student, targets.logprobs), forward_kl(student, targets.logprobs)
    sel = (h > tau) & ~whole
    rest = ~(h > tau) & ~whole
    want = js[sel].sum() + 0.1 * js[rest].sum() + kl[whole].sum()
    assert float(got.loss_sum.detach()) == pytest.approx(float(want.detach()), rel=1e-9)
    assert got.n_selected == int(sel.sum()) + 4 and got.weighted_count == pytest.approx(got.n_selected + 0.1 * int(rest.sum()))
    (g_got,) = torch.autograd.grad(got.loss_sum, z)
    (g_want,) = torch.autograd.grad(want, z)
    assert torch.allclose(g_got, g_want, atol=1e-10)
    # without references, nothing changes: the samples' JSD alone
    plain = distillation_loss(z, targets, cfg)
    assert float(plain.loss_sum.detach()) == pytest.approx(float(distillation_loss(z, targets, cfg, reference_divergence=None).loss_sum.detach()))


def test_the_reference_divergence_is_the_methods_unless_named():
    def div(**kw):
        return Objective(TrainConfig.from_dict({**REQUIRED, **kw}).validate()).div
    assert div().reference_divergence == "forward_kl"  # sopd
    assert div(reference_divergence="jsd").reference_divergence == "jsd"
    assert div(method="jsd").reference_divergence is None  # the method's own divergence
    assert div(preset="paper").reference_divergence == "jsd"
    with pytest.raises(ValueError, match="reference_divergence"):
        DivergenceConfig(reference_divergence="cosine")

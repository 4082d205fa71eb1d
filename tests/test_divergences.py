"""Divergences, masks and normalisation: closed forms, gradients, top-k vs full, chunking, dtypes.

Expected values are computed independently here with plain Python sums over small distributions,
never by the code under test.
"""

from __future__ import annotations

import math

import pytest
import torch

from student_worker.loss import (
    DistillationResult,
    DivergenceConfig,
    TeacherTargets,
    distillation_loss,
    divergence_per_position,
    forward_kl,
    generalized_jsd,
    jsd,
    normalizer,
    reverse_kl,
    select_all,
    select_entropy_above,
    select_quantile,
    sft_loss,
    tail_logprob_from_topk,
    teacher_entropy,
    topk_bins,
)

DIVERGENCES = ["jsd", "generalized_jsd", "forward_kl", "reverse_kl"]


def _mean(result, mode="selected"):
    """One call's loss, divided as the trainer divides a step's sum (`loss.normalizer`)."""
    return result.loss_sum / normalizer(mode, result.weighted_count, result.n_tokens)
NEG_INF = float("-inf")


# ---------------------------------------------------------------- independent reference maths


def _kl(p: list[float], q: list[float]) -> float:
    """KL(p || q) with 0 log 0 = 0; +inf where q has no mass and p has."""
    if any(pi > 0 and qi == 0 for pi, qi in zip(p, q)):
        return math.inf
    return sum(pi * math.log(pi / qi) for pi, qi in zip(p, q) if pi > 0)


def _gjsd(p: list[float], q: list[float], beta: float) -> float:
    m = [beta * pi + (1 - beta) * qi for pi, qi in zip(p, q)]
    return beta * _kl(p, m) + (1 - beta) * _kl(q, m)


def _softmax(xs: list[float], temperature: float = 1.0) -> list[float]:
    top = max(xs)
    e = [math.exp((x - top) / temperature) for x in xs]
    return [v / sum(e) for v in e]


def _entropy(p: list[float]) -> float:
    return -sum(pi * math.log(pi) for pi in p if pi > 0)


def _logs(p: list[float], dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([math.log(v) if v > 0 else NEG_INF for v in p], dtype=dtype)


PAIRS = [  # (teacher P, student Q)
    ([0.5, 0.5], [0.9, 0.1]),
    ([0.7, 0.2, 0.1], [0.1, 0.3, 0.6]),
    ([0.25, 0.25, 0.25, 0.25], [0.4, 0.3, 0.2, 0.1]),
    ([0.6, 0.4, 0.0], [0.2, 0.3, 0.5]),  # a bin with zero teacher mass
    ([0.3, 0.3, 0.4], [0.3, 0.3, 0.4]),  # identical: every divergence is 0
]


def _random_case(n=6, vocab=9, seed=0, dtype=torch.float64, lam=2.0):
    g = torch.Generator().manual_seed(seed)
    z_s = (3 * torch.randn(n, vocab, generator=g)).to(dtype)
    z_t = 3 * torch.randn(n, vocab, generator=g, dtype=torch.float64)
    teacher = torch.log_softmax(z_t / lam, -1)
    return z_s, teacher


def _topk_targets(teacher: torch.Tensor, k: int, shuffle_seed: int | None = None) -> TeacherTargets:
    """Top-k form built by hand: tail from the excluded probabilities, -inf when k = V."""
    lp, ids = teacher.topk(k, dim=-1)
    if shuffle_seed is not None:  # the order of the top-k entries must not matter
        perm = torch.randperm(k, generator=torch.Generator().manual_seed(shuffle_seed))
        lp, ids = lp[:, perm], ids[:, perm]
    tails = []
    for row, chosen in zip(teacher.tolist(), ids.tolist()):
        rest = [math.exp(v) for j, v in enumerate(row) if j not in set(chosen)]
        tails.append(math.log(sum(rest)) if rest else NEG_INF)
    return TeacherTargets(topk_ids=ids, topk_logprobs=lp, tail_logprob=torch.tensor(tails, dtype=teacher.dtype))


def _grad(result_or_tensor, z):
    (g,) = torch.autograd.grad(result_or_tensor, z)
    return g


# ---------------------------------------------------------------- closed forms


@pytest.mark.parametrize("p,q", PAIRS)
def test_divergences_match_closed_form(p, q):
    lp, lq = _logs(p).unsqueeze(0), _logs(q).unsqueeze(0)
    assert forward_kl(lq, lp).item() == pytest.approx(_kl(p, q), abs=1e-12)
    if math.isinf(_kl(q, p)):  # exact reverse KL is +inf: the floor keeps it finite and large
        assert 100 < reverse_kl(lq, lp).item() < math.inf
    else:
        assert reverse_kl(lq, lp).item() == pytest.approx(_kl(q, p), abs=1e-12)
    assert jsd(lq, lp).item() == pytest.approx(_gjsd(p, q, 0.5), abs=1e-12)
    for beta in (0.1, 0.5, 0.9):
        assert generalized_jsd(lq, lp, beta).item() == pytest.approx(_gjsd(p, q, beta), abs=1e-12)


def test_divergences_are_row_wise_fp32_and_ordered():
    lp = torch.stack([_logs([0.7, 0.2, 0.1], torch.float32), _logs([0.2, 0.5, 0.3], torch.float32)])
    lq = torch.stack([_logs([0.1, 0.3, 0.6], torch.float32), _logs([0.3, 0.3, 0.4], torch.float32)])
    out = forward_kl(lq, lp)
    assert out.shape == (2,) and out.dtype == torch.float32
    assert out[0].item() == pytest.approx(_kl([0.7, 0.2, 0.1], [0.1, 0.3, 0.6]), rel=1e-5)
    assert out[1].item() == pytest.approx(_kl([0.2, 0.5, 0.3], [0.3, 0.3, 0.4]), rel=1e-5)
    # argument order: forward KL(P || Q) differs from reverse KL(Q || P) on an asymmetric pair
    assert forward_kl(lq, lp)[0].item() != pytest.approx(reverse_kl(lq, lp)[0].item(), rel=1e-3)


def test_generalized_jsd_endpoints_and_midpoint():
    z_s, teacher = _random_case()
    lq = torch.log_softmax(z_s / 2, -1)
    torch.testing.assert_close(generalized_jsd(lq, teacher, 0.0), forward_kl(lq, teacher))
    torch.testing.assert_close(generalized_jsd(lq, teacher, 1.0), reverse_kl(lq, teacher))
    torch.testing.assert_close(generalized_jsd(lq, teacher, 0.5), jsd(lq, teacher))
    # the endpoints are limits of JSD(beta)/beta and JSD(beta)/(1-beta) (Agarwal et al.)
    eps = 1e-6
    close = dict(rtol=1e-4, atol=1e-8)
    torch.testing.assert_close(generalized_jsd(lq, teacher, eps) / eps, forward_kl(lq, teacher), **close)
    torch.testing.assert_close(generalized_jsd(lq, teacher, 1 - eps) / eps, reverse_kl(lq, teacher), **close)


def test_config_beta_endpoints_through_the_loss():
    z_s, teacher = _random_case()
    targets = TeacherTargets(logprobs=teacher)

    def run(name, beta=0.5):
        return divergence_per_position(z_s, targets, DivergenceConfig(divergence=name, beta=beta, select="all"))

    torch.testing.assert_close(run("generalized_jsd", 0.0), run("forward_kl"))
    torch.testing.assert_close(run("generalized_jsd", 1.0), run("reverse_kl"))
    torch.testing.assert_close(run("generalized_jsd", 0.5), run("jsd"))
    assert not torch.allclose(run("forward_kl"), run("reverse_kl"))


def test_temperature_is_applied_to_student_logits():
    logits = [1.0, -0.5, 2.0]
    teacher = [0.2, 0.3, 0.5]
    lam = 2.0
    targets = TeacherTargets(logprobs=_logs(teacher).unsqueeze(0))
    z = torch.tensor([logits], dtype=torch.float64)
    got = divergence_per_position(z, targets, DivergenceConfig(select="all", temperature=lam))
    assert got.item() == pytest.approx(_gjsd(teacher, _softmax(logits, lam), 0.5), abs=1e-12)


def test_teacher_entropy_closed_form():
    p = [[0.5, 0.25, 0.25, 0.0], [0.97, 0.01, 0.01, 0.01]]
    got = teacher_entropy(torch.stack([_logs(r) for r in p]), chunk_size=1)
    assert got.tolist() == pytest.approx([_entropy(r) for r in p], abs=1e-12)


# ---------------------------------------------------------------- top-k + tail


def test_student_tail_bin_is_the_excluded_mass():
    logits = [4.0, 1.0, 0.5, -1.0, 30.0]
    lq = torch.log_softmax(torch.tensor([logits], dtype=torch.float64), -1)
    bins = topk_bins(lq, torch.tensor([[4, 0]]))
    q = _softmax(logits)
    expected = [math.log(q[4]), math.log(q[0]), math.log(q[1] + q[2] + q[3])]
    # the tail is ~1e-12 here: log(1 - sum) would lose it, the masked logsumexp does not
    assert bins[0].tolist() == pytest.approx(expected, rel=1e-12)
    assert torch.logsumexp(bins, -1).item() == pytest.approx(0.0, abs=1e-12)


def test_tail_from_topk_when_left_out():
    lp = _logs([0.6, 0.3]).unsqueeze(0)
    assert tail_logprob_from_topk(lp).item() == pytest.approx(math.log(0.1), rel=1e-12)
    full = _logs([0.75, 0.25]).unsqueeze(0)
    assert tail_logprob_from_topk(full).item() == NEG_INF
    t = TeacherTargets(topk_ids=torch.tensor([[0, 1]]), topk_logprobs=lp.half())
    assert t.tail_logprob.item() == pytest.approx(math.log(0.1), rel=1e-3)


@pytest.mark.parametrize("name", DIVERGENCES)
def test_topk_k_equal_vocab_matches_full(name):
    z_s, teacher = _random_case(n=5, vocab=8, seed=1)
    cfg = DivergenceConfig(divergence=name, beta=0.3, select="all")
    z_full = z_s.clone().requires_grad_(True)
    z_topk = z_s.clone().requires_grad_(True)
    full = divergence_per_position(z_full, TeacherTargets(logprobs=teacher), cfg)
    topk = divergence_per_position(z_topk, _topk_targets(teacher, k=8, shuffle_seed=3), cfg)
    torch.testing.assert_close(topk, full, rtol=1e-10, atol=1e-12)
    g_full, g_topk = _grad(full.sum(), z_full), _grad(topk.sum(), z_topk)
    assert torch.isfinite(g_topk).all()
    torch.testing.assert_close(g_topk, g_full, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", ["jsd", "forward_kl", "reverse_kl"])
def test_topk_is_a_lower_bound_of_the_full_divergence(name):
    z_s, teacher = _random_case(n=8, vocab=12, seed=2)
    cfg = DivergenceConfig(divergence=name, select="all")
    full = divergence_per_position(z_s, TeacherTargets(logprobs=teacher), cfg)
    for k in (1, 3, 6):
        approx = divergence_per_position(z_s, _topk_targets(teacher, k), cfg)
        assert (approx <= full + 1e-12).all(), (k, approx - full)
        assert (approx >= -1e-12).all()


def test_topk_closed_form_on_k_plus_one_bins():
    # V = 4, k = 2: teacher bins [p0, p2, p1 + p3], student bins [q0, q2, q1 + q3]
    p = [0.5, 0.1, 0.3, 0.1]
    logits = [0.3, -0.2, 1.1, 0.4]
    q = _softmax(logits, 2.0)
    targets = TeacherTargets(
        topk_ids=torch.tensor([[0, 2]]),
        topk_logprobs=_logs([p[0], p[2]]).unsqueeze(0),
        tail_logprob=_logs([p[1] + p[3]]),
    )
    pb, qb = [p[0], p[2], p[1] + p[3]], [q[0], q[2], q[1] + q[3]]
    z = torch.tensor([logits], dtype=torch.float64)
    expected = {
        "jsd": _gjsd(pb, qb, 0.5),
        "forward_kl": _kl(pb, qb),
        "reverse_kl": _kl(qb, pb),
        "generalized_jsd": _gjsd(pb, qb, 0.8),
    }
    for name, value in expected.items():
        got = divergence_per_position(z, targets, DivergenceConfig(divergence=name, beta=0.8, select="all"))
        assert got.item() == pytest.approx(value, abs=1e-12), name


# ---------------------------------------------------------------- gradients


@pytest.mark.parametrize("name", DIVERGENCES)
@pytest.mark.parametrize("form", ["full", "topk", "topk_all"])
def test_gradcheck(name, form):
    z_s, teacher = _random_case(n=3, vocab=6, seed=4)
    targets = {
        "full": TeacherTargets(logprobs=teacher),
        "topk": _topk_targets(teacher, k=3),
        "topk_all": _topk_targets(teacher, k=6),
    }[form]
    cfg = DivergenceConfig(divergence=name, beta=0.3, select="all")
    z = z_s.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: divergence_per_position(x, targets, cfg), (z,))


@pytest.mark.parametrize("name", DIVERGENCES)
def test_gradcheck_of_the_unchunked_loss_with_a_mask(name):
    z_s, teacher = _random_case(n=6, vocab=5, seed=5)
    targets = TeacherTargets(logprobs=teacher)
    cfg = DivergenceConfig(divergence=name, select="quantile", rho=0.5, chunk_size=None)
    z = z_s.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: _mean(distillation_loss(x, targets, cfg)), (z,))


def test_gradient_matches_closed_form_for_forward_kl():
    # d/dz KL(P || softmax(z / lam)) = (q - p) / lam
    p, logits, lam = [0.2, 0.5, 0.3], [0.1, -1.0, 2.0], 2.0
    z = torch.tensor([logits], dtype=torch.float64, requires_grad=True)
    targets = TeacherTargets(logprobs=_logs(p).unsqueeze(0))
    result = distillation_loss(z, targets, divergence="forward_kl", select="all", temperature=lam)
    _mean(result).backward()
    q = _softmax(logits, lam)
    assert z.grad[0].tolist() == pytest.approx([(qi - pi) / lam for pi, qi in zip(p, q)], abs=1e-12)


# ---------------------------------------------------------------- selection


def test_entropy_mask_selects_strictly_above_tau():
    entropy = torch.tensor([0.2, 1.5, 1.5001, 3.0, 2.0, 0.0])
    valid = torch.tensor([True, True, True, True, False, True])
    mask = select_entropy_above(entropy, 1.5, valid)
    assert mask.tolist() == [False, False, True, True, False, False]
    assert select_entropy_above(entropy, 1.5).tolist() == [False, False, True, True, True, False]


def test_entropy_mask_through_the_loss():
    z_s, teacher = _random_case(n=12, vocab=10, seed=6)
    expected_h = [_entropy([math.exp(v) for v in row]) for row in teacher.tolist()]
    tau = sorted(expected_h)[5]  # one position sits exactly at tau and must not be selected
    result = distillation_loss(z_s, TeacherTargets(logprobs=teacher), select="entropy", tau=tau)
    assert result.mask.tolist() == [h > tau for h in expected_h]
    assert result.n_selected == sum(h > tau for h in expected_h) == 6
    assert result.mean_teacher_entropy == pytest.approx(sum(expected_h) / 12, rel=1e-9)
    per_token = divergence_per_position(z_s, TeacherTargets(logprobs=teacher), DivergenceConfig(select="all"))
    assert _mean(result).item() == pytest.approx(per_token[result.mask].mean().item(), rel=1e-12)


def test_entropy_from_the_wire_is_used_for_topk():
    z_s, teacher = _random_case(n=6, vocab=10, seed=7)
    sent = torch.tensor([0.5, 2.0, 1.0, 3.0, 1.6, 0.1])
    targets = _topk_targets(teacher, 3)
    targets.entropy = sent
    result = distillation_loss(z_s, targets, select="entropy", tau=1.5)
    assert result.mask.tolist() == [False, True, False, True, True, False]
    assert result.mean_teacher_entropy == pytest.approx(sent.mean().item())


@pytest.mark.parametrize(
    "n,rho,expected", [(10, 0.5, 5), (10, 0.3, 3), (10, 0.01, 1), (7, 0.5, 4), (10, 0.0, 0), (10, 1.0, 10)]
)
def test_quantile_count(n, rho, expected):
    entropy = torch.linspace(0.0, 1.0, n).flip(0)
    mask = select_quantile(entropy, rho)
    assert int(mask.sum()) == expected
    assert mask[:expected].all()  # the highest entropies are first here


def test_quantile_keeps_ties_and_ignores_padding():
    entropy = torch.tensor([1.0, 2.0, 2.0, 2.0, 5.0, 0.5])
    valid = torch.tensor([True, True, True, True, False, True])
    # 5 valid -> ceil(0.5 * 5) = 3: the padded 5.0 never counts
    assert select_quantile(entropy, 0.5, valid).tolist() == [False, True, True, True, False, False]
    # ceil(0.3 * 5) = 2, but the third 2.0 ties with the second: ties at the threshold are all kept
    assert select_quantile(entropy, 0.3, valid).tolist() == [False, True, True, True, False, False]
    assert not select_quantile(entropy, 0.5, torch.zeros(6, dtype=torch.bool)).any()
    # the mask depends on the values only, not on their order
    many = torch.tensor([2.0] * 300 + [1.0] * 300)
    order = torch.randperm(600, generator=torch.Generator().manual_seed(0))
    assert torch.equal(select_quantile(many[order], 0.25), select_quantile(many, 0.25)[order])
    assert int(select_quantile(many, 0.25).sum()) == 300


def test_quantile_over_a_pool_is_each_shard_of_the_whole_mask():
    """The trainer's DDP case: each rank passes every rank's entropies as the pool and gets its
    share of the mask one process would compute over the whole batch."""
    entropy = torch.rand(40, generator=torch.Generator().manual_seed(1))
    whole = select_quantile(entropy, 0.2)
    assert int(whole.sum()) == 8
    shards = [entropy[:15], entropy[15:]]
    pool = torch.cat(shards[::-1])  # gathered in another order
    assert torch.cat([select_quantile(s, 0.2, pool=pool) for s in shards]).tolist() == whole.tolist()
    # through the loss: the same selection as the whole batch's, shard by shard
    z_s, teacher = _random_case(n=40, vocab=6, seed=8)
    targets = TeacherTargets(logprobs=teacher, entropy=entropy)
    mask = distillation_loss(z_s[:15], targets.index_select(torch.arange(15)), select="quantile", rho=0.2,
                             quantile_pool=pool).mask
    assert mask.tolist() == whole[:15].tolist()


def test_select_all_respects_valid():
    valid = torch.tensor([True, False, True])
    assert select_all(3, valid).tolist() == [True, False, True]
    assert select_all(2).tolist() == [True, True]


def test_topk_without_entropy_fails_fast_for_entropy_selection():
    z_s, teacher = _random_case()
    with pytest.raises(ValueError, match="needs the teacher entropy"):
        distillation_loss(z_s, _topk_targets(teacher, 3), select="entropy")
    result = distillation_loss(z_s, _topk_targets(teacher, 3), select="all")
    assert result.mean_teacher_entropy is None and result.n_selected == 6


# ---------------------------------------------------------------- normalisation, padding, empty selection


def test_normalize_modes_and_padding():
    z_s, teacher = _random_case(n=8, vocab=6, seed=8)
    valid = torch.tensor([True] * 6 + [False] * 2)
    targets = TeacherTargets(logprobs=teacher, entropy=torch.tensor([2.0, 0.1, 2.0, 0.1, 2.0, 0.1, 9.0, 9.0]))
    per_token = divergence_per_position(z_s, targets, DivergenceConfig(select="all")).tolist()
    selected_sum = per_token[0] + per_token[2] + per_token[4]
    r = distillation_loss(z_s, targets, valid=valid)
    assert (r.n_selected, r.n_tokens) == (3, 6)  # padded positions are neither selected nor counted
    assert r.loss_sum.item() == pytest.approx(selected_sum, rel=1e-12)
    assert _mean(r, "selected").item() == pytest.approx(selected_sum / 3, rel=1e-12)
    assert _mean(r, "tokens").item() == pytest.approx(selected_sum / 6, rel=1e-12)
    assert _mean(r, "sum").item() == pytest.approx(selected_sum, rel=1e-12)
    assert r.mean_teacher_entropy == pytest.approx((2.0 + 0.1) / 2)


def test_normalizer_counts_once_and_guards_zero():
    assert normalizer("selected", 3, 12) == 3.0
    assert normalizer("tokens", 3, 12) == 12.0
    assert normalizer("selected", 2.5, 12, anchor_count=4.0) == 6.5  # the SFT anchor's tokens count too
    assert normalizer("sum", 3, 12, anchor_count=4.0) == 1.0
    assert normalizer("selected", 0, 0) == 1.0  # divides by 1, not 0
    with pytest.raises(ValueError):
        normalizer("mean", 1, 1)


def test_split_batch_sums_then_divides_once_like_one_batch():
    """Two micro-batches (or ranks) summed and divided once give the one-batch loss and gradient."""
    z_s, teacher = _random_case(n=10, vocab=7, seed=9)
    entropy = torch.tensor([2.0, 0.1] * 5)
    targets = TeacherTargets(logprobs=teacher, entropy=entropy)
    z = z_s.clone().requires_grad_(True)
    whole = distillation_loss(z, targets, chunk_size=3)
    _mean(whole).backward()
    z_parts = z_s.clone().requires_grad_(True)
    parts = [
        distillation_loss(z_parts[rows], targets.index_select(torch.arange(*rows.indices(10))), chunk_size=3)
        for rows in (slice(0, 4), slice(4, 10))
    ]
    n_sel = sum(p.n_selected for p in parts)
    total = sum(p.loss_sum for p in parts) / normalizer("selected", n_sel, sum(p.n_tokens for p in parts))
    total.backward()
    assert n_sel == whole.n_selected == 5
    torch.testing.assert_close(total, _mean(whole))
    torch.testing.assert_close(z_parts.grad, z.grad)


@pytest.mark.parametrize("chunk_size", [None, 2])
@pytest.mark.parametrize("form", ["full", "topk"])
def test_empty_selection_gives_zero_loss_and_zero_grads(chunk_size, form):
    z_s, teacher = _random_case(n=5, vocab=6, seed=10, dtype=torch.float32)
    targets = TeacherTargets(logprobs=teacher) if form == "full" else _topk_targets(teacher, 2)
    targets.entropy = torch.zeros(5)
    z = z_s.clone().requires_grad_(True)
    result = distillation_loss(z, targets, select="entropy", tau=1.5, chunk_size=chunk_size)
    assert result.n_selected == 0 and result.n_tokens == 5
    assert _mean(result).item() == 0.0 and _mean(result).requires_grad
    _mean(result).backward()
    assert z.grad is not None and torch.equal(z.grad, torch.zeros_like(z))


# ---------------------------------------------------------------- -inf entries


@pytest.mark.parametrize("chunk_size", [None, 1])
def test_neg_inf_teacher_entries_are_zero_mass(chunk_size):
    p = [0.6, 0.0, 0.4, 0.0]
    logits = [0.5, 1.0, -0.3, 0.2]
    q = _softmax(logits, 2.0)
    targets = TeacherTargets(logprobs=_logs(p).unsqueeze(0))
    for name, expected in [("jsd", _gjsd(p, q, 0.5)), ("forward_kl", _kl(p, q)), ("generalized_jsd", _gjsd(p, q, 0.7))]:
        z = torch.tensor([logits], dtype=torch.float64, requires_grad=True)
        result = distillation_loss(z, targets, divergence=name, beta=0.7, select="all", chunk_size=chunk_size)
        assert _mean(result).item() == pytest.approx(expected, abs=1e-12), name
        _mean(result).backward()
        assert torch.isfinite(z.grad).all(), name
    # reverse KL is +inf in exact arithmetic here; the floor keeps it finite and large
    z = torch.tensor([logits], dtype=torch.float64, requires_grad=True)
    rkl = distillation_loss(z, targets, divergence="reverse_kl", select="all", chunk_size=chunk_size)
    _mean(rkl).backward()
    assert math.isfinite(_mean(rkl).item()) and _mean(rkl).item() > 100
    assert torch.isfinite(z.grad).all()


def test_empty_teacher_tail_with_k_below_vocab():
    # the teacher says the top-2 hold all mass: the tail bin is zero mass, not NaN
    p = [0.7, 0.3]
    logits = [1.0, 0.0, -1.0]
    q = _softmax(logits, 2.0)
    targets = TeacherTargets(
        topk_ids=torch.tensor([[0, 1]]),
        topk_logprobs=_logs(p).unsqueeze(0),
        tail_logprob=torch.tensor([NEG_INF], dtype=torch.float64),
    )
    pb, qb = [0.7, 0.3, 0.0], [q[0], q[1], q[2]]
    for name, expected in [("jsd", _gjsd(pb, qb, 0.5)), ("forward_kl", _kl(pb, qb))]:
        z = torch.tensor([logits], dtype=torch.float64, requires_grad=True)
        result = distillation_loss(z, targets, divergence=name, select="all")
        assert _mean(result).item() == pytest.approx(expected, abs=1e-12)
        _mean(result).backward()
        assert torch.isfinite(z.grad).all()


def test_fp16_wire_rounding_never_gives_negative_divergence():
    z_s, teacher = _random_case(n=16, vocab=50, seed=11, dtype=torch.float32)
    exact = _topk_targets(teacher, 40)
    targets = TeacherTargets(
        topk_ids=exact.topk_ids.int(), topk_logprobs=exact.topk_logprobs.half(), tail_logprob=exact.tail_logprob.float()
    )
    for name in DIVERGENCES:
        # the student equal to the teacher: every divergence must be ~0 and never below it
        got = divergence_per_position(teacher.float() * 2.0, targets, DivergenceConfig(divergence=name, select="all"))
        assert (got >= -1e-6).all() and (got < 1e-3).all(), name


# ---------------------------------------------------------------- chunking and dtypes


@pytest.mark.parametrize("name", DIVERGENCES)
@pytest.mark.parametrize("form", ["full", "topk"])
@pytest.mark.parametrize("chunk_size", [1, 3, 64])
@pytest.mark.parametrize("layout", ["contiguous", "scattered"])  # views vs index_select copies
def test_chunked_equals_unchunked(name, form, chunk_size, layout):
    z_s, teacher = _random_case(n=10, vocab=11, seed=12)
    targets = TeacherTargets(logprobs=teacher) if form == "full" else _topk_targets(teacher, 4)
    entropy = torch.linspace(0.0, 3.0, 10)
    if layout == "scattered":
        entropy = entropy[torch.randperm(10, generator=torch.Generator().manual_seed(0))]
    targets.entropy = entropy
    cfg = DivergenceConfig(divergence=name, beta=0.2, select="entropy", tau=1.0)
    z_a = z_s.clone().requires_grad_(True)
    z_b = z_s.clone().requires_grad_(True)
    plain = distillation_loss(z_a, targets, cfg, chunk_size=None)
    chunked = distillation_loss(z_b, targets, cfg, chunk_size=chunk_size)
    _mean(plain).backward()
    _mean(chunked).backward()
    assert chunked.n_selected == plain.n_selected == 6
    torch.testing.assert_close(_mean(chunked), _mean(plain), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(chunked.per_token, plain.per_token, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(z_b.grad, z_a.grad, rtol=1e-12, atol=1e-14)
    assert (z_b.grad[~chunked.mask] == 0).all()


def test_chunked_graph_backpropagates_once_with_a_clear_error():
    z_s, teacher = _random_case()
    z = z_s.clone().requires_grad_(True)
    result = distillation_loss(z, TeacherTargets(logprobs=teacher), select="all", chunk_size=2)
    _mean(result).backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="backpropagated once"):
        _mean(result).backward()


@pytest.mark.parametrize("chunk_size", [None, 2])
def test_no_grad_path_returns_values_without_a_graph(chunk_size):
    z_s, teacher = _random_case()
    targets = TeacherTargets(logprobs=teacher)
    z = z_s.clone().requires_grad_(True)
    with torch.no_grad():
        result = distillation_loss(z, targets, select="all", chunk_size=chunk_size)
    assert not _mean(result).requires_grad and result.n_selected == 6
    reference = distillation_loss(z_s, targets, select="all", chunk_size=None)
    torch.testing.assert_close(_mean(result), _mean(reference))
    torch.testing.assert_close(result.per_token, reference.per_token)


@pytest.mark.parametrize("form", ["full", "topk"])
def test_bf16_logits_give_fp32_loss_close_to_fp32(form):
    z_s, teacher = _random_case(n=16, vocab=64, seed=13, dtype=torch.float32)
    targets = TeacherTargets(logprobs=teacher.float()) if form == "full" else _topk_targets(teacher.float(), 8)
    z32 = z_s.clone().requires_grad_(True)
    z16 = z_s.to(torch.bfloat16).requires_grad_(True)
    r32 = distillation_loss(z32, targets, select="all", chunk_size=5)
    r16 = distillation_loss(z16, targets, select="all", chunk_size=5)
    assert _mean(r16).dtype == torch.float32 and r16.per_token.dtype == torch.float32
    torch.testing.assert_close(_mean(r16), _mean(r32), rtol=2e-2, atol=1e-3)
    _mean(r32).backward()
    _mean(r16).backward()
    assert z16.grad.dtype == torch.bfloat16
    torch.testing.assert_close(z16.grad.float(), z32.grad, rtol=5e-2, atol=5e-4)
    # upcast first: the bf16 path equals the fp32 path on the same (bf16-rounded) values
    r_same = distillation_loss(z16.detach().float(), targets, select="all", chunk_size=5)
    torch.testing.assert_close(_mean(r16), _mean(r_same), rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------- config, targets, sft


def test_for_method_mapping():
    assert DivergenceConfig.for_method("sopd") == DivergenceConfig(divergence="jsd", select="entropy", reference_divergence="forward_kl")
    assert DivergenceConfig.for_method("jsd").select == "all"
    opd = DivergenceConfig.for_method("opd")
    assert (opd.divergence, opd.select) == ("reverse_kl", "all")
    gkd = DivergenceConfig.for_method("gkd", beta=0.9)
    assert (gkd.divergence, gkd.beta) == ("generalized_jsd", 0.9)
    assert DivergenceConfig.for_method("fkl").divergence == "forward_kl"
    assert DivergenceConfig.for_method("rkl").divergence == "reverse_kl"
    with pytest.raises(ValueError, match="sft_loss"):
        DivergenceConfig.for_method("sft")
    with pytest.raises(ValueError, match="unknown method"):
        DivergenceConfig.for_method("nope")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"divergence": "kl"},
        {"beta": 1.5},
        {"temperature": 0.0},
        {"rho": -0.1},
        {"chunk_size": 0},
        {"select": "x"},
    ],
)
def test_config_validation(kwargs):
    with pytest.raises(ValueError):
        DivergenceConfig(**kwargs)


def test_mismatches_fail_fast():
    z_s, teacher = _random_case(n=4, vocab=6)
    with pytest.raises(ValueError, match="temperature"):
        distillation_loss(z_s, TeacherTargets(logprobs=teacher, temperature=1.0), temperature=2.0, select="all")
    with pytest.raises(ValueError, match="V=6"):
        distillation_loss(z_s[:, :5], TeacherTargets(logprobs=teacher), select="all")
    with pytest.raises(ValueError, match="positions"):
        distillation_loss(z_s[:3], TeacherTargets(logprobs=teacher), select="all")
    with pytest.raises(ValueError, match="vocabulary"):
        out_of_range = TeacherTargets(topk_ids=torch.tensor([[6]] * 4), topk_logprobs=torch.zeros(4, 1))
        distillation_loss(z_s, out_of_range, select="all")
    with pytest.raises(ValueError, match="exactly one form"):
        TeacherTargets()
    with pytest.raises(ValueError, match="exactly one form"):
        TeacherTargets(logprobs=teacher, topk_ids=torch.zeros(4, 1, dtype=torch.long), topk_logprobs=torch.zeros(4, 1))
    with pytest.raises(ValueError, match="entropy"):
        TeacherTargets(logprobs=teacher, entropy=torch.zeros(3))


def test_targets_to_and_index_select_keep_dtypes():
    t = TeacherTargets(
        topk_ids=torch.tensor([[1, 0], [2, 1]], dtype=torch.int32),
        topk_logprobs=torch.log(torch.tensor([[0.5, 0.2], [0.6, 0.3]])).half(),
        entropy=torch.tensor([1.0, 2.0]),
        temperature=2.0,
    )
    moved = t.to("cpu")
    assert moved.topk_logprobs.dtype == torch.float16 and moved.topk_ids.dtype == torch.int32
    assert moved.temperature == 2.0
    picked = t.index_select(torch.tensor([1]))
    assert picked.num_positions == 1 and picked.topk_ids.tolist() == [[2, 1]] and picked.entropy.tolist() == [2.0]


@pytest.mark.parametrize("chunk_size", [None, 2])
def test_sft_loss_is_cross_entropy_over_valid_tokens(chunk_size):
    logits = [[1.0, 2.0, 0.5], [0.0, -1.0, 3.0], [2.0, 2.0, 2.0], [0.3, 0.1, 0.2]]
    ids = torch.tensor([1, 2, -100, 0])
    z = torch.tensor(logits, dtype=torch.float64, requires_grad=True)
    result = sft_loss(z, ids, chunk_size=chunk_size)
    nll = [-math.log(_softmax(row)[t]) for row, t in zip(logits, [1, 2, None, 0]) if t is not None]
    assert isinstance(result, DistillationResult)
    assert (result.n_selected, result.n_tokens) == (3, 3)
    assert _mean(result).item() == pytest.approx(sum(nll) / 3, abs=1e-12)
    _mean(result).backward()
    assert (z.grad[2] == 0).all()
    p = _softmax(logits[0])
    assert z.grad[0].tolist() == pytest.approx([(p[j] - (j == 1)) / 3 for j in range(3)], abs=1e-12)


def test_targets_detach_and_refuse_repeated_topk_ids():
    lp = torch.log(torch.tensor([[0.5, 0.2], [0.6, 0.3]], requires_grad=True))
    t = TeacherTargets(topk_ids=torch.tensor([[1, 0], [2, 1]]), topk_logprobs=lp, entropy=lp.sum(-1))
    assert not t.topk_logprobs.requires_grad and not t.entropy.requires_grad and not t.tail_logprob.requires_grad
    with pytest.raises(ValueError, match="topk_ids row 1 names token 3 twice"):
        TeacherTargets(topk_ids=torch.tensor([[1, 0], [3, 3]]), topk_logprobs=lp.detach())


def test_targets_from_replies_concatenate_in_answer_order():
    """The trainer's conversion of the teacher's wire replies (one per prompt)."""
    import numpy as np

    from protocol.schema import ScoreReply

    def reply(ids, entropy):
        n = len(entropy)
        return ScoreReply(request_id="r", model="t", temperature=2.0, top_k=2, lengths=[n],
                          topk_ids=np.array(ids, dtype=np.int32), topk_logprobs=np.full((n, 2), -1.0, dtype=np.float16),
                          tail_logprob=np.full(n, -2.0, dtype=np.float32), entropy=np.array(entropy, dtype=np.float32),
                          sampled_logprob=np.zeros(n, dtype=np.float32))

    targets = TeacherTargets.from_replies([reply([[1, 2]], [0.5]), reply([[3, 4], [5, 6]], [1.0, 1.5])], full=False)
    assert targets.topk_ids.tolist() == [[1, 2], [3, 4], [5, 6]] and targets.entropy.tolist() == [0.5, 1.0, 1.5]
    assert targets.topk_logprobs.dtype == torch.float16 and targets.temperature == 2.0


def test_entropy_or_disagree_keeps_where_the_teacher_is_sure_and_the_student_is_wrong():
    """Four positions, the teacher's full distribution: position 0 confident and the student agrees
    (left out), 1 confident and the student's top-1 differs (kept: the entropy mask alone drops
    it), 2 uncertain (kept by entropy), 3 padding (never)."""
    from student_worker.loss import TeacherTargets, distillation_loss

    teacher_p = torch.tensor([[0.97, 0.01, 0.01, 0.01], [0.97, 0.01, 0.01, 0.01], [0.4, 0.3, 0.2, 0.1], [0.97, 0.01, 0.01, 0.01]])
    logprobs = torch.log_softmax(teacher_p.log() / 2.0, -1)  # tempered at lambda 2, as the wire carries it
    entropy = -(logprobs.exp() * logprobs).sum(-1)
    targets = TeacherTargets(logprobs=logprobs, entropy=entropy, sampled_logprob=logprobs[:, 0], temperature=2.0)
    student = torch.tensor([[3.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0]])
    valid = torch.tensor([True, True, True, False])
    tau = float((entropy[0] + entropy[2]) / 2)
    both = distillation_loss(student, targets, select="entropy_or_disagree", tau=tau, valid=valid, temperature=2.0)
    only_entropy = distillation_loss(student, targets, select="entropy", tau=tau, valid=valid, temperature=2.0)
    assert both.mask.tolist() == [False, True, True, False]
    assert only_entropy.mask.tolist() == [False, False, True, False]
    assert both.loss_sum > only_entropy.loss_sum
    with pytest.raises(ValueError, match="disagree"):
        from student_worker.loss import select_tokens

        select_tokens("entropy_or_disagree", valid, entropy, tau=tau, rho=0.5)

"""Advantages, the clipped policy loss, KL estimators and the accuracy filter against plain references."""

import math

import pytest
import torch

from embrl.advantage import group_advantages
from embrl.filter import filter_group, group_metric
from embrl.loss import aggregate, entropy_from_logits, kl_estimate, policy_loss, tis_weights


def test_group_norm_matches_the_formula():
    r = [1.5, 0.5, 0.0, 1.0]
    mean = sum(r) / 4
    std = math.sqrt(sum((x - mean) ** 2 for x in r) / 3)  # unbiased, as torch.std
    assert group_advantages(r) == pytest.approx([(x - mean) / (std + 1e-6) for x in r])
    assert group_advantages(r, "dr_grpo") == pytest.approx([x - mean for x in r])
    assert group_advantages([0.7]) == [0.0]
    assert group_advantages([1.0, 1.0, 1.0]) == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="estimator"):
        group_advantages(r, "ppo")


def _reference_loss(logp, old, adv, mask, eps_low, eps_high, ref, beta, est, agg, behaviour=None, cap=None):
    """A straightforward float64 loop, token by token (truncated importance weights when `behaviour` is given)."""
    B, T = len(logp), len(logp[0])
    per_seq, tok_sum, tok_n = [], 0.0, 0
    for b in range(B):
        s, n = 0.0, 0
        for t in range(T):
            if not mask[b][t]:
                continue
            ratio = math.exp(logp[b][t] - old[b][t])
            clipped = min(max(ratio, 1 - eps_low), 1 + eps_high)
            a = adv[b]
            loss_t = -min(ratio * a, clipped * a)
            if behaviour is not None:
                loss_t *= min(math.exp(old[b][t] - behaviour[b][t]), cap)
            if beta:
                d = logp[b][t] - ref[b][t]
                kl = {"k1": d, "k2": d * d / 2, "k3": math.exp(-d) + d - 1}[est]
                loss_t += beta * kl
            s += loss_t
            n += 1
        per_seq.append(s / max(n, 1))
        tok_sum += s
        tok_n += n
    return sum(per_seq) / B if agg == "seq-mean-token-mean" else tok_sum / tok_n


@pytest.mark.parametrize("agg", ["seq-mean-token-mean", "token-mean"])
@pytest.mark.parametrize("beta, est", [(0.0, "k3"), (0.05, "k1"), (0.05, "k2"), (0.1, "k3")])
def test_loss_matches_float64_reference(agg, beta, est):
    g = torch.Generator().manual_seed(0)
    B, T = 5, 9
    logp = -torch.rand(B, T, generator=g, dtype=torch.float64) * 3
    old = logp + torch.randn(B, T, generator=g, dtype=torch.float64) * 0.4  # ratios well outside [0.8, 1.2]
    ref = logp + torch.randn(B, T, generator=g, dtype=torch.float64) * 0.3
    adv = torch.randn(B, generator=g, dtype=torch.float64)
    mask = torch.rand(B, T, generator=g) > 0.3
    mask[:, 0] = True
    loss, stats = policy_loss(logp, old, adv, mask, 0.2, 0.28, ref, beta, est, agg)
    want = _reference_loss(logp.tolist(), old.tolist(), adv.tolist(), mask.tolist(), 0.2, 0.28, ref.tolist(), beta, est, agg)
    assert float(loss) == pytest.approx(want, abs=1e-6)
    assert 0.0 < stats["clip_fraction"] < stats["tokens"]  # clipping is active in this draw (a token count)


@pytest.mark.parametrize("agg", ["seq-mean-token-mean", "token-mean"])
def test_truncated_importance_weights_match_the_reference(agg):
    g = torch.Generator().manual_seed(1)
    B, T = 4, 7
    logp = (-torch.rand(B, T, generator=g, dtype=torch.float64) * 3).requires_grad_()
    old = logp.detach() + torch.randn(B, T, generator=g, dtype=torch.float64) * 0.3
    behaviour = old + torch.randn(B, T, generator=g, dtype=torch.float64) * 0.8  # an older policy sampled these tokens
    adv = torch.randn(B, generator=g, dtype=torch.float64)
    mask = torch.rand(B, T, generator=g) > 0.2
    w = tis_weights(old, behaviour, 1.5)
    assert float(w.max()) == pytest.approx(1.5) and float(w.min()) < 1.0  # the cap binds somewhere, and weights go below 1
    loss, _ = policy_loss(logp, old, adv, mask, 0.2, 0.2, agg=agg, is_weights=w)
    want = _reference_loss(logp.tolist(), old.tolist(), adv.tolist(), mask.tolist(), 0.2, 0.2, None, 0.0, "k3", agg, behaviour.tolist(), 1.5)
    assert float(loss) == pytest.approx(want, abs=1e-9)
    loss.backward()
    g1 = logp.grad.clone()
    logp.grad = None
    plain, _ = policy_loss(logp, old, adv, mask, 0.2, 0.2, agg=agg)
    plain.backward()
    # the weights scale each token's gradient and are not differentiated through
    assert torch.allclose(g1, logp.grad * w, atol=1e-12)


def test_micro_batch_denominators_recover_the_global_mean():
    g = torch.Generator().manual_seed(1)
    logp = -torch.rand(6, 7, generator=g, dtype=torch.float64)
    old = logp + 0.1 * torch.randn(6, 7, generator=g, dtype=torch.float64)
    adv = torch.randn(6, generator=g, dtype=torch.float64)
    mask = torch.rand(6, 7, generator=g) > 0.4
    mask[:, 0] = True
    for agg, denom in (("seq-mean-token-mean", 6), ("token-mean", float(mask.sum()))):
        full, _ = policy_loss(logp, old, adv, mask, agg=agg)
        parts = sum(policy_loss(logp[i:i + 2], old[i:i + 2], adv[i:i + 2], mask[i:i + 2], agg=agg, denominator=denom)[0] for i in (0, 2, 4))
        assert float(parts) == pytest.approx(float(full), abs=1e-9)


def test_raising_a_positive_advantage_token_lowers_the_loss():
    logp = torch.tensor([[-1.0, -2.0]], requires_grad=True)
    old = torch.tensor([[-1.0, -2.0]])
    mask = torch.ones(1, 2, dtype=torch.bool)
    loss, _ = policy_loss(logp, old, torch.tensor([1.0]), mask)
    loss.backward()
    assert (logp.grad < 0).all()  # gradient descent raises the log-prob
    logp2 = torch.tensor([[-1.0, -2.0]], requires_grad=True)
    loss2, _ = policy_loss(logp2, old, torch.tensor([-1.0]), mask)
    loss2.backward()
    assert (logp2.grad > 0).all()


def test_clipping_stops_the_gradient_past_the_trust_region():
    old = torch.tensor([[-1.0]])
    logp = (old + math.log(1.5)).requires_grad_(True)  # ratio 1.5 > 1 + 0.2
    loss, stats = policy_loss(logp, old, torch.tensor([1.0]), torch.ones(1, 1, dtype=torch.bool))
    loss.backward()
    assert float(logp.grad.abs().sum()) == 0.0 and stats["clip_fraction"] == 1.0


def test_kl_estimators_are_zero_at_equality_and_k3_nonnegative():
    x = torch.linspace(-3, 0, 11)
    for est in ("k1", "k2", "k3"):
        assert torch.allclose(kl_estimate(x, x, est), torch.zeros(11))
    assert (kl_estimate(x, x.flip(0), "k3") >= 0).all()
    with pytest.raises(ValueError):
        kl_estimate(x, x, "k4")


def test_beta_without_reference_is_an_error_and_masks_exclude_prompt_tokens():
    with pytest.raises(ValueError, match="reference"):
        policy_loss(torch.zeros(1, 2), torch.zeros(1, 2), torch.ones(1), torch.ones(1, 2), beta=0.1)
    vals = torch.tensor([[100.0, 1.0, 3.0]])
    mask = torch.tensor([[0, 1, 1]])
    assert float(aggregate(vals, mask, "token-mean")) == pytest.approx(2.0)


def test_entropy_of_uniform_logits():
    logits = torch.zeros(2, 3, 8)
    assert entropy_from_logits(logits, torch.ones(2, 3)) == pytest.approx(math.log(8), rel=1e-5)


@pytest.mark.parametrize(
    "accs, metric, kept, m",
    [
        ([1.0, 1.0, 0.3, 0.0], "full_match_fraction", True, 0.5),
        ([1.0] * 8, "full_match_fraction", False, 1.0),
        ([0.0] * 8, "full_match_fraction", False, 0.0),
        ([1.0] + [0.5] * 9, "full_match_fraction", True, 0.1),  # inclusive lower bound
        ([1.0] * 9 + [0.0], "full_match_fraction", True, 0.9),  # inclusive upper bound
        ([0.3] * 8, "full_match_fraction", False, 0.0),
        ([0.3] * 8, "mean_accuracy", True, 0.3),
        ([0.95] * 4, "mean_accuracy", False, 0.95),
        ([0.05] * 4, "mean_accuracy", False, 0.05),
    ],
)
def test_filter_table(accs, metric, kept, m):
    d = filter_group(accs, metric, 0.1, 0.9)
    assert d.kept is kept and d.metric == pytest.approx(m)


def test_filter_disabled_keeps_everything_and_unknown_metric_fails():
    assert filter_group([1.0] * 4, enabled=False).kept
    with pytest.raises(ValueError):
        group_metric([1.0], "median")


def test_filter_keeps_a_mean_exactly_on_the_bound():
    # eight 0.1 accuracies sum to 0.7999... in floats: a plain mean is 0.09999999999999999 < 0.1 and was dropped
    d = filter_group([0.1] * 8, "mean_accuracy", 0.1, 0.9)
    assert d.kept and d.metric == 0.1
    assert filter_group([0.9] * 8, "mean_accuracy", 0.1, 0.9).kept
    assert not filter_group([0.0999] * 8, "mean_accuracy", 0.1, 0.9).kept  # the tolerance is float noise, not a margin


def test_stats_weigh_micro_batches_by_tokens_and_the_loss_is_not_divided_twice():
    from embrl.learner.stats import add, combine_ranks, finalize

    torch.manual_seed(0)
    logp, old = -torch.rand(4, 6), -torch.rand(4, 6)
    adv = torch.tensor([1.0, -1.0, 0.5, -0.5])
    mask = torch.zeros(4, 6, dtype=torch.bool)
    mask[0, :1] = True  # a 1-token response beside 6-token ones
    mask[1:] = True
    full, st_full = policy_loss(logp, old, adv, mask, denominator=4.0)
    acc = {}
    for sl in (slice(0, 1), slice(1, 4)):
        add(acc, policy_loss(logp[sl], old[sl], adv[sl], mask[sl], denominator=4.0)[1])
    one_rank = finalize(acc)
    assert one_rank["policy_loss"] == pytest.approx(float(full), rel=1e-6)  # the shares add up to the round's loss
    assert one_rank["ratio_mean"] == pytest.approx(float(torch.exp(logp - old)[mask].mean()), rel=1e-6)  # per token
    # two ranks each holding half the round (denominator = global / 2): their shares average to the global loss
    halves = [policy_loss(logp[sl], old[sl], adv[sl], mask[sl], denominator=2.0)[1] for sl in (slice(0, 2), slice(2, 4))]
    assert combine_ranks(halves)["policy_loss"] == pytest.approx(float(full), rel=1e-6)
    assert combine_ranks(halves)["clip_fraction"] == pytest.approx(st_full["clip_fraction"] / st_full["tokens"])

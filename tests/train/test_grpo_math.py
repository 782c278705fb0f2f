import pytest
import torch

from activegeo.policy import ActionPolicy, PolicyConfig
from activegeo.train.grpo_math import (
    advantages,
    batch_scaled,
    clipped_surrogate,
    exact_kl,
    group_standardize,
    grpo_loss,
    k3_kl,
    zero_variance_share,
)


def test_group_standardization_is_pooled_per_group():
    R = torch.tensor([1.0, 3.0, 2.0, 2.0, 5.0, 0.0])
    g = torch.tensor([0, 0, 0, 0, 7, 7])
    A = group_standardize(R, g)
    # group 0: mean 2, population std sqrt(0.5); group 7: mean 2.5, std 2.5
    s0 = 0.5**0.5
    expected = torch.tensor([-1 / (s0 + 1e-4), 1 / (s0 + 1e-4), 0, 0, 2.5 / 2.5001, -2.5 / 2.5001])
    torch.testing.assert_close(A, expected)


def test_zero_variance_group_gives_zero_advantage_without_nan():
    R = torch.tensor([0.3, 0.3, 0.3, -0.1, 0.4])
    g = torch.tensor([1, 1, 1, 2, 2])
    A = group_standardize(R, g)
    assert torch.isfinite(A).all()
    torch.testing.assert_close(A[:3], torch.zeros(3), atol=1e-9, rtol=0)
    assert A[3] < 0 < A[4]
    assert zero_variance_share(R, g) == 0.5
    single = group_standardize(torch.tensor([2.0]), torch.tensor([0]))
    assert single.item() == 0.0


def test_batch_scaling_keeps_the_group_mean_and_one_scale_for_the_batch():
    R = torch.tensor([1.0, 3.0, 2.0, 2.0, 5.0, 0.0])
    g = torch.tensor([0, 0, 0, 0, 7, 7])
    A = batch_scaled(R, g)
    # centred: -1, 1, 0, 0 | 2.5, -2.5; root mean square over the six: sqrt(14.5 / 6)
    s = (14.5 / 6) ** 0.5
    expected = torch.tensor([-1.0, 1.0, 0.0, 0.0, 2.5, -2.5]) / (s + 1e-4)
    torch.testing.assert_close(A, expected)
    assert batch_scaled(torch.tensor([0.3, 0.3]), torch.tensor([0, 0])).abs().max() == 0


def test_group_std_cannot_see_the_price_of_a_view_and_batch_scaling_can():
    # group 0: the views change nothing, returns differ only by lam per extra view (1, 2, 3 views);
    # group 1: a view that pays 0.2 for the trajectories that fly it
    views = torch.tensor([1.0, 2.0, 3.0, 1.0, 2.0, 2.0])
    gain = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.2, 0.2])
    g = torch.tensor([0, 0, 0, 1, 1, 1])

    def at(lam, scale):
        return advantages(gain - lam * (views - 1), g, scale)

    # group std: the cost-only group's advantages are the same at either price
    torch.testing.assert_close(at(0.01, "group")[:3], at(0.1, "group")[:3], rtol=0.02, atol=0)
    # batch scale: its weight against the paying group grows with the price (0.079 -> 1.5)
    def weight(a):
        return a[:3].abs().max() / a[3:].abs().max()

    assert weight(at(0.1, "batch")) / weight(at(0.01, "batch")) > 10
    with pytest.raises(ValueError, match="advantage scale"):
        advantages(gain, g, "prompt")


def test_k3_is_nonnegative_and_zero_at_equal_policies():
    p = torch.log(torch.rand(1000))
    q = torch.log(torch.rand(1000))
    assert (k3_kl(p, q) >= 0).all()
    torch.testing.assert_close(k3_kl(p, p), torch.zeros(1000))


def test_k3_mean_matches_exact_kl_over_all_actions():
    torch.manual_seed(0)
    M = 12
    pi = ActionPolicy(PolicyConfig(state_dim=6, num_views=M, hidden=16))
    ref = ActionPolicy(PolicyConfig(state_dim=6, num_views=M, hidden=16))
    with torch.no_grad():  # make the two policies clearly different
        ref.view_head.weight.mul_(6)
        ref.stop_head.bias.fill_(1.0)
    state = torch.randn(1, 6)
    observed = torch.zeros(1, M, dtype=torch.bool)
    observed[0, [2, 5]] = True
    available = torch.ones(1, M, dtype=torch.bool)
    available[0, 7] = False
    with torch.no_grad():
        lp = pi.joint_log_probs(state, observed, available)[0]
        lq = ref.joint_log_probs(state, observed, available)[0]
        exact = exact_kl(lp[None], lq[None])[0]
        g = torch.Generator().manual_seed(1)
        a = torch.multinomial(lp.exp(), 200_000, replacement=True, generator=g)
        est = k3_kl(lp[a], lq[a]).mean()
    assert exact > 0.05
    assert abs(float(est - exact)) < 0.05 * float(exact) + 1e-3


def test_clipped_surrogate_values_and_clip_fraction():
    logp_old = torch.zeros(4)
    logp = torch.log(torch.tensor([1.5, 0.5, 1.1, 1.5]))
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    loss, clip_frac = clipped_surrogate(logp, logp_old, adv, clip_eps=0.2)
    # min(w A, clip(w) A): 1.2, 0.5, -1.1, -1.5
    torch.testing.assert_close(loss, -torch.tensor([1.2, 0.5, -1.1, -1.5]).mean())
    assert clip_frac.item() == 0.75


def test_grpo_loss_has_no_gradient_through_clipped_terms():
    logp = torch.log(torch.tensor([1.5])).requires_grad_()
    loss, stats = grpo_loss(logp, torch.zeros(1), logp.detach(), torch.tensor([1.0]), beta=0.02)
    loss.backward()
    assert logp.grad.abs().item() < 1e-12
    assert stats["clip_frac"] == 1.0 and stats["approx_kl"] == 0.0

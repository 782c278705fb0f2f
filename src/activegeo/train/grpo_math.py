"""The GRPO loss math of SPEC §9, as pure tensor functions.

Every tensor here is flat over *decisions* (one entry per Stop/Continue decision of any
trajectory in the rollout batch), shape ``(N,)``; ``group`` (N,) long says which initial
episode (GRPO group) each decision belongs to.  Log-probabilities are the policy's *joint*
log-probabilities of the action taken (``log p_stop`` or ``log(1 - p_stop) + log pi_view(v)``).
"""

from __future__ import annotations

import torch

ADV_EPS = 1e-4
"""Our choice (SPEC §11): the epsilon added to the pooled group std."""


def _group_stats(values: torch.Tensor, group: torch.Tensor):
    """Per-group mean and population std (G,) of ``values`` (N,), and each decision's group
    index (N,) into them."""
    _, inverse = torch.unique(group, return_inverse=True)
    n_groups = int(inverse.max()) + 1
    values = values.to(torch.float64)
    zeros = torch.zeros(n_groups, dtype=torch.float64)
    count = zeros.index_add(0, inverse, torch.ones_like(values))
    mean = zeros.index_add(0, inverse, values) / count
    var = zeros.index_add(0, inverse, (values - mean[inverse]) ** 2) / count
    return mean, var.sqrt(), inverse


def group_standardize(returns: torch.Tensor, group: torch.Tensor, eps: float = ADV_EPS) -> torch.Tensor:
    """Advantages A = (R - mean_g) / (std_g + eps), mean and population std pooled over every
    decision of the group.  (N,) float, (N,) long -> (N,) float (dtype of ``returns``).

    A group whose returns are all equal gets A = 0 exactly (never NaN).
    """
    if returns.numel() == 0:
        return returns.clone()
    mean, std, inverse = _group_stats(returns, group)
    adv = (returns.to(torch.float64) - mean[inverse]) / (std[inverse] + eps)
    return adv.to(returns.dtype)


def batch_scaled(returns: torch.Tensor, group: torch.Tensor, eps: float = ADV_EPS) -> torch.Tensor:
    """Advantages A = (R - mean_g) / (s + eps) (ours): the group's mean as the baseline, as in
    :func:`group_standardize`, but one scale ``s`` for the whole rollout batch (each process's,
    under DDP), the root mean square of the centred returns over every decision (REINFORCE++'s global normalization with
    GRPO's group baseline).  (N,) float, (N,) long -> (N,) float (dtype of ``returns``).

    Why: the group std makes every group's advantages unit-sized, so in a group whose views
    change no IoU, returns that differ only by λ per view give the same advantages at any λ:
    the policy cannot read the price of a view there, and those groups outvote the few where a
    view pays.  One scale for the batch keeps each group's weight in proportion to what is at
    stake in it.
    """
    if returns.numel() == 0:
        return returns.clone()
    mean, _, inverse = _group_stats(returns, group)
    centred = returns.to(torch.float64) - mean[inverse]
    return (centred / (centred.pow(2).mean().sqrt() + eps)).to(returns.dtype)


ADVANTAGE_SCALES = {"group": group_standardize, "batch": batch_scaled}
"""``GRPOConfig.advantage_scale``: ``group`` = SPEC §9, ``batch`` = ours."""


def advantages(returns: torch.Tensor, group: torch.Tensor, scale: str = "group") -> torch.Tensor:
    """Advantages of flat returns-to-go (N,) by group (N,): ``scale`` one of :data:`ADVANTAGE_SCALES`."""
    if scale not in ADVANTAGE_SCALES:
        raise ValueError(f"unknown advantage scale {scale!r}: one of {', '.join(ADVANTAGE_SCALES)}")
    return ADVANTAGE_SCALES[scale](returns, group)


def zero_variance_share(returns: torch.Tensor, group: torch.Tensor, tol: float = 1e-12) -> float:
    """Share of groups whose pooled returns have (numerically) zero variance: no learning signal."""
    if returns.numel() == 0:
        return 0.0
    _, std, _ = _group_stats(returns, group)
    return float((std <= tol).double().mean())


def k3_kl(logp: torch.Tensor, logp_ref: torch.Tensor) -> torch.Tensor:
    """Per-decision k3 estimator of KL(pi || pi_ref) at actions sampled from pi:
    ``exp(q - p) - (q - p) - 1`` with p = log pi(a), q = log pi_ref(a).  (N,) -> (N,), >= 0."""
    d = logp_ref - logp
    return torch.exp(d) - d - 1


def exact_kl(logp_all: torch.Tensor, logp_ref_all: torch.Tensor) -> torch.Tensor:
    """Exact KL(pi || pi_ref) over the M + 1 actions: (B, M+1) joint log-probs -> (B,).

    Masked actions carry -inf in both; they contribute nothing.
    """
    p = logp_all.exp()
    diff = torch.where(p > 0, logp_all - logp_ref_all, torch.zeros_like(logp_all))
    return (p * diff).sum(-1)


def clipped_surrogate(
    logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip_eps: float = 0.2
) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO/GRPO clipped objective as a loss: ``-mean(min(w A, clip(w, 1-eps, 1+eps) A))`` with
    w = exp(logp - logp_old).  (N,) each -> (scalar loss, scalar clip fraction)."""
    ratio = torch.exp(logp - logp_old)
    unclipped = ratio * adv
    clipped = ratio.clamp(1 - clip_eps, 1 + clip_eps) * adv
    loss = -torch.minimum(unclipped, clipped).mean()
    clip_frac = ((ratio - 1).abs() > clip_eps).float().mean()
    return loss, clip_frac


def grpo_loss(
    logp: torch.Tensor,
    logp_old: torch.Tensor,
    logp_ref: torch.Tensor,
    adv: torch.Tensor,
    clip_eps: float = 0.2,
    beta: float = 0.02,
) -> tuple[torch.Tensor, dict[str, float]]:
    """SPEC §9 loss: clipped surrogate + beta * mean k3 KL to the frozen reference (SFT) policy.

    Returns the scalar loss and logs ``{"surrogate", "approx_kl", "clip_frac"}``.
    """
    surrogate, clip_frac = clipped_surrogate(logp, logp_old, adv, clip_eps)
    kl = k3_kl(logp, logp_ref).mean()
    loss = surrogate + beta * kl
    return loss, {
        "surrogate": float(surrogate.detach()),
        "approx_kl": float(kl.detach()),
        "clip_frac": float(clip_frac),
    }

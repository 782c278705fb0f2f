"""Policies for the episode engine: the non-learned baselines of SPEC §10, the greedy oracle
of SPEC §7, and the adapter that drives the learned :class:`ActionPolicy`.

Each implements ``decide(ctx: StepContext) -> actions (R,) long`` (0 = Stop, v = viewpoint
id) or a :class:`Decision`.  Random choices are drawn from generators seeded by
``(seed, episode id[, step])``, never by batch position, so batched and one-at-a-time runs
take the same views.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from activegeo.geometry.pose_prior import ViewTracks
from activegeo.policy.policy import ActionPolicy
from activegeo.rollout.engine import (
    MAX_OBSERVATIONS,
    STOP,
    Decision,
    EpisodeBatch,
    EpisodeSpec,
    StepContext,
    prior_rows,
)
from activegeo.rollout.records import as_decision
from activegeo.utils.seeding import derive_seed

FIXED_K_SEED = 0
"""The one seed shared by every fixed-k / Random configuration (SPEC §10)."""


def _actions(values: Sequence[int], like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(list(values), dtype=torch.long, device=like.device)


class FixedKPolicy:
    """``k`` observations in all (k = 1 is passive), the others drawn without replacement from
    the non-initial available ids, no visibility filter.  ``k="random"``: k uniform in 1..4 per
    episode.  Every k uses the same per-episode permutation, so rows compare the same views."""

    def __init__(self, k: int | str, seed: int = FIXED_K_SEED, max_random_k: int = 4):
        if k != "random" and not (isinstance(k, int) and 1 <= k <= MAX_OBSERVATIONS):
            raise ValueError(f"k must be 1..{MAX_OBSERVATIONS} or 'random', got {k!r}")
        self.k, self.seed, self.max_random_k = k, seed, max_random_k

    def episode_k(self, episode: int) -> int:
        if self.k != "random":
            return int(self.k)
        rng = np.random.default_rng(derive_seed(self.seed, "fixed-k-count", episode))
        return int(rng.integers(1, self.max_random_k + 1))

    def view_order(self, episode: EpisodeSpec, available: np.ndarray) -> list[int]:
        """The episode's permutation of its non-initial available viewpoint ids."""
        ids = [v for v in range(1, len(available) + 1) if available[v - 1] and v != episode.initial_view]
        rng = np.random.default_rng(derive_seed(self.seed, "fixed-k-views", episode.episode))
        return [int(v) for v in rng.permutation(ids)]

    def decide(self, ctx: StepContext) -> torch.Tensor:
        out = []
        avail = ctx.available.cpu().numpy()
        for j, ep in enumerate(ctx.episodes):
            n = len(ctx.history[j])
            order = self.view_order(ep, avail[j])
            out.append(order[n - 1] if n < self.episode_k(ep.episode) and n - 1 < len(order) else STOP)
        return _actions(out, ctx.state)


class PassivePolicy(FixedKPolicy):
    """The single-view baseline: always Stop after the initial view."""

    def __init__(self):
        super().__init__(1)


class RandomPolicy:
    """Stop with probability ``stop_prob``, else a uniformly random unseen available view."""

    def __init__(self, stop_prob: float = 0.5, seed: int = 0):
        self.stop_prob, self.seed = stop_prob, seed

    def decide(self, ctx: StepContext) -> torch.Tensor:
        selectable = (ctx.available & ~ctx.observed).cpu().numpy()
        out = []
        for j, ep in enumerate(ctx.episodes):
            rng = np.random.default_rng(derive_seed(self.seed, "random-policy", ep.episode, len(ctx.history[j])))
            ids = np.flatnonzero(selectable[j]) + 1
            out.append(STOP if rng.random() < self.stop_prob else int(rng.choice(ids)))
        return _actions(out, ctx.state)


class BestOrderPolicy:
    """One state-independent order: visit ``order[:num_views - 1]`` in turn, skipping ids that
    are already observed or unavailable, then Stop (so at most ``num_views`` observations)."""

    def __init__(self, order: Sequence[int], num_views: int):
        self.order, self.num_views = [int(v) for v in order], int(num_views)

    def decide(self, ctx: StepContext) -> torch.Tensor:
        selectable = (ctx.available & ~ctx.observed).cpu().numpy()
        out = []
        for j in range(len(ctx.episodes)):
            nxt = [v for v in self.order[: self.num_views - 1] if selectable[j, v - 1]]
            out.append(nxt[0] if nxt else STOP)
        return _actions(out, ctx.state)


@dataclass
class BestOrder:
    order: list[int]
    num_views: int
    miou_by_views: list[float]
    """Train mIoU after following the first n - 1 entries, n = 1..len(order) + 1."""

    def policy(self) -> BestOrderPolicy:
        return BestOrderPolicy(self.order, self.num_views)


def choose_best_order(
    localizer,
    cache,
    episodes: Sequence[EpisodeSpec],
    prompt,
    sat_px: int,
    max_obs: int = MAX_OBSERVATIONS,
    batch_size: int = 256,
    tol: float = 0.0,
    precision: str = "fp32",
    sat_log_prior: torch.Tensor | None = None,
    view_log_prior: torch.Tensor | None = None,
    view_tracks: ViewTracks | None = None,
) -> BestOrder:
    """Pick the best fixed view order on (train) ``episodes`` greedily, then its length.

    Entry j of the order is the viewpoint that, added next to every episode's history (an
    episode where it is observed or unavailable keeps its box), maximizes the mean IoU;
    ``num_views`` is the shortest prefix whose mIoU is within ``tol`` of the best.  Exactly
    the semantics of :class:`BestOrderPolicy`.  The episodes run as the evaluation will run
    them: ``precision`` and the per-episode priors (``sat_log_prior`` (E, Ns), ``view_log_prior``
    (E, M, N)) and ``view_tracks`` of :func:`activegeo.eval.run.prompt_priors`.
    """
    batches = []
    for lo in range(0, len(episodes), batch_size):
        idx = list(range(lo, min(lo + batch_size, len(episodes))))
        with torch.no_grad():
            tokens, pad = localizer.encode_prompt(prompt.take(torch.as_tensor(idx)))
        batches.append(EpisodeBatch(localizer, cache, [episodes[i] for i in idx], tokens, pad, sat_px, max_obs,
                                    precision=precision, view_tracks=view_tracks,
                                    **prior_rows(idx, sat_log_prior, view_log_prior)))
    M = batches[0].num_views
    current = [torch.tensor([r.ious[-1] for r in b.records], dtype=torch.float64) for b in batches]
    miou = [float(torch.cat(current).mean())]
    order: list[int] = []
    ids = torch.arange(1, M + 1)
    for _ in range(max_obs - 1):
        total = torch.zeros(M, dtype=torch.float64)
        for b, cur in zip(batches, current, strict=True):
            rows = torch.arange(len(b.episodes), device=b.observed.device)
            cand = ids.to(rows.device).expand(len(rows), M)
            valid = b.available & ~b.observed
            after = b._lookahead(rows, cand, valid).cpu()
            total += torch.where(valid.cpu(), after, cur[:, None]).sum(0)
        total[torch.tensor(order, dtype=torch.long) - 1] = float("-inf")
        best = int(total.argmax()) + 1
        order.append(best)
        for i, b in enumerate(batches):
            rows = (b.available[:, best - 1] & ~b.observed[:, best - 1]).nonzero().flatten()
            b.observe(rows, torch.full_like(rows, best))
            current[i] = torch.tensor([r.ious[-1] for r in b.records], dtype=torch.float64)
        miou.append(float(torch.cat(current).mean()))
    top = max(miou)
    num_views = next(n + 1 for n, m in enumerate(miou) if m >= top - tol)
    return BestOrder(order, num_views, miou)


class OraclePolicy:
    """The greedy oracle of SPEC §7 (uses ground truth: a reference, never a method).

    Stop if the current IoU > ``stop_iou`` (strict); else evaluate every unseen available view
    through the localizer from the cached features (batched) and continue with the largest
    gain if it is > ``min_gain`` (strict), else Stop.  Ties go to the lowest id.  The decision
    carries every scored view's gain (``Decision.view_gain``, NaN where none was scored: rows
    that stop on the IoU threshold, seen or unavailable views), what SFT's ``--view-target
    gain`` learns from.
    """

    privileged = True

    def __init__(self, stop_iou: float = 0.70, min_gain: float = 0.015):
        self.stop_iou, self.min_gain = stop_iou, min_gain

    def decide(self, ctx: StepContext) -> Decision:
        # candidates only for rows that did not already stop on the IoU threshold
        valid = ctx.available & ~ctx.observed & (ctx.privileged.ious <= self.stop_iou)[:, None]
        scored = lookahead_gains(ctx, valid)
        best_gain, best = torch.nan_to_num(scored, nan=float("-inf")).max(1)
        return Decision(torch.where(best_gain > self.min_gain, best + 1, torch.zeros_like(best)), view_gain=scored)


def lookahead_gains(ctx: StepContext, valid: torch.Tensor) -> torch.Tensor:
    """(R, M) float: every viewpoint's look-ahead IoU minus the current IoU where ``valid``
    (R, M) bool, NaN elsewhere (needs ``ctx.privileged``: ground truth)."""
    p = ctx.privileged
    M = ctx.observed.shape[1]
    cand = torch.arange(1, M + 1, device=p.ious.device).expand(len(p.ious), M)
    return p.lookahead(cand, valid) - p.ious[:, None]


class OracleLabelledPolicy:
    """Acts with ``actor`` and labels every decision with what each unseen available view
    would gain (:func:`lookahead_gains`, ground truth; ours): DAgger's data, the states a
    learned policy visits with the oracle's scores of every next view, which SFT's
    ``--visited`` learns from.  Every unseen view is scored whatever the current IoU: the
    labels say what a view would bring in the policy's state, not what the oracle would do."""

    privileged = True

    def __init__(self, actor):
        self.actor = actor

    def decide(self, ctx: StepContext) -> Decision:
        gains = lookahead_gains(ctx, ctx.available & ~ctx.observed)
        return Decision(as_decision(self.actor.decide(ctx)).actions, view_gain=gains)


def initial_views(ctx: StepContext) -> torch.Tensor:
    """(R,) long: the initial (prompted) viewpoint id of every row of ``ctx``."""
    return torch.tensor([e.initial_view for e in ctx.episodes], dtype=torch.long, device=ctx.state.device)


class LearnedPolicy:
    """Drives an :class:`ActionPolicy` from the state, the observed and available masks and
    the initial view only.

    ``greedy=True`` (evaluation): Stop if p_stop >= 0.5, else the best unseen view.
    ``greedy=False`` (GRPO rollouts): sample the joint distribution with ``generator``.
    """

    def __init__(self, policy: ActionPolicy, greedy: bool = True, generator: torch.Generator | None = None):
        self.policy, self.greedy, self.generator = policy, greedy, generator

    def decide(self, ctx: StepContext) -> Decision:
        out = self.policy.evaluate(ctx.state, ctx.observed, ctx.available, initial_views(ctx),
                                   greedy=self.greedy, generator=self.generator)
        return Decision(out.actions, out.log_prob)

"""The gain-cost step reward of SPEC §9, its movement-aware variant, and return-to-go.

A trajectory with T observations (the initial one included) has IoUs ``u_1..u_T``,
normalized centre distances ``rho_1..rho_T`` (centre distance / satellite diagonal) and
viewpoints ``v_1..v_T``.  Its decisions are ``d_1..d_{T-1} = Continue`` and, when the
policy stopped, ``d_T = Stop``; an episode ended by the 7-observation limit (or by having
no view left) has no decision after its last observation.  Rewards, one per decision:

* Stop: 0
* Continue with ``u_t^max == 0`` and ``u_{t+1} == 0`` (and the Δρ fallback on):
  ``Δρ_t - cost_t`` with ``Δρ_t = min_{k<=t} rho_k - rho_{t+1}``
* otherwise: ``(u_{t+1} - u_t^max) - cost_t`` with ``u_t^max = max_{k<=t} u_k``

``gain_over="last"`` (ours) measures each gain against the current answer instead: ``u_t``
for ``u_t^max`` and ``rho_t`` for ``rho_t^min``.  The agent answers with its last box, and
over a trajectory that reward telescopes to ``u_T - u_1 - sum(cost)``, exactly what the
evaluation scores.  SPEC's best-so-far baseline makes every view after a lucky one pay for
that luck: on seed 0's demo, random 1-4 views with 3 Continues sum to -0.071 before any cost
while their final IoU gains +0.009 (docs/experiments.md).

``cost_t = lam + lam_move * angle(v_t, v_{t+1})``, the angle flown around the scene centre
in **degrees** (``ViewpointGrid.angle_between_deg``); ``lam_move = 0`` is the paper's flat
cost, so ``lam_move`` is "reward per degree flown".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RewardConfig:
    lam: float = 0.01
    """Flat cost of acquiring one more view (paper: 0.01)."""
    lam_move: float = 0.0
    """Extra cost per degree flown between consecutive viewpoints (0 = the paper's reward)."""
    delta_rho: bool = True
    """Use the centre-distance fallback when both u_t^max and u_{t+1} are 0 (paper ablation)."""
    gain_over: str = "best"
    """``best``: gains over the best IoU so far (SPEC §9); ``last``: over the current answer's (ours)."""

    def __post_init__(self):
        if self.gain_over not in GAIN_OVER:
            raise ValueError(f"gain_over must be one of {', '.join(GAIN_OVER)} (got {self.gain_over!r})")


GAIN_OVER = ("best", "last")


def step_rewards(
    ious: Sequence[float],
    rhos: Sequence[float],
    views: Sequence[int],
    stopped: bool,
    cfg: RewardConfig = RewardConfig(),
    angles_deg: np.ndarray | None = None,
) -> np.ndarray:
    """Rewards of every decision of one trajectory, (T - 1 + stopped,) float64.

    ``ious``, ``rhos``, ``views``: length T, per observation in order.  ``stopped``: the
    policy chose Stop after the last observation.  ``angles_deg``: (M, M) angle between
    viewpoint ids (index id - 1), required when ``cfg.lam_move`` is non-zero.
    """
    u = np.asarray(ious, dtype=np.float64)
    rho = np.asarray(rhos, dtype=np.float64)
    if not (len(u) == len(rho) == len(views)) or len(u) == 0:
        raise ValueError("ious, rhos and views need one entry per observation")
    if cfg.lam_move and angles_deg is None:
        raise ValueError("lam_move needs the viewpoint angle matrix")
    cost = np.full(len(u) - 1, cfg.lam)  # decision t: Continue from observation t+1 to t+2
    if cfg.lam_move:
        v = np.asarray(views, dtype=np.int64)
        cost = cost + cfg.lam_move * np.asarray(angles_deg)[v[:-1] - 1, v[1:] - 1]
    u_ref, rho_ref = gain_reference(u, rho, cfg.gain_over)
    rewards = list(continue_reward(u_ref, u[1:], rho_ref, rho[1:], cost, cfg.delta_rho))
    if stopped:
        rewards.append(0.0)
    return np.asarray(rewards, dtype=np.float64)


def gain_reference(ious, rhos, gain_over: str = "best") -> tuple[np.ndarray, np.ndarray]:
    """What each Continue's gain is measured against: IoUs and centre distances (T,) of one
    trajectory -> (T - 1,) each, the max IoU / min distance so far (``best``) or the current
    ones (``last``)."""
    u, rho = np.asarray(ious, np.float64), np.asarray(rhos, np.float64)
    if gain_over == "best":
        return np.maximum.accumulate(u)[:-1], np.minimum.accumulate(rho)[:-1]
    return u[:-1], rho[:-1]


def continue_reward(u_max, u_next, rho_min, rho_next, cost, delta_rho: bool = True) -> np.ndarray:
    """The reward of Continue decisions, elementwise over arrays of one shape: ``u_max`` =
    the IoU the gain is measured against (the max so far; the current one with
    ``gain_over="last"``), ``u_next`` = IoU after the new view, ``rho_min`` / ``rho_next`` the
    same for the normalized centre distance, ``cost`` = lam (+ lam_move * degrees flown)."""
    u_max, u_next = np.asarray(u_max, np.float64), np.asarray(u_next, np.float64)
    gain = u_next - u_max
    if delta_rho:
        fallback = (u_max == 0) & (u_next == 0)
        gain = np.where(fallback, np.asarray(rho_min, np.float64) - np.asarray(rho_next, np.float64), gain)
    return gain - cost


def returns_to_go(rewards: Sequence[float]) -> np.ndarray:
    """R_t = sum_{k >= t} r_k, (D,) -> (D,) float64."""
    r = np.asarray(rewards, dtype=np.float64)
    return np.cumsum(r[::-1])[::-1].copy()


def episode_rewards(record, cfg: RewardConfig = RewardConfig(), angles_deg: np.ndarray | None = None) -> np.ndarray:
    """:func:`step_rewards` of an engine ``EpisodeRecord`` (needs its ground-truth IoUs);
    one reward per entry of ``record.decisions``."""
    if not record.ious:
        raise ValueError(f"episode {record.episode} has no ground truth, so no reward")
    stopped = record.stop_reason == "policy"
    return step_rewards(record.ious, record.rhos, record.views, stopped, cfg, angles_deg)

"""The paper's metrics (SPEC §10): mIoU, Acc@tau, Avg. Views."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

ACC_THRESHOLDS = (0.25, 0.50)


def summarize(final_ious: Sequence[float], num_views: Sequence[int]) -> dict[str, float]:
    """Aggregate per-episode final IoUs and observation counts (initial view included).

    Returns ``episodes``, ``miou``, ``acc25``, ``acc50``, ``avg_views`` and the standard
    error of the mIoU (``miou_se``) so tables can say how far apart two rows must be.
    """
    ious = np.asarray(final_ious, dtype=np.float64)
    views = np.asarray(num_views, dtype=np.float64)
    if ious.size == 0:
        raise ValueError("no episodes to summarize")
    if ious.shape != views.shape:
        raise ValueError(f"{ious.size} IoUs but {views.size} view counts")
    out = {
        "episodes": int(ious.size),
        "miou": float(ious.mean()),
        "miou_se": float(ious.std(ddof=1) / np.sqrt(ious.size)) if ious.size > 1 else 0.0,
        "avg_views": float(views.mean()),
    }
    for tau in ACC_THRESHOLDS:
        out[f"acc{round(tau * 100)}"] = float((ious >= tau).mean())
    return out


def view_histograms(view_sequences: Sequence[Sequence[int]], num_views: int, max_steps: int = 7):
    """Per step s = 2..max_steps, the share of episodes that chose each viewpoint there.

    Returns ``{step: [share of view 1, ..., share of view M]}`` (shares of the episodes
    that took a step s; steps nobody reached are left out).
    """
    hist: dict[int, list[float]] = {}
    for step in range(2, max_steps + 1):
        counts = np.zeros(num_views, dtype=np.float64)
        for seq in view_sequences:
            if len(seq) >= step:
                counts[seq[step - 1] - 1] += 1
        if counts.sum() > 0:
            hist[step] = (counts / counts.sum()).tolist()
    return hist


def degrees_flown(view_sequences: Sequence[Sequence[int]], angles_deg: np.ndarray) -> np.ndarray:
    """(E,) degrees flown around the scene centre per episode: the sum over consecutive
    viewpoints of ``angles_deg`` (M, M) (``ViewpointGrid.angle_between_deg``; ids from 1)."""
    return np.array([sum(float(angles_deg[a - 1, b - 1]) for a, b in zip(seq[:-1], seq[1:], strict=True))
                     for seq in view_sequences])


def clustered_se(values: Sequence[float], groups: Sequence[str]) -> float:
    """Standard error of ``mean(values)`` when episodes of one group (scene) are correlated:
    the cluster-robust estimate sqrt(S / (S - 1) * sum_s (sum_{i in s} (x_i - mean))^2) / n
    over the S groups; 0 with fewer than two groups."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("no values")
    names, idx = np.unique(np.asarray(groups), return_inverse=True)
    if len(names) < 2:
        return 0.0
    sums = np.bincount(idx, weights=x - x.mean(), minlength=len(names))
    return float(np.sqrt(len(names) / (len(names) - 1) * np.sum(sums**2)) / x.size)


def paired_difference(a: Sequence[float], b: Sequence[float], groups: Sequence[str]) -> dict[str, float]:
    """``mean(a - b)`` of two policies on the same episodes (aligned), with the scene-clustered
    standard error and a 95% interval (normal approximation): {diff, se, lo, hi}."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    se = clustered_se(d, groups)
    return {"diff": float(d.mean()), "se": se, "lo": float(d.mean() - 1.96 * se),
            "hi": float(d.mean() + 1.96 * se)}

"""Policy names of ``activegeo eval --policy`` -> engine policy objects (SPEC §10).

``passive``, ``fixed-k`` (with ``k`` in 1..4 or ``random``), ``random``, ``best-order``
(one state-independent order chosen on train), ``oracle`` (greedy, uses ground truth: a
reference, never a method), or the path of a trained policy run (SFT or GRPO).
"""

from __future__ import annotations

from pathlib import Path

from activegeo.data.dataset import GeoDataset
from activegeo.models.feature_cache import FeatureCache
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.rollout.policies import (
    FixedKPolicy,
    LearnedPolicy,
    OraclePolicy,
    PassivePolicy,
    RandomPolicy,
    choose_best_order,
)
from activegeo.utils.errors import UserError
from activegeo.utils.precision import resolve_precision

BUILTIN = ("passive", "fixed-k", "random", "best-order", "oracle")
BEST_ORDER_TRAIN_EPISODES = 1000


def parse_k(k: str | int) -> int | str:
    if str(k) == "random":
        return "random"
    try:
        value = int(k)
    except ValueError:
        raise UserError(f"--k must be 1..4 or 'random' (got {k!r})") from None
    if not 1 <= value <= 7:
        raise UserError(f"--k must be 1..7 or 'random' (got {k!r})")
    return value


def make_policy(name: str, loc=None, tokenizer=None, data_root: str | Path | None = None,
                k: str | int = 2, seed: int = 0, prompt: str = "P+B+L",
                oracle_stop_iou: float = 0.70, oracle_min_gain: float = 0.015,
                pose_prior: bool = False, epipolar: bool = False, view_tracks: float = 0.0,
                precision: str = "auto"):
    """-> (engine policy, description dict for metrics.json).  ``pose_prior``, ``epipolar``,
    ``view_tracks`` and ``precision`` are the evaluation's (:func:`activegeo.eval.run.evaluate`):
    ``best-order`` chooses its order on train episodes run the same way."""
    if name == "passive":
        return PassivePolicy(), {"policy": "passive"}
    if name == "fixed-k":
        kk = parse_k(k)
        return FixedKPolicy(kk), {"policy": f"fixed-{kk}", "k": kk}
    if name == "random":
        return RandomPolicy(seed=seed), {"policy": "random"}
    if name == "oracle":
        return (OraclePolicy(oracle_stop_iou, oracle_min_gain),
                {"policy": "oracle", "stop_iou": oracle_stop_iou, "min_gain": oracle_min_gain})
    if name == "best-order":
        return _best_order(loc, tokenizer, data_root, prompt, pose_prior, epipolar, view_tracks, precision)
    run = Path(name)
    if not run.is_dir():
        raise UserError(f"--policy must be one of {', '.join(BUILTIN)} or a policy run folder", name)
    policy, _ = load_trained_policy(run)
    return LearnedPolicy(policy, greedy=True), {"policy": str(run), "learned": True}


def _best_order(loc, tokenizer, data_root, prompt, pose_prior, epipolar, view_tracks, precision):
    """Choose the order on (a seeded subset of) the train split, never on the reported split,
    with the evaluation's priors and precision."""
    from activegeo.eval.run import engine_inputs, subsample

    train = GeoDataset(data_root, "train")
    eps = subsample(train.episodes, BEST_ORDER_TRAIN_EPISODES)
    device = next(loc.parameters()).device
    precision = resolve_precision(precision, device)
    cache = FeatureCache(loc, train, device, precision=precision)
    specs, batch, sat_px, priors = engine_inputs(train, loc, tokenizer, eps, prompt, pose_prior, epipolar, view_tracks)
    best = choose_best_order(loc, cache, specs, batch, sat_px, precision=precision, **priors)
    return best.policy(), {"policy": "best-order", "order": best.order, "num_views": best.num_views,
                           "train_miou_by_views": best.miou_by_views}

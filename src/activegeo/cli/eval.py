"""``activegeo eval``: one policy on one split and prompt setting -> metrics.json + JSONL;
one flag per field of :class:`~activegeo.eval.run.EvalConfig`."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from activegeo.cli.flags import add_config_flags, given_settings
from activegeo.eval.run import EvalConfig


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a policy (passive, fixed-k, random, best-order, oracle or a trained run)",
        description="Evaluate with the paper's protocol (SPEC §10): at most 7 observations; "
        "writes metrics.json, episodes.jsonl and eval_config.json to --out.",
    )
    add_config_flags(p, EvalConfig)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from activegeo.data.dataset import GeoDataset
    from activegeo.eval.policies import make_policy
    from activegeo.eval.run import evaluate, write_results
    from activegeo.models.checkpoint import load_trained_localizer
    from activegeo.models.feature_cache import FeatureCache
    from activegeo.models.prompt_encoder import parse_prompt_spec
    from activegeo.utils.config import without_unset
    from activegeo.utils.precision import resolve_precision

    cfg = dataclasses.replace(EvalConfig(), **given_settings(args, EvalConfig))
    parse_prompt_spec(cfg.prompt)
    t0 = time.time()
    loc, tok, _ = load_trained_localizer(cfg.localizer)
    ds = GeoDataset(cfg.data, cfg.split)
    policy, desc = make_policy(cfg.policy, loc, tok, cfg.data, cfg.k, cfg.seed, cfg.prompt,
                               pose_prior=cfg.pose_prior, epipolar=cfg.epipolar, view_tracks=cfg.view_tracks,
                               precision=cfg.precision)
    device = next(loc.parameters()).device
    precision = resolve_precision(cfg.precision, device)
    cache = FeatureCache(loc, ds, device, disk_dir=cfg.cache_dir, max_in_memory=cfg.max_cached_scenes,
                         precision=precision)
    metrics, records = evaluate(loc, tok, ds, policy, cfg.prompt, cache=cache, batch_size=cfg.batch_size,
                                max_episodes=cfg.max_episodes, precision=precision, pose_prior=cfg.pose_prior,
                                epipolar=cfg.epipolar, view_tracks=cfg.view_tracks)
    config = without_unset({"split": cfg.split, "prompt": cfg.prompt, "localizer": cfg.localizer,
                            "data": cfg.data, "seed": cfg.seed, "batch_size": cfg.batch_size,
                            "precision": cfg.precision, "precision_resolved": precision,
                            "max_episodes": cfg.max_episodes, "pose_prior": cfg.pose_prior,
                            "epipolar": cfg.epipolar, "view_tracks": cfg.view_tracks, **desc})
    metrics = {"split": cfg.split, "prompt": cfg.prompt, **desc, **metrics,
               "seconds": round(time.time() - t0, 2)}
    path = write_results(Path(cfg.out), metrics, records, config)
    print(f"{desc['policy']} on {cfg.split} ({cfg.prompt}): mIoU {metrics['miou']:.3f}  "
          f"Acc@.25 {metrics['acc25']:.3f}  Acc@.50 {metrics['acc50']:.3f}  "
          f"views {metrics['avg_views']:.2f}  ({metrics['episodes']} episodes) -> {path}")
    return 0

"""``activegeo eval``: one policy on one split and prompt setting -> metrics.json + JSONL."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a policy (passive, fixed-k, random, best-order, oracle or a trained run)",
        description="Evaluate with the paper's protocol (SPEC §10): at most 7 observations; "
        "writes metrics.json, episodes.jsonl and eval_config.json to --out.",
    )
    p.add_argument("--localizer", required=True, help="localizer run folder")
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument("--split", default="test")
    p.add_argument("--prompt", default="P+B+L", help="P, B, L or a '+'-joined mix")
    p.add_argument("--policy", default="passive",
                   help="passive | fixed-k | random | best-order | oracle | a policy run folder")
    p.add_argument("--k", default="2", help="fixed-k: 1..4 or 'random' (uniform in 1..4)")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=256, help="episodes stepped together (1 = one at a time)")
    p.add_argument("--max-episodes", type=int, help="a seeded random subset of the split's episodes")
    p.add_argument("--cache-dir", help="spill encoded scene features to this folder (reused across runs)")
    p.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16", "fp16"],
                   help="the localizer's forward precision (auto: bf16 where the hardware has fast bf16)")
    p.add_argument("--max-cached-scenes", type=int,
                   help="scenes kept in memory at once (least recently used go to --cache-dir or are re-encoded)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from activegeo.data.dataset import GeoDataset
    from activegeo.eval.policies import make_policy
    from activegeo.eval.run import evaluate, write_results
    from activegeo.models.checkpoint import load_trained_localizer
    from activegeo.models.feature_cache import FeatureCache
    from activegeo.models.prompt_encoder import parse_prompt_spec
    from activegeo.utils.precision import resolve_precision

    parse_prompt_spec(args.prompt)
    t0 = time.time()
    loc, tok, _ = load_trained_localizer(args.localizer)
    ds = GeoDataset(args.data, args.split)
    policy, desc = make_policy(args.policy, loc, tok, args.data, args.k, args.seed, args.prompt)
    device = next(loc.parameters()).device
    precision = resolve_precision(args.precision, device)
    cache = FeatureCache(loc, ds, device, disk_dir=args.cache_dir, max_in_memory=args.max_cached_scenes,
                         precision=precision)
    metrics, records = evaluate(loc, tok, ds, policy, args.prompt, cache=cache, batch_size=args.batch_size,
                                max_episodes=args.max_episodes, precision=precision)
    config = {"split": args.split, "prompt": args.prompt, "localizer": args.localizer,
              "data": args.data, "seed": args.seed, "batch_size": args.batch_size,
              "precision": args.precision, "precision_resolved": precision,
              "max_episodes": args.max_episodes, **desc}
    metrics = {"split": args.split, "prompt": args.prompt, **desc, **metrics,
               "seconds": round(time.time() - t0, 2)}
    path = write_results(Path(args.out), metrics, records, config)
    print(f"{desc['policy']} on {args.split} ({args.prompt}): mIoU {metrics['miou']:.3f}  "
          f"Acc@.25 {metrics['acc25']:.3f}  Acc@.50 {metrics['acc50']:.3f}  "
          f"views {metrics['avg_views']:.2f}  ({metrics['episodes']} episodes) -> {path}")
    return 0

"""Batched vs one-episode-at-a-time active evaluation on the same episodes (SPEC §10).

    python benchmarks/eval_throughput.py --data data/demo --localizer runs/demo/runs/multiview \
        [--policy runs/demo/runs/grpo-lam0.01] [--episodes 512] [--threads 2]

Without ``--localizer`` a freshly initialized default localizer is used; without ``--policy``,
fixed-k with k uniform in 1..4.  Both modes run through the same engine; the features are
cached once beforehand so the figure is about stepping episodes, not about encoding. Checks
the agreement SPEC §10 asks for (same decisions on >= 99.9% of steps, metrics within 1e-3)
and prints the speed ratio last.
"""

from __future__ import annotations

import argparse
import time

import torch
from bench_localizer import trained_or_untrained

from activegeo.data.dataset import GeoDataset
from activegeo.eval.policies import make_policy
from activegeo.eval.run import evaluate, subsample
from activegeo.models.feature_cache import FeatureCache


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--localizer")
    ap.add_argument("--policy", default="fixed-k")
    ap.add_argument("--prompt", default="P+B+L")
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ds = GeoDataset(args.data, args.split)
    loc, tok = trained_or_untrained(ds, args.localizer)
    policy, desc = make_policy(args.policy, loc, tok, args.data, k="random", prompt=args.prompt)
    episodes = subsample(ds.episodes, args.episodes)
    cache = FeatureCache(loc, ds, "cpu")
    cache.get_many(sorted({e.scene for e in episodes}))

    def timed(batch_size):
        t0 = time.perf_counter()
        metrics, records = evaluate(loc, tok, ds, policy, args.prompt, cache=cache, batch_size=batch_size,
                                    episodes=episodes)
        return time.perf_counter() - t0, metrics, records

    t_batch, m_batch, r_batch = timed(args.batch_size)
    t_one, m_one, r_one = timed(1)
    steps = sum(len(r.views) for r in r_one)
    same = sum(sum(a == b for a, b in zip(x.views, y.views, strict=False)) for x, y in zip(r_batch, r_one, strict=True))
    agree = same / steps
    worst = max(abs(m_batch[k] - m_one[k]) for k in ("miou", "acc25", "acc50", "avg_views"))
    print(f"policy {desc['policy']}, {len(episodes)} episodes, {steps} observations, threads {args.threads}")
    print(f"batched ({args.batch_size}): {t_batch:.2f} s   one at a time: {t_one:.2f} s")
    print(f"same decisions on {100 * agree:.2f}% of steps; largest metric difference {worst:.2e}")
    if agree < 0.999 or worst > 1e-3:
        raise SystemExit("batched and one-at-a-time evaluation disagree beyond SPEC §10's bounds")
    print(f"speed ratio {t_one / t_batch:.1f}x")


if __name__ == "__main__":
    main()

"""Steps per second: ActiveGeoVectorEnv against SyncVectorEnv of single ActiveGeoEnvs.

    python benchmarks/vector_env.py --data data/demo [--localizer runs/demo/runs/multiview] \
        [--split test] [--num-envs 64] [--steps 100] [--threads 1]

Both run the same episodes (env j takes ``episodes[j::N]`` in order) and the same actions
(a seeded random legal action per env, Stop with probability 0.3), so they must return the
same rewards up to float rounding; the script checks that and prints the speed ratio last.  Without
``--localizer`` a freshly initialized default localizer is used.  Every scene is encoded
into the shared feature cache beforehand: the figure is about stepping, not encoding.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from bench_localizer import trained_or_untrained
from gymnasium.vector import SyncVectorEnv

from activegeo.data.dataset import GeoDataset
from activegeo.env import ActiveGeoEnv, ActiveGeoVectorEnv
from activegeo.eval.run import episode_specs, prompt_batch, subsample
from activegeo.models.feature_cache import FeatureCache


def _actions(rng: np.random.Generator, masks: np.ndarray) -> np.ndarray:
    """A random legal viewpoint per env, or Stop (0) with probability 0.3."""
    views = [np.flatnonzero(m[1:]) + 1 for m in masks]
    return np.array([0 if len(v) == 0 or rng.random() < 0.3 else int(rng.choice(v)) for v in views])


def _run(env, steps: int, seed: int) -> tuple[float, float, float]:
    """-> (wall seconds, CPU seconds of this process, sum of rewards) of ``steps`` vector
    steps after a reset.  CPU time is the steadier figure on a shared machine."""
    rng = np.random.default_rng(seed)
    t0, c0 = time.perf_counter(), time.process_time()
    _, info = env.reset(seed=seed)
    total = 0.0
    for _ in range(steps):
        _, rewards, _, _, info = env.step(_actions(rng, info["action_mask"]))
        total += float(np.sum(rewards))
    return time.perf_counter() - t0, time.process_time() - c0, total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--localizer")
    ap.add_argument("--prompt", default="P+B+L")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=2048, help="a seeded subset of the split's episodes")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a loaded machine 2 threads made every small op ~100x slower)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ds = GeoDataset(args.data, args.split)
    loc, tok = trained_or_untrained(ds, args.localizer)
    episodes = subsample(ds.episodes, args.episodes)
    specs, prompt = episode_specs(ds, episodes), prompt_batch(ds, episodes, tok, args.prompt)
    sat_px = int(ds.load_satellite(episodes[0].scene).shape[1])
    cache = FeatureCache(loc, ds, "cpu")
    t0 = time.perf_counter()
    cache.get_many(sorted({e.scene for e in episodes}))
    print(f"encoded {len(cache)} scenes in {time.perf_counter() - t0:.1f} s (not timed below)")

    n = args.num_envs
    vec = ActiveGeoVectorEnv(loc, cache, specs, prompt, sat_px, num_envs=n, sequential=True)
    index = [torch.arange(j, len(specs), n) for j in range(n)]
    sync = SyncVectorEnv([lambda i=i: ActiveGeoEnv(loc, cache, [specs[k] for k in i], prompt.take(i), sat_px,
                                                   sequential=True) for i in index])
    t_vec, c_vec, r_vec = _run(vec, args.steps, seed=0)
    t_sync, c_sync, r_sync = _run(sync, args.steps, seed=0)
    env_steps = n * args.steps
    print(f"{n} envs x {args.steps} steps = {env_steps} env steps, split {args.split}, prompt {args.prompt}, "
          f"threads {args.threads}")
    for name, t, c in (("ActiveGeoVectorEnv", t_vec, c_vec), ("SyncVectorEnv", t_sync, c_sync)):
        print(f"{name}: wall {t:.2f} s ({env_steps / t:.0f} steps/s), CPU {c:.2f} s ({env_steps / c:.0f} steps/s)")
    print(f"sum of rewards: vector {r_vec:.6f}, sync {r_sync:.6f}")
    if abs(r_vec - r_sync) > 1e-5 * env_steps:  # float noise only: batched and single decodes round apart
        raise SystemExit("the two envs disagree on the same episodes and actions")
    print(f"speed ratio {t_sync / t_vec:.1f}x wall, {c_sync / c_vec:.1f}x CPU")

if __name__ == "__main__":
    main()

"""Training throughput: FLOPs, seconds and matmul-peak utilization of every stage, fp32 vs bf16.

    python benchmarks/train_throughput.py --data data/demo [--steps 10] [--threads 2] [--batch-size 32]

At the demo's sizes (``--batch-size`` and ``--model KEY=VALUE`` try others) (fresh seeded weights: speed does not depend on what was learned),
for the base (stage-0) training step (cold, and with the frozen encoder's satellite
embeddings already cached as late in training), the multi-view (stage-1) step, an SFT step, a GRPO
rollout batch (one engine batch of G = 32 sampled trajectories for 8 initial episodes) and
a batched evaluation (256 episodes, fixed 2 views): FLOPs per step counted by
``torch.utils.flop_counter.FlopCounterMode`` (matmuls and convolutions, forward and
backward), seconds per step (median over ``--steps`` warm steps) in fp32 and under bf16
autocast, and the utilization = FLOPs / seconds / the matmul peak of the same dtype,
measured in the same run (square matmuls, n = 1024 and 2048, best of both).  The last line
is the base training step's utilization at the project's default precision (``auto``), cold.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from activegeo.cli.flags import key_value_pairs
from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset
from activegeo.eval.run import episode_specs, prompt_batch, subsample
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.tokenizer import WordTokenizer
from activegeo.pipeline import merge_reid
from activegeo.policy.policy import ActionPolicy, PolicyConfig, sft_loss
from activegeo.rollout.engine import run_episodes
from activegeo.rollout.policies import FixedKPolicy
from activegeo.train import localizer as trainer
from activegeo.train.common import DistContext
from activegeo.train.grpo import GroupSampler
from activegeo.train.localizer import preset
from activegeo.train.sat_embeddings import SatelliteEmbeddingCache
from activegeo.utils.precision import autocast, resolve_precision
from activegeo.utils.seeding import derive_seed


def matmul_peak(dtype: torch.dtype) -> float:
    """Best FLOP/s of square ``dtype`` matmuls (n = 1024, 2048) on this machine now."""
    best = 0.0
    for n in (1024, 2048):
        a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
        for _ in range(2):
            a @ b
        reps = 8 if n == 1024 else 3
        t0 = time.perf_counter()
        for _ in range(reps):
            a @ b
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t0))
    return best


def timed(fn, steps: int) -> float:
    """Median seconds of ``fn(i)`` over ``steps`` calls after two warm-up calls."""
    fn(-2)
    fn(-1)
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def flops_of(fn) -> int:
    """FLOPs of a warm ``fn(0)`` (after one uncounted call: a cache is filled by then)."""
    fn(0)
    with FlopCounterMode(display=False) as counter:
        fn(0)
    return counter.get_total_flops()


class Stages:
    """The five measured stages on one dataset, each as ``fn(precision) -> step(i)``."""

    def __init__(self, data: str, encoder: str | None, model: dict | None = None, batch_size: int | None = None):
        self.ctx = DistContext()
        self.train = GeoDataset(data, "train")
        self.samples = TargetViewDataset(self.train)
        self.cfg = dataclasses.replace(merge_reid(preset("demo", "single"), "single"), data=data, out="unused")
        if batch_size:
            self.cfg = dataclasses.replace(self.cfg, batch_size=batch_size)
        tok = WordTokenizer.build(t.text for t in self.train.targets if t.text)
        settings = {**self.cfg.model, **trainer._image_sizes(self.train), "vocab_size": tok.vocab_size}
        if encoder:  # its shape; without one the encoder keeps its random weights of the default shape
            settings = trainer._reid_settings({**settings, "reid_encoder": encoder})[1]
        settings.update(model or {})
        torch.manual_seed(0)
        self.loc = trainer.build_model(**settings)
        self.tok = tok
        self.mv_cfg = dataclasses.replace(merge_reid(preset("demo", "multiview"), "multiview"), data=data,
                                          out="unused")
        if batch_size:
            self.mv_cfg = dataclasses.replace(self.mv_cfg, batch_size=batch_size)
        self.scenes = self.train.scenes[:40]
        self.cache = FeatureCache(self.loc, self.train, "cpu")
        self.cache.get_many(self.scenes)
        self.mv_samples = TargetViewDataset(self.train)
        keep = set(self.scenes)
        self.mv_samples.samples = [s for s in self.mv_samples.samples if s[0] in keep]
        self.policy = ActionPolicy(PolicyConfig(state_dim=self.loc.state_dim, num_views=self.train.num_views))
        test = GeoDataset(data, "train")
        eps = [e for e in test.episodes if e.scene in keep]
        self.eval_eps = subsample(eps, 256)
        self.eval_specs = episode_specs(test, self.eval_eps)
        self.eval_prompt = prompt_batch(test, self.eval_eps, tok, "P+B+L")
        self.sat_px = int(test.load_satellite(self.eval_eps[0].scene).shape[1])

    def _opt_step(self, params, loss, opt):
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def base(self, precision: str, cached: bool = False):
        """The trainer's base step; ``cached``: with the trainer's satellite-embedding cache
        already holding every satellite of the step (two batches, repeated), as it does for
        ~99% of them by the end of the demo's 3,500 steps (16k distinct satellites)."""
        params = trainer._trainable(self.loc, "single", False)
        self.loc.train()
        opt = torch.optim.AdamW(params, lr=1e-4)
        g = torch.Generator()
        sat_cache = SatelliteEmbeddingCache(self.loc.sat_encoder) if cached else None

        def step(i):
            batch = 100 + (i % 2 if cached else i)
            g.manual_seed(batch)  # the trainer reseeds the augmentation per step too
            terms = trainer._single_step(self.cfg, self.loc, self.samples, self.tok, batch, self.ctx,
                                         g, precision, sat_cache)
            self._opt_step(params, terms["loss"], opt)
        return step

    def base_cached(self, precision: str):
        return self.base(precision, cached=True)

    def multiview(self, precision: str):
        params = trainer._trainable(self.loc, "multiview", False)
        self.loc.train()
        opt = torch.optim.AdamW(params, lr=1e-5)

        def step(i):
            terms = trainer._multiview_step(self.mv_cfg, self.loc, self.mv_samples, self.tok, self.cache,
                                            i + 100, self.ctx, precision)
            self._opt_step(params, terms["loss"], opt)
        return step

    def sft(self, precision: str):
        opt = torch.optim.AdamW(self.policy.parameters(), lr=1e-4)
        g = torch.Generator().manual_seed(0)
        b, m = 256, self.train.num_views
        state = torch.randn(b, self.loc.state_dim, generator=g)
        observed = torch.zeros(b, m, dtype=torch.bool)
        observed[:, 0] = True
        available = torch.ones(b, m, dtype=torch.bool)
        actions = torch.randint(0, m, (b,), generator=g) + (torch.rand(b, generator=g) > 0.8).long()

        def step(i):
            with autocast(precision):
                loss, _ = sft_loss(self.policy, state, observed, available, actions.clamp(max=m))
            self._opt_step(list(self.policy.parameters()), loss.float(), opt)
        return step

    def grpo_rollout(self, precision: str):
        # rollouts and evaluations take no gradient (and FlopCounterMode's module tracker needs none)
        self.loc.eval().requires_grad_(False)
        self.policy.requires_grad_(False)
        specs, group = self.eval_specs[:8], 32
        rep = [i for i in range(len(specs)) for _ in range(group)]
        prompt = self.eval_prompt.take(torch.tensor(rep))

        def step(i):
            gens = {s.episode: torch.Generator().manual_seed(derive_seed(0, "bench", i, s.episode)) for s in specs}
            with torch.no_grad():
                run_episodes(self.loc, self.cache, [specs[j] for j in rep], prompt, GroupSampler(self.policy, gens),
                             self.sat_px, batch_size=len(rep), precision=precision)
        return step

    def evaluation(self, precision: str):
        self.loc.eval()

        def step(i):
            with torch.no_grad():
                run_episodes(self.loc, self.cache, self.eval_specs, self.eval_prompt, FixedKPolicy(2), self.sat_px,
                             batch_size=256, precision=precision)
        return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a demo dataset (activegeo data build --preset demo)")
    ap.add_argument("--encoder", help="a trained encoder run (default: a random one of the same shape)")
    ap.add_argument("--batch-size", type=int, help="the base and multi-view steps' batch (default: the demo's, 32)")
    ap.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                    help="a localizer setting other than the demo's (models.localizer.DEFAULTS), e.g. d=128")
    ap.add_argument("--stages", default="all",
                    help="comma-separated subset: base,base_cached,multiview,sft,grpo_rollout,evaluation")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not Path(args.data, "manifest.json").is_file():
        raise SystemExit(f"{args.data}: not a dataset (no manifest.json)")
    peaks = {"fp32": matmul_peak(torch.float32), "bf16": matmul_peak(torch.bfloat16)}
    print(f"matmul peak, {args.threads} threads: fp32 {peaks['fp32'] / 1e9:.0f} GFLOP/s, "
          f"bf16 {peaks['bf16'] / 1e9:.0f} GFLOP/s ({peaks['bf16'] / peaks['fp32']:.1f}x)")
    stages = Stages(args.data, args.encoder, key_value_pairs(args.model), args.batch_size)
    b = stages.cfg.batch_size
    names = {"base": f"base step (stage 0, batch {b})",
             "base_cached": "  the same, satellite embeddings cached", "multiview": f"multi-view step (stage 1, batch {b})",
             "sft": "SFT step (batch 256)", "grpo_rollout": "GRPO rollout batch (8 x 32)",
             "evaluation": "batched evaluation (256 eps, 2 views)"}
    if args.stages != "all":
        wanted = args.stages.split(",")
        if unknown := set(wanted) - set(names):
            raise SystemExit(f"--stages: unknown {sorted(unknown)} (choose from {sorted(names)})")
        names = {k: v for k, v in names.items() if k in wanted}
    print(f"{'stage':<40}{'GFLOP':>8}{'fp32 s':>9}{'bf16 s':>9}{'speed-up':>9}{'fp32 util':>11}{'bf16 util':>11}")
    results = {}
    for key, label in names.items():
        flops = flops_of(getattr(stages, key)("fp32"))
        secs = {p: timed(getattr(stages, key)(p), args.steps) for p in ("fp32", "bf16")}
        util = {p: flops / secs[p] / peaks[p] for p in secs}
        results[key] = (flops, secs, util)
        print(f"{label:<40}{flops / 1e9:>8.2f}{secs['fp32']:>9.4f}{secs['bf16']:>9.4f}"
              f"{secs['fp32'] / secs['bf16']:>8.2f}x{util['fp32']:>10.1%}{util['bf16']:>11.1%}")
    if "base" not in results:
        return
    default = resolve_precision("auto")
    flops, secs, util = results["base"]
    print(f"base training step at the default precision ({default}): {util[default]:.1%} of the {default} "
          f"matmul peak ({flops / secs[default] / 1e9:.0f} GFLOP/s)")


if __name__ == "__main__":
    main()

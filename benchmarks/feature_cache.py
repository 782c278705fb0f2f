"""One oracle-style step with and without the feature cache.

A state has seen its initial view; the oracle scores every unseen view at once: Q_t is
expanded over the candidates, updated with each candidate's view tokens (Attn_mv) and
decoded.  Without the cache the step must encode the satellite and every candidate image;
with it, it looks the tokens up.  Both paths must give the same boxes (within 1e-5).

    PYTHONPATH=src python benchmarks/feature_cache.py [--data DIR --split test] [--threads 1]
    PYTHONPATH=src python benchmarks/feature_cache.py --backbone dinov2-s --uav-px 224 --sat-px 448

Without ``--data`` it uses random images held in memory (so the uncached path pays for
encoding only, not for reading files), of the demo sizes unless ``--uav-px/--sat-px`` say
otherwise.  ``--backbone dinov2-s`` swaps the small CNN for a randomly initialized DINOv2
ViT-S/14 (the paper's encoder size, built locally, nothing downloaded): the cache's value
grows with the encoder's cost.  The last line is the speed ratio.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import torch

from activegeo.models.feature_cache import FeatureCache, images_to_tensor
from activegeo.models.localizer import build_localizer
from activegeo.models.prompt_encoder import PromptBatch


class RandomReader:
    """GeoDataset reader API over random uint8 images in memory."""

    def __init__(self, num_views: int, uav_px: int, sat_px: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.num_views = num_views
        self.scenes = ["s0"]
        self._sat = rng.integers(0, 256, (sat_px, sat_px, 3), dtype=np.uint8)
        self._views = rng.integers(0, 256, (num_views, uav_px, uav_px, 3), dtype=np.uint8)

    def load_satellite(self, scene):
        return self._sat

    def load_view(self, scene, view_id):
        return self._views[view_id - 1]

    def available_views(self, scene):
        return np.ones(self.num_views, dtype=bool)


def _random_vit_s(folder: str) -> str:
    """A randomly initialized DINOv2 ViT-S/14 saved to ``folder`` (needs ``transformers``)."""
    from transformers import Dinov2Config, Dinov2Model

    cfg = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6,
                       intermediate_size=1536, patch_size=14, image_size=518)
    Dinov2Model(cfg).save_pretrained(folder)
    return folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="dataset root (default: random in-memory images)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--backbone", choices=("cnn", "dinov2-s"), default="cnn")
    ap.add_argument("--uav-px", type=int, default=64, help="random images: UAV side")
    ap.add_argument("--sat-px", type=int, default=128, help="random images: satellite side")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.data:
        from activegeo.data.dataset import GeoDataset

        reader = GeoDataset(args.data, args.split)
        scene = reader.scenes[0]
        uav_px = reader.load_view(scene, int(np.flatnonzero(reader.available_views(scene))[0]) + 1).shape[0]
        sat_px = reader.load_satellite(scene).shape[0]
    else:
        uav_px, sat_px = args.uav_px, args.sat_px
        reader = RandomReader(54, uav_px, sat_px)
        scene = "s0"
    backbone = {}
    if args.backbone == "dinov2-s":
        backbone = {"image_backbone": "dinov2", "dinov2_path": _random_vit_s(tempfile.mkdtemp())}
    loc = build_localizer(uav_px=uav_px, sat_px=sat_px, vocab_size=100, **backbone).eval()
    avail = np.asarray(reader.available_views(scene))
    ids = [v for v in range(1, reader.num_views + 1) if avail[v - 1]]
    initial, cands = ids[0], ids[1:]
    prompt = PromptBatch(torch.tensor([[0.5, 0.5]]), torch.tensor([True]), torch.tensor([[0.4, 0.4, 0.6, 0.6]]),
                         torch.tensor([True]), torch.tensor([[5, 6, 7]]), torch.zeros(1, 3, dtype=torch.bool),
                         torch.tensor([True]))
    cache = FeatureCache(loc, reader, "cpu")
    with torch.no_grad():
        feats = cache.get(scene)
        tokens, pad = loc.encode_prompt(prompt)
        q = loc.init_query(tokens, pad, feats.views[initial - 1][None])
        k = len(cands)
        qk, padk = q.expand(k, -1, -1), pad.expand(k, -1)
        index = torch.tensor(cands) - 1

        def cached():
            f = cache.get(scene)
            return loc.decode(loc.update_query(qk, padk, f.views[index]), padk, f.sat[None])

        def uncached():
            sat = loc.encode_satellite(images_to_tensor([reader.load_satellite(scene)], "cpu"))
            views = loc.encode_views(images_to_tensor([reader.load_view(scene, v) for v in cands], "cpu"))
            return loc.decode(loc.update_query(qk, padk, views), padk, sat)

        a, b = cached(), uncached()
        for key in a:
            diff = (a[key] - b[key]).abs().max().item()
            assert diff <= 1e-5, f"{key} differs by {diff}"

        def timed(fn):
            runs = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                fn()
                runs.append(time.perf_counter() - t0)
            return statistics.median(runs)

        t_cached, t_uncached = timed(cached), timed(uncached)
    print(f"backbone {args.backbone}, candidates {k}, UAV {uav_px} px, satellite {sat_px} px, "
          f"threads {args.threads}")
    print(f"cached   {t_cached * 1e3:.2f} ms per step")
    print(f"uncached {t_uncached * 1e3:.2f} ms per step (outputs equal within 1e-5)")
    print(f"speed ratio {t_uncached / t_cached:.1f}x")


if __name__ == "__main__":
    main()

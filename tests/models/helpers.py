"""Tiny localizers, prompts and an in-memory reader for the model tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import checkpoint_dir, save_localizer
from activegeo.models.localizer import build_localizer
from activegeo.models.prompt_encoder import PromptBatch
from activegeo.models.tokenizer import WordTokenizer
from activegeo.train.common import publish_checkpoint

TINY = dict(d=32, heads=2, ffn=64, num_queries=4, decoder_layers=1, uav_px=32, sat_px=48,
            vocab_size=20, cnn_widths=[8, 16, 16], max_text_len=8, fourier_freqs=4)


def tiny_localizer(seed: int = 0, **kw):
    torch.manual_seed(seed)
    return build_localizer(**{**TINY, **kw})


def random_prompt(b: int, seed: int = 0, text_len: int = 5, vocab: int = 20) -> PromptBatch:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(b, 2, generator=g) * 0.5
    box = torch.cat([xy, xy + 0.3], dim=1)
    lengths = torch.randint(0, text_len + 1, (b,), generator=g)
    pad = torch.arange(text_len)[None, :] >= lengths[:, None]
    ids = torch.randint(2, vocab, (b, text_len), generator=g).masked_fill(pad, 0)
    has_text = lengths > 0
    has_point = torch.rand(b, generator=g) < 0.7
    has_box = ~(has_point | has_text) | (torch.rand(b, generator=g) < 0.5)
    return PromptBatch(xy, has_point, box, has_box, ids, pad, has_text)


class MemoryReader:
    """The GeoDataset reader API over random uint8 images held in memory."""

    def __init__(self, scenes, num_views=6, uav_px=32, sat_px=48, seed=0, unavailable=None):
        rng = np.random.default_rng(seed)
        self.scenes, self.num_views = list(scenes), num_views
        self.sat = {s: rng.integers(0, 256, (sat_px, sat_px, 3), dtype=np.uint8) for s in self.scenes}
        self.views = {s: rng.integers(0, 256, (num_views, uav_px, uav_px, 3), dtype=np.uint8) for s in self.scenes}
        self.unavailable = unavailable or {}
        self.loads = 0

    def load_satellite(self, scene):
        self.loads += 1
        return self.sat[scene]

    def load_view(self, scene, view_id):
        self.loads += 1
        return self.views[scene][view_id - 1]

    def available_views(self, scene):
        a = np.ones(self.num_views, dtype=bool)
        for v in self.unavailable.get(scene, []):
            a[v - 1] = False
        return a

DUAL_REID = dict(image_backbone="dual", reid_dim=8, reid_widths=[8, 8, 8], reid_extra_blocks=0)
"""Model settings of a tiny localizer with the re-id encoder (``image_backbone=dual``)."""


def untrained_run(data_root, run, **model) -> Path:
    """A finished localizer run folder at ``run``: seed-0 untrained weights (``model`` settings
    over small defaults) on the dataset's image sizes, with its train split's tokenizer."""
    train = GeoDataset(data_root, "train")
    tok = WordTokenizer.build(t.text for t in train.targets if t.text)
    torch.manual_seed(0)
    settings = dict(d=16, heads=2, ffn=32, num_queries=4, decoder_layers=1, cnn_widths=[8, 8, 16], cnn_extra_blocks=0)
    loc = build_localizer(**{**settings, **model}, vocab_size=tok.vocab_size,
                          uav_px=train.load_view(train.scenes[0], 1).shape[1],
                          sat_px=train.load_satellite(train.scenes[0]).shape[1])
    save_localizer(checkpoint_dir(run, 1), loc, tok)
    publish_checkpoint(run, 1, done=True)
    return Path(run)

"""The localizer a benchmark times: a trained run, or an untrained demo-sized one (speed only)."""

from __future__ import annotations

import torch

from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.localizer import build_localizer
from activegeo.models.tokenizer import WordTokenizer


def trained_or_untrained(ds: GeoDataset, run: str | None):
    """-> (localizer, tokenizer): ``run``'s, or seed-0 untrained weights on ``ds``'s image sizes."""
    if run:
        loc, tok, _ = load_trained_localizer(run)
        return loc, tok
    torch.manual_seed(0)
    tok = WordTokenizer.build(t.text for t in ds.targets if t.text)
    scene = ds.scenes[0]
    loc = build_localizer(uav_px=ds.load_view(scene, 1).shape[1], sat_px=ds.load_satellite(scene).shape[1],
                          vocab_size=tok.vocab_size).eval()
    return loc, tok

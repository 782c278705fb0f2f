"""The localizer a benchmark uses: a trained run, or an untrained demo-sized one (speed only),
and the command line of the benchmarks that probe a trained one on a split's episodes."""

from __future__ import annotations

import argparse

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


def episode_probe_parser(description: str, episodes: int) -> argparse.ArgumentParser:
    """--data, --localizer (a multiview run), --split, --prompt, --episodes, --threads."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--data", required=True)
    ap.add_argument("--localizer", required=True, help="a multiview (or base) localizer run")
    ap.add_argument("--split", default="test")
    ap.add_argument("--prompt", default="P+B+L")
    ap.add_argument("--episodes", type=int, default=episodes)
    ap.add_argument("--threads", type=int, default=2)
    return ap

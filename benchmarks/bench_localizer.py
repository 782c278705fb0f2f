"""The localizer a benchmark uses: a trained run, or an untrained demo-sized one (speed only),
and the command line of the benchmarks that probe a trained one on a split's episodes."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch

from activegeo.data.dataset import GeoDataset
from activegeo.eval.run import subsample
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.localizer import build_localizer
from activegeo.models.tokenizer import WordTokenizer
from activegeo.utils.precision import resolve_precision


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
    """--data, --localizer (a multiview run), --split, --prompt, --episodes, --threads, --precision."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--data", required=True)
    ap.add_argument("--localizer", required=True, help="a multiview (or base) localizer run")
    ap.add_argument("--split", default="test")
    ap.add_argument("--prompt", default="P+B+L")
    ap.add_argument("--episodes", type=int, default=episodes)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", default="auto")
    return ap


def add_prior_flags(ap: argparse.ArgumentParser) -> None:
    """--pose-prior, --epipolar, --view-tracks: the evaluation's priors (all off by default)."""
    ap.add_argument("--pose-prior", action="store_true", help="every decode adds the prompt's pose prior")
    ap.add_argument("--epipolar", action="store_true",
                    help="with --pose-prior: every later view's re-id match adds the prompt's epipolar band")
    ap.add_argument("--view-tracks", type=float, default=0.0,
                    help="with --pose-prior: every later view's re-id match joins the satellite prior at this weight")


@dataclass
class EpisodeProbe:
    """What a probe of :func:`episode_probe_parser`'s arguments works on."""

    loc: object
    tok: object
    ds: GeoDataset
    precision: str
    cache: FeatureCache
    episodes: list


def open_episode_probe(args) -> EpisodeProbe:
    """The trained localizer (eval mode), the split, the resolved precision, a feature cache and the
    seeded episode subset of the evaluation, on ``args.threads`` CPU threads."""
    torch.set_num_threads(args.threads)
    loc, tok, _ = load_trained_localizer(args.localizer)
    loc.eval()
    ds = GeoDataset(args.data, args.split)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    return EpisodeProbe(loc, tok, ds, precision, FeatureCache(loc, ds, "cpu", precision=precision),
                        subsample(ds.episodes, args.episodes))

"""Evaluation runner: a policy x split x prompt setting -> ``metrics.json`` + per-episode JSONL.

All policies go through the one episode engine (``activegeo.rollout.engine``), batched over
episodes; ``batch_size=1`` gives the one-episode-at-a-time loop that SPEC §10 compares with.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from activegeo.data.dataset import Episode, GeoDataset
from activegeo.eval.metrics import clustered_se, degrees_flown, summarize, view_histograms
from activegeo.geometry.pose_prior import pose_prior_for
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.prompt_encoder import PromptBatch, make_prompt_batch, parse_prompt_spec
from activegeo.rollout.engine import EpisodeRecord, EpisodeSpec, run_episodes
from activegeo.utils.config import input_path, output_path
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json, atomic_write_jsonl
from activegeo.utils.precision import resolve_precision

TEST_PROMPTS = ("P", "B", "L", "P+B", "P+L", "B+L", "P+B+L")


@dataclasses.dataclass
class EvalConfig:
    """Settings of one evaluation (``activegeo eval``; saved in ``eval_config.json``)."""

    localizer: str = input_path()
    """Localizer run folder."""
    data: str = input_path()
    """Dataset root."""
    out: str = output_path()
    """Folder for metrics.json, episodes.jsonl and eval_config.json."""
    split: str = "test"
    """Split whose episodes are evaluated."""
    prompt: str = "P+B+L"
    """P, B, L or a '+'-joined mix."""
    policy: str = "passive"
    """passive | fixed-k | random | best-order | oracle | a policy run folder."""
    k: str = "2"
    """fixed-k: 1..4 or 'random' (uniform in 1..4)."""
    seed: int = 0
    """Seed of the random policies and the episode subset."""
    batch_size: int = 256
    """Episodes stepped together (1 = one at a time)."""
    max_episodes: int | None = None
    """A seeded random subset of the split's episodes."""
    cache_dir: str | None = None
    """Spill encoded scene features to this folder (reused across runs)."""
    max_cached_scenes: int | None = None
    """Scenes kept in memory at once (least recently used go to cache_dir or are re-encoded)."""
    precision: str = "auto"
    """The localizer's forward precision: fp32, bf16 or auto (bf16 where the hardware has fast bf16)."""
    pose_prior: bool = False
    """Add the prompt's pose prior to the satellite map (ours, needs a manifest with camera poses):
    where the prompt's pixel of the initial view can lie on the satellite (geometry.pose_prior)."""
    epipolar: bool = False
    """With the pose prior, also search each later view along the prompt's epipolar band
    (ours: the prompt's ray seen from that view, ``PosePrior.view_log_prior``)."""
    view_tracks: float = 0.0


ZEROSHOT_PROMPTS = ("P", "B", "P+B")


def episode_specs(ds: GeoDataset, episodes: Sequence[Episode]) -> list[EpisodeSpec]:
    """Dataset episodes -> engine specs with the satellite ground truth (xyxy pixels)."""
    return [EpisodeSpec(e.episode, e.scene, e.initial_view,
                        tuple(float(v) for v in ds.target(e.scene, e.target).sat_box), e.target)
            for e in episodes]


def prompt_batch(ds: GeoDataset, episodes: Sequence[Episode], tokenizer, prompt) -> PromptBatch:
    """PromptBatch of ``episodes`` with the parts of ``prompt`` (one spec or one per episode)."""
    uav_px = int(ds.load_view(episodes[0].scene, episodes[0].initial_view).shape[1])
    return make_prompt_batch(list(episodes), uav_px, tokenizer, prompt)


def subsample(episodes: Sequence[Episode], max_episodes: int | None, seed: int = 0) -> list[Episode]:
    """At most ``max_episodes`` episodes, a seeded random subset kept in file order."""
    if max_episodes is None or len(episodes) <= max_episodes:
        return list(episodes)
    keep = np.sort(np.random.default_rng(seed).choice(len(episodes), max_episodes, replace=False))
    return [episodes[i] for i in keep]


def miou_by_step(records: Sequence[EpisodeRecord], max_steps: int = 7) -> list[float | None]:
    """Mean IoU after observation s (s = 1..max_steps) over the episodes that got there."""
    out = []
    for s in range(max_steps):
        vals = [r.ious[s] for r in records if len(r.ious) > s]
        out.append(float(np.mean(vals)) if vals else None)
    return out


def evaluate(loc, tokenizer, ds: GeoDataset, policy, prompt: str = "P+B+L",
             cache: FeatureCache | None = None, batch_size: int = 256,
             max_episodes: int | None = None, episodes: Sequence[Episode] | None = None,
             precision: str = "auto", pose_prior: bool = False, epipolar: bool = False,
             view_tracks: float = 0.0):
    """Run ``policy`` on the episodes of ``ds`` -> (metrics dict, records); each record holds
    its ``target``, ``gt_box`` (xyxy satellite pixels) and the ``prompt`` parts it used.

    Metrics: ``episodes``, ``miou``, ``miou_se`` (over episodes), ``miou_se_scenes`` (clustered
    by scene, :func:`~activegeo.eval.metrics.clustered_se`), ``acc25``, ``acc50``, ``avg_views``,
    ``miou_by_step``, ``view_histograms`` ({step: shares over viewpoints 1..M}),
    ``stop_reasons`` (counts), and ``avg_flown_deg`` (mean degrees flown around the scene
    centre, what GRPO's movement cost charges) when the dataset knows its viewpoint grid.
    ``precision``: the localizer's forward precision (``auto``, ``fp32``, ``bf16``; see
    :mod:`activegeo.utils.precision`), also that of a cache made here.  ``pose_prior``: every
    decode adds the prompt's :class:`~activegeo.geometry.pose_prior.PosePrior` (its point, else
    its box centre, in the initial view); UserError when the dataset records no camera poses.
    ``epipolar`` (with ``pose_prior``): every later view's re-id match adds the prompt's
    epipolar band in that view; ``view_tracks`` > 0 (with ``pose_prior``): that match's ground
    tracks join the satellite prior at that weight.
    """
    parse_prompt_spec(prompt)
    device = next(loc.parameters()).device
    precision = resolve_precision(precision, device)
    eps = subsample(ds.episodes if episodes is None else episodes, max_episodes)
    if cache is None:  # not ``cache or``: an empty shared cache has len 0 and would be replaced
        cache = FeatureCache(loc, ds, device, precision=precision)
    specs, batch, sat_px, priors = engine_inputs(ds, loc, tokenizer, eps, prompt, pose_prior, epipolar, view_tracks)
    with torch.no_grad():
        records = run_episodes(loc, cache, specs, batch, policy, sat_px, batch_size=batch_size,
                               precision=precision, **priors)
    for rec, parts in zip(records, batch.parts(), strict=True):
        rec.prompt = parts
    metrics = summarize([r.final_iou for r in records], [r.num_views for r in records])
    metrics["miou_se_scenes"] = clustered_se([r.final_iou for r in records], [r.scene for r in records])
    metrics["miou_by_step"] = miou_by_step(records)
    metrics["view_histograms"] = {str(k): v for k, v in
                                  view_histograms([r.views for r in records], ds.num_views).items()}
    reasons: dict[str, int] = {}
    for r in records:
        reasons[r.stop_reason] = reasons.get(r.stop_reason, 0) + 1
    metrics["stop_reasons"] = reasons
    if ds.grid is not None:
        metrics["avg_flown_deg"] = float(degrees_flown([r.views for r in records], ds.grid.angle_between_deg()).mean())
    return metrics, records


def engine_inputs(ds: GeoDataset, loc, tokenizer, episodes: Sequence[Episode], prompt: str,
                  pose_prior: bool, epipolar: bool = False, view_tracks: float = 0.0
                  ) -> tuple[list[EpisodeSpec], PromptBatch, int, dict]:
    """What the engine needs to run ``episodes`` as the evaluation runs them: their specs, their
    prompt batch, the satellite's size in pixels and the :func:`prompt_priors`."""
    batch = prompt_batch(ds, episodes, tokenizer, prompt)
    sat_px = int(ds.load_satellite(episodes[0].scene).shape[1])
    priors = prompt_priors(ds, loc, episodes, batch, pose_prior, epipolar, view_tracks)
    return episode_specs(ds, episodes), batch, sat_px, priors


def prompt_priors(ds: GeoDataset, loc, episodes: Sequence[Episode], prompt: PromptBatch,
                  pose_prior: bool, epipolar: bool = False, view_tracks: float = 0.0) -> dict:
    """The engine's prior arguments from each prompt's place in its initial view and that view's
    camera pose: with ``pose_prior``, ``sat_log_prior`` (len(episodes), Ns) over the localizer's
    satellite cells, with ``epipolar`` too, ``view_log_prior`` (len(episodes), M, N) over every
    view's cells, and with ``view_tracks`` > 0, ``view_tracks`` (a
    :class:`~activegeo.geometry.pose_prior.ViewTracks` of that weight, through the localizer's
    track head where it has one); None where off.
    UserError for ``epipolar`` or ``view_tracks`` without ``pose_prior`` (both are the pose
    prior's geometry) or a dataset without camera poses."""
    if not (view_tracks >= 0 and math.isfinite(view_tracks)):
        raise UserError(f"the view tracks' weight must be a number >= 0, not {view_tracks}")
    if not pose_prior:
        for name, on in (("the epipolar band", epipolar), ("view tracks", view_tracks)):
            if on:
                raise UserError(f"{name} needs the pose prior (--pose-prior)")
        return {"sat_log_prior": None, "view_log_prior": None, "view_tracks": None}
    prior = pose_prior_for(ds, loc.sat_grid)
    views, where = torch.tensor([e.initial_view for e in episodes]), prompt.location()
    bands = prior.view_log_prior(views, where, loc.view_grid) if epipolar else None
    tracks = prior.view_tracks(loc.view_grid, view_tracks, getattr(loc, "track_head", None)) if view_tracks else None
    return {"sat_log_prior": prior.log_prior(views, where), "view_log_prior": bands, "view_tracks": tracks}


def write_results(out: str | Path, metrics: dict, records: Sequence[EpisodeRecord], config: dict) -> Path:
    """``metrics.json`` (with the resolved config), ``episodes.jsonl`` (one
    :meth:`EpisodeRecord.to_json` row per episode) and ``eval_config.json``."""
    out = Path(out)
    atomic_write_jsonl(out / "episodes.jsonl", [r.to_json() for r in records])
    atomic_write_json(out / "eval_config.json", _plain(config))
    atomic_write_json(out / "metrics.json", {**metrics, "config": _plain(config)})
    return out / "metrics.json"


def _plain(obj):
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return str(obj) if isinstance(obj, Path) else obj

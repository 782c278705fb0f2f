"""What an ActiveGeo environment steps, built from paths: a dataset split and a localizer run.

``load_world(data, localizer, split, prompt)`` loads the trained localizer (frozen, eval
mode), the split's episodes with their satellite ground truth, one prompt row per episode
with the parts of ``prompt`` it has, a feature cache and the viewpoint angles (for the
movement cost).  The single and the vector env share it, so both see the same episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.eval.run import engine_inputs, subsample
from activegeo.geometry.pose_prior import ViewTracks
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.prompt_encoder import PromptBatch, parse_prompt_spec
from activegeo.rollout.engine import EpisodeSpec
from activegeo.utils.errors import UserError


@dataclass
class World:
    """The object form of an env's inputs (what ``ActiveGeoEnv(...)`` takes)."""

    localizer: object
    cache: FeatureCache
    episodes: list[EpisodeSpec]
    """With ``gt_box`` (xyxy satellite pixels) and ``target``."""
    prompt: PromptBatch
    """One row per episode, in ``episodes`` order."""
    sat_px: int
    angles_deg: np.ndarray | None
    """(M, M) degrees flown between viewpoints, None when the dataset has no grid."""
    sat_log_prior: torch.Tensor | None = None
    """(len(episodes), Ns) each prompt's pose prior (``pose_prior=True``), or None."""
    view_log_prior: torch.Tensor | None = None
    """(len(episodes), M, N) each prompt's epipolar bands (``epipolar=True``), or None."""
    view_tracks: ViewTracks | None = None
    """Every view's cell tracks and their weight (``view_tracks`` > 0), or None."""


def load_world(data: str | Path, localizer: str | Path, split: str = "train", prompt: str = "P+B+L",
               max_episodes: int | None = None, device: str = "cpu", pose_prior: bool = False,
               epipolar: bool = False, view_tracks: float = 0.0) -> World:
    """Dataset root + localizer run folder -> :class:`World`; UserError on bad input.
    ``pose_prior``: every episode adds its prompt's pose prior (as ``activegeo eval
    --pose-prior`` and the demo's policies do); ``epipolar`` (with it): each later view's
    re-id match adds the prompt's epipolar band (``activegeo eval --epipolar``); ``view_tracks``
    > 0 (with it): that match's ground tracks join the satellite prior at that weight
    (``--view-tracks``)."""
    parse_prompt_spec(prompt)
    loc, tok, _ = load_trained_localizer(localizer, device=device)
    ds = GeoDataset(data, split)
    episodes = subsample(ds.episodes, max_episodes)
    if not episodes:
        raise UserError(f"split '{split}' has no episodes", Path(data) / split / "episodes.jsonl")
    angles = ds.grid.angle_between_deg() if ds.grid is not None else None
    specs, batch, sat_px, priors = engine_inputs(ds, loc, tok, episodes, prompt, pose_prior, epipolar, view_tracks)
    return World(loc, FeatureCache(loc, ds, device), specs, batch, sat_px, angles, **priors)

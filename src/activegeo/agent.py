"""The user-facing agent: a trained localizer + policy driving the user's own drone.

    agent = Agent.load("runs/demo")                      # a demo folder, or
    agent = Agent.load(localizer="runs/demo/runs/track-head", policy="runs/demo/runs/grpo-lam0.01")
    result = agent.localize(satellite, first_view, {"point": (31, 40)}, acquire=my_drone.capture)

``acquire(view_id) -> image`` is the caller's: it flies to viewpoint ``view_id`` (1..M, SPEC §2
grid) and returns that view (np.uint8 (H, W, 3)).  It is only called for views the policy
chose, one at a time, through the same episode engine that evaluation uses.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from activegeo.geometry.boxes import denormalize, normalize
from activegeo.geometry.pose_prior import VIEW_TRACKS_WEIGHT, PosePrior
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.feature_cache import SceneFeatures, images_to_tensor
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.policy.policy import ActionPolicy
from activegeo.rollout.engine import EpisodeSpec, run_episodes
from activegeo.rollout.policies import LearnedPolicy
from activegeo.utils.errors import UserError

_SCENE = "query"


@dataclass
class LocalizationResult:
    box: list[float]
    """Final box on the caller's satellite image, xyxy pixels."""
    views: list[int]
    """Viewpoint ids observed, in order (the initial one first)."""
    boxes: list[list[float]] = field(default_factory=list)
    """Box after every observation, xyxy pixels of the caller's satellite image."""
    scores: list[float] = field(default_factory=list)
    stop_reason: str = ""


def _resize(image: np.ndarray, px: int, what: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise UserError(f"{what} must be an np.uint8 (H, W, 3) image, got {image.dtype} {image.shape}")
    if image.shape[:2] == (px, px):
        return image
    return np.asarray(Image.fromarray(image).resize((px, px), Image.BILINEAR))


class _AcquiredViews:
    """Stands in for the cache's (M, N, d) view tokens: a view is acquired and encoded the
    first time the engine reads it, i.e. only after the policy chose it."""

    def __init__(self, loc, acquire: Callable[[int], np.ndarray], uav_px: int, device):
        self.loc, self.acquire, self.uav_px, self.device = loc, acquire, uav_px, device
        self.tokens: dict[int, torch.Tensor] = {}

    def add(self, view_id: int, image: np.ndarray) -> None:
        img = _resize(image, self.uav_px, f"view {view_id}")
        with torch.no_grad():
            self.tokens[view_id] = self.loc.encode_views(images_to_tensor([img], self.device))[0]

    def __getitem__(self, index: int) -> torch.Tensor:
        view_id = int(index) + 1
        if view_id not in self.tokens:
            self.add(view_id, self.acquire(view_id))
        return self.tokens[view_id]


class _QueryCache:
    def __init__(self, features: SceneFeatures):
        self.features = features

    def get(self, scene: str) -> SceneFeatures:
        return self.features


class Agent:
    """A frozen localizer and a learned policy; see the module docstring."""

    def __init__(self, localizer, tokenizer, policy: ActionPolicy, device: str = "cpu"):
        self.loc, self.tok = localizer.eval(), tokenizer
        self.policy = LearnedPolicy(policy.eval(), greedy=True)
        self.device = torch.device(device)
        self.uav_px, self.sat_px = int(localizer.config["uav_px"]), int(localizer.config["sat_px"])
        self.num_views = policy.cfg.num_views

    @classmethod
    def load(cls, run_dir: str | Path | None = None, *, localizer: str | Path | None = None,
             policy: str | Path | None = None, device: str = "cpu") -> Agent:
        """From a demo folder (``runs/track-head``, else ``runs/multiview``, + the GRPO run, else
        SFT) or explicit runs."""
        if run_dir is not None:
            runs = Path(run_dir) / "runs"
            localizer = localizer or next((p for p in (runs / "track-head", runs / "multiview") if p.is_dir()),
                                          runs / "multiview")
            if policy is None:
                policy = next((p for p in (runs / "grpo-lam0.01", runs / "grpo", runs / "sft") if p.is_dir()), None)
        if localizer is None or policy is None:
            raise UserError("give a demo folder or both --localizer and --policy runs", run_dir)
        loc, tok, _ = load_trained_localizer(localizer, device=device)
        act, _ = load_trained_policy(policy, device=device)
        return cls(loc, tok, act, device)

    def localize(self, satellite: np.ndarray, first_view: np.ndarray, prompt: dict,
                 acquire: Callable[[int], np.ndarray], initial_view: int = 1,
                 available: Sequence[int] | None = None, max_obs: int = 7,
                 pose_prior: PosePrior | None = None, epipolar: bool = True,
                 view_tracks: float = VIEW_TRACKS_WEIGHT) -> LocalizationResult:
        """Localize the prompted object on ``satellite``.

        satellite np.uint8 (S, S, 3), north up; first_view np.uint8 (H, W, 3) taken at
        viewpoint ``initial_view``; prompt: any of ``point`` (x, y) and ``box`` (x0, y0, x1, y1)
        in first-view pixels and ``text``; ``available``: viewpoint ids the drone can reach
        (default: all).  ``pose_prior``: your viewpoint grid's camera geometry and the
        satellite's extent, ``PosePrior(grid, extent_m, agent.loc.sat_grid)``, to add the
        prompt's pose prior as ``activegeo eval --pose-prior`` does, and with ``epipolar`` its
        epipolar band in every later view (``--epipolar``), and with ``view_tracks`` > 0 every
        later view's re-id match as ground tracks at that weight (``--view-tracks``; the demo's
        policies were trained with all three).
        """
        h, w = np.asarray(first_view).shape[:2]
        if not 1 <= initial_view <= self.num_views:
            raise UserError(f"initial_view {initial_view} outside 1..{self.num_views}")
        _check_prompt(prompt, w, h)
        sat_h, sat_w = np.asarray(satellite).shape[:2]
        sat = _resize(satellite, self.sat_px, "satellite")
        with torch.no_grad():
            sat_tokens = self.loc.encode_satellite(images_to_tensor([sat], self.device))[0]
        views = _AcquiredViews(self.loc, acquire, self.uav_px, self.device)
        views.add(initial_view, first_view)
        mask = torch.zeros(self.num_views, dtype=torch.bool)
        ids = range(1, self.num_views + 1) if available is None else available
        mask[[int(v) - 1 for v in ids]] = True
        mask[initial_view - 1] = True
        cache = _QueryCache(SceneFeatures(sat_tokens, views, mask))
        batch = make_prompt_batch([prompt], (w, h), self.tok, "P+B+L")
        priors = {}
        if pose_prior is not None:
            if tuple(pose_prior.sat_grid) != tuple(self.loc.sat_grid):
                raise UserError(f"pose_prior has satellite grid {tuple(pose_prior.sat_grid)}, the localizer "
                                f"{tuple(self.loc.sat_grid)}")
            first, where = torch.tensor([initial_view]), batch.location()
            priors["sat_log_prior"] = pose_prior.log_prior(first, where).to(self.device)
            if epipolar:
                priors["view_log_prior"] = pose_prior.view_log_prior(first, where, self.loc.view_grid).to(self.device)
            if view_tracks:
                priors["view_tracks"] = pose_prior.view_tracks(self.loc.view_grid, view_tracks,
                                                               getattr(self.loc, "track_head", None))
        rec = run_episodes(self.loc, cache, [EpisodeSpec(0, _SCENE, initial_view)], batch.to(self.device),
                           self.policy, self.sat_px, max_obs=max_obs, batch_size=1, **priors)[0]
        # model satellite pixels -> the caller's satellite pixels
        boxes = [denormalize(normalize(np.asarray(b), self.sat_px, self.sat_px), sat_w, sat_h) for b in rec.boxes]
        return LocalizationResult(box=[float(x) for x in boxes[-1]], views=list(rec.views),
                                  boxes=[[float(x) for x in b] for b in boxes], scores=list(rec.scores),
                                  stop_reason=rec.stop_reason)


def _check_prompt(prompt: dict, width: int, height: int) -> None:
    """Reject prompts outside the first view or with non-finite numbers (one clear line)."""
    if not isinstance(prompt, dict) or not any(prompt.get(k) for k in ("point", "box", "text")):
        raise UserError("prompt needs at least one of point, box, text")
    for key, n in (("point", 2), ("box", 4)):
        value = prompt.get(key)
        if value is None:
            continue
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (n,) or not np.isfinite(arr).all():
            raise UserError(f"prompt {key} must be {n} finite numbers, got {value!r}")
        xs, ys = arr[0::2], arr[1::2]
        if (xs < 0).any() or (xs > width).any() or (ys < 0).any() or (ys > height).any():
            raise UserError(f"prompt {key} {value!r} lies outside the {width}x{height} first view")
        if key == "box" and (arr[2] <= arr[0] or arr[3] <= arr[1]):
            raise UserError(f"prompt box {value!r} must have x0 < x1 and y0 < y1")

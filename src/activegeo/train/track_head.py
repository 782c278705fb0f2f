"""Track-head trainer (``activegeo train track-head``; ours): a frozen multi-view localizer
plus a :class:`~activegeo.models.track_head.TrackHead` that says which cell of a later view
holds the target's point.

Pairs: the training split's episodes in its first ``train_scenes`` scenes (a seeded subset
of ``episodes``), each with its ``later_views`` later views in fixed-k's order (the ones the
policies and the evaluations fly to first); per later view that shows the target, the
frozen localizer's re-id logits over the view's cells, the prompt's epipolar band there and
the cell holding the target's point.  The head trains by cross-entropy on the pairs of all
but a held-out ``holdout`` share, and the weights with the best held-out top-1 (checked every
``check_every`` steps, step 0 = the plain match) are kept.  The run's checkpoint is the
whole localizer with its head, so every stage after it loads it as a localizer run, and the
view tracks read later views through the head (``eval.run.prompt_priors``).  The run also
carries the localizer's answer rule (``answer_overlap``), which every engine user follows.

The run takes a minute or two on the demo; an interrupted one starts again (no checkpoint
mid-run).  ``metrics.json``: the pairs and the held-out top-1 of the match and of the head.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from activegeo.data.dataset import GeoDataset
from activegeo.eval.run import subsample
from activegeo.geometry.pose_prior import PosePrior, pose_prior_for
from activegeo.models.checkpoint import checkpoint_dir, load_trained_localizer, save_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.prompt_encoder import make_prompt_batch, parse_prompt_spec
from activegeo.models.reid import point_cell
from activegeo.models.track_head import TrackHead
from activegeo.rollout.policies import FixedKPolicy
from activegeo.train.common import (
    check_run_key,
    is_finished,
    publish_checkpoint,
    run_key,
    save_run,
    start_or_resume,
)
from activegeo.train.oracle import episode_prompt_specs
from activegeo.utils.config import input_path, output_path
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json
from activegeo.utils.precision import autocast, resolve_precision

METRICS_FILE = "metrics.json"
# the best of 0.3 / 0.5 / 0.7 for fixed 2 and 4 views on every demo seed's val (docs/experiments.md, "The same-object answer")
ANSWER_OVERLAP = 0.3


@dataclass
class TrackHeadConfig:
    """Settings of one track-head run (saved as ``train_config.json``)."""

    localizer: str = input_path()
    """Multi-view localizer run folder (frozen; needs the re-identification of ``image_backbone=dual``)."""
    data: str = input_path()
    """Dataset root (SPEC §3 layout, with camera poses); the pairs come from its ``train`` split."""
    out: str = output_path()
    """Run folder: the localizer with its head, metrics, resolved config."""
    train_scenes: int = 400
    """The first N training scenes (sorted names) give the pairs."""
    episodes: int = 8000
    """Episodes drawn (seeded) from those scenes."""
    later_views: int = 3
    """Later views per episode, in fixed-k's order (an episode with fewer repeats its last)."""
    prompt: str = "P+B+L"
    """Prompt of the episodes: a spec such as ``P+B+L``, or ``random`` (a non-empty subset of P, B, L
    per episode, drawn from the seed and the episode id as the oracle draws them)."""
    steps: int = 1500
    """Optimizer steps."""
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-4
    hidden: int = 32
    """Channels of the head's convolutions."""
    holdout: float = 0.15
    """Share of the pairs held out to choose the kept step."""
    check_every: int = 100
    """Steps between held-out checks."""
    answer_overlap: float = ANSWER_OVERLAP
    """The run's answer after several views (``Localizer.set_answer_overlap``, ours): the mean of the
    episode's decodes that overlap the latest by IoU >= this; 0 = the latest decode (the paper's)."""
    seed: int = 0
    """Seed of the episode subset, the head's initial weights, the split and the batches."""
    precision: str = "auto"
    """The localizer's forward precision when it makes the pairs: fp32, bf16 or auto."""
    resume: bool = False
    """Reuse a finished run (an unfinished one starts again)."""


PRESETS: dict[str, TrackHeadConfig] = {
    "tiny": TrackHeadConfig(train_scenes=4, episodes=200, steps=60, batch_size=32, hidden=8, check_every=20),
    "demo": TrackHeadConfig(), "paper": TrackHeadConfig(), "large": TrackHeadConfig(),
}


def preset(name: str) -> TrackHeadConfig:
    """A copy of preset ``name``'s track-head settings."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r} (choose from {sorted(PRESETS)})")
    return copy.deepcopy(PRESETS[name])


@torch.no_grad()
def later_view_pairs(loc, tok, ds: GeoDataset, cache: FeatureCache, prior: PosePrior, episodes, prompt: str,
                     precision: str, later_views: int = 3, chunk: int = 128, seed: int = 0,
                     progress: bool = False) -> dict[str, torch.Tensor]:
    """Per episode and later view (fixed-k's order after the initial view; the last repeated
    where fewer): the re-id ``logits`` and the prompt's ``band`` (E, L, N) float32 over the
    view's N cells, the target point's ``cell`` (E, L) long (0 where not shown) and whether the
    view ``shown`` it (E, L) bool; L = ``later_views``.  ``prompt``: one spec, or ``random`` (each
    episode's subset drawn from ``seed`` and its id, :func:`~activegeo.train.oracle.episode_prompt_specs`)."""
    px, grid = loc.config["uav_px"], loc.view_grid
    specs = episode_prompt_specs(episodes, prompt, seed) if prompt == "random" else None
    order_of = FixedKPolicy(later_views + 1)
    chunks: list[dict[str, torch.Tensor]] = []
    for lo in tqdm(range(0, len(episodes), chunk), desc="track-head pairs", unit="chunk", disable=not progress):
        eps = episodes[lo:lo + chunk]
        feats = cache.get_many([e.scene for e in eps])
        targets = [ds.target(e.scene, e.target) for e in eps]
        batch = make_prompt_batch(eps, px, tok, prompt if specs is None else specs[lo:lo + chunk])
        with autocast(precision, "cpu"):
            tokens, pad = loc.encode_prompt(batch)
            q1 = loc.init_query(tokens, pad, torch.stack([f.views[e.initial_view - 1]
                                                          for e, f in zip(eps, feats, strict=True)]))
        bands = prior.view_log_prior(torch.tensor([e.initial_view for e in eps]), batch.location(), grid)
        orders = [order_of.view_order(e, f.available.numpy()) for e, f in zip(eps, feats, strict=True)]
        parts: dict[str, list] = {"logits": [], "band": [], "cell": [], "shown": []}
        for step in range(later_views):
            ids = [o[min(step, len(o) - 1)] for o in orders]
            views = torch.stack([f.views[v - 1] for v, f in zip(ids, feats, strict=True)])
            points = [t.points[v - 1] for t, v in zip(targets, ids, strict=True)]
            with autocast(precision, "cpu"):
                parts["logits"].append(loc.reid_logits(q1, pad, views).float())
            parts["band"].append(bands[torch.arange(len(eps)), torch.tensor(ids) - 1])
            parts["cell"].append(torch.tensor([point_cell(p, px, grid) if p is not None else 0 for p in points]))
            parts["shown"].append(torch.tensor([p is not None for p in points]))
        chunks.append({k: torch.stack(v, 1) for k, v in parts.items()})  # (E_chunk, L, ...)
    return {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}


def shown_rows(pairs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The (episode, later view) pairs whose view shows the target, flat: (K, N) and (K,)."""
    keep = pairs["shown"].flatten()
    return {k: v.flatten(0, 1)[keep] for k, v in pairs.items() if k != "shown"}


def _hit_share(log_probs: torch.Tensor, cell: torch.Tensor) -> float:
    return float((log_probs.argmax(1) == cell).float().mean())


@torch.no_grad()
def top1(head: TrackHead, rows: dict[str, torch.Tensor]) -> tuple[float, float]:
    """(the band-restricted match's, the head's) share of ``rows`` whose top cell is the point's."""
    return (_hit_share(head.match(rows["logits"], rows["band"]), rows["cell"]),
            _hit_share(head(rows["logits"], rows["band"]), rows["cell"]))


def fit_head(head: TrackHead, rows: dict[str, torch.Tensor], steps: int, batch_size: int, lr: float,
             weight_decay: float, holdout: float, check_every: int, seed: int,
             progress: bool = False) -> dict:
    """Train ``head`` on ``rows`` less a seeded held-out share; keep the weights of the best
    held-out top-1 -> ``{"kept_step", "heldout_top1_match", "heldout_top1_head", "pairs_fit",
    "pairs_heldout", "loss_first", "loss_last"}``."""
    gen = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(rows["cell"]), generator=gen)
    cut = len(order) - max(1, int(len(order) * holdout))
    if cut < 1:
        raise UserError(f"{len(order)} pairs are too few to train a track head and hold some out")
    fit = {k: v[order[:cut]] for k, v in rows.items()}
    held = {k: v[order[cut:]] for k, v in rows.items()}
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    match_top1 = _hit_share(head.match(held["logits"], held["band"]), held["cell"])
    best, losses = (-1.0, None, 0), []
    for step in tqdm(range(steps + 1), desc="train track head", disable=not progress):
        if step % check_every == 0 or step == steps:
            with torch.no_grad():
                score = _hit_share(head(held["logits"], held["band"]), held["cell"])
            if score > best[0]:
                best = (score, copy.deepcopy(head.state_dict()), step)
        if step == steps:
            break
        idx = torch.randint(0, cut, (batch_size,), generator=gen)
        loss = F.cross_entropy(head(fit["logits"][idx], fit["band"][idx]), fit["cell"][idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    head.load_state_dict(best[1])
    return {"kept_step": best[2], "heldout_top1_match": match_top1, "heldout_top1_head": best[0],
            "pairs_fit": cut, "pairs_heldout": len(order) - cut,
            "loss_first": float(np.mean(losses[:10])) if losses else None,
            "loss_last": float(np.mean(losses[-10:])) if losses else None}


def train_track_head(cfg: TrackHeadConfig, progress: bool = True) -> Path:
    """Train (or reuse a finished) track-head run; returns the run folder."""
    run = Path(cfg.out)
    key = run_key(cfg)
    check_run_key(run, key)
    if is_finished(start_or_resume(run, cfg.resume)):
        return run
    t0 = time.time()
    if cfg.prompt != "random":
        parse_prompt_spec(cfg.prompt)  # a bad spec fails here, before any work
    if not 0.0 <= cfg.answer_overlap <= 1.0:
        raise UserError(f"--answer-overlap must lie in [0, 1] (0 = the latest decode), not {cfg.answer_overlap}")
    precision = resolve_precision(cfg.precision, "cpu")
    loc, tok, _ = load_trained_localizer(cfg.localizer)
    if loc.track_head is not None:
        raise UserError("the localizer already has a track head; train from its multi-view run", cfg.localizer)
    if not getattr(loc, "reid_dim", 0):
        raise UserError("the localizer has no re-identification (image_backbone=dual) for a track head to read",
                        cfg.localizer)
    ds = GeoDataset(cfg.data, "train")
    scenes = set(sorted({e.scene for e in ds.episodes})[:cfg.train_scenes])
    episodes = subsample([e for e in ds.episodes if e.scene in scenes], cfg.episodes, cfg.seed)
    prior = pose_prior_for(ds, loc.sat_grid)
    pairs = later_view_pairs(loc, tok, ds, FeatureCache(loc, ds, "cpu", precision=precision), prior, episodes,
                             cfg.prompt, precision, cfg.later_views, seed=cfg.seed, progress=progress)
    rows = shown_rows(pairs)
    if len(rows["cell"]) < 2:
        raise UserError(f"only {len(rows['cell'])} later views of {len(episodes)} episodes show their target; "
                        "a track head needs more", cfg.data)
    torch.manual_seed(cfg.seed)
    head = loc.enable_track_head(prior.track_band_scale, cfg.hidden)
    head.train()
    fitted = fit_head(head, rows, cfg.steps, cfg.batch_size, cfg.lr, cfg.weight_decay, cfg.holdout,
                      cfg.check_every, cfg.seed, progress)
    loc.eval()
    loc.set_answer_overlap(cfg.answer_overlap or None)
    run.mkdir(parents=True, exist_ok=True)
    save_run(run, cfg, key, precision_resolved=precision)
    save_localizer(checkpoint_dir(run, cfg.steps), loc, tok, extra={"step": cfg.steps, **fitted})
    metrics = {"episodes": len(episodes), "scenes": len(scenes), "pairs": len(rows["cell"]), **fitted,
               "seconds": round(time.time() - t0, 1)}
    atomic_write_json(run / METRICS_FILE, metrics)
    publish_checkpoint(run, cfg.steps, done=True)  # last: the run is done only now
    return run

"""Can a later view's re-id match say which cell holds the target's point?  A small head, probed.

    python benchmarks/track_head.py --data runs/demo/data --localizer runs/demo/runs/multiview \
        [--split test] [--episodes 2000] [--train-scenes 400] [--train-episodes 8000] [--steps 1500]

The view tracks (:class:`~activegeo.geometry.pose_prior.ViewTracks`) mix the ground tracks of a
later view's cells by the band-restricted re-id match.  Its top cell is the target point's cell
in about two thirds of the later views that show the target, and its misses are mostly the
target's other cells (README, "The right cell of the target").  This probe trains
:class:`TrackHead` (a few convolutions over the view's grid of the match and the band, ~20k
weights) on the frozen localizer's matches in the later views (fixed-k's first three) of
training episodes, by cross-entropy against the cell holding the target's point, early-stopped
on a held-out 15% of those pairs.  On ``--split``'s episodes it prints the top-1 cell of the
match and of the head (the later views that show the target), then the engine's fixed-k
evaluation (``eval.run``'s path with the demo's pose prior, band and view tracks at
``VIEW_TRACKS_WEIGHT``) with the plain match and with the head's in the view tracks, each
against the multi-view model at 1 view and the head against the plain match at each k, paired
(95% intervals clustered by scene).  Nothing here changes the localizer: the head is the probe's.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch
import torch.nn.functional as F
from bench_localizer import episode_probe_parser, open_episode_probe
from torch import nn

from activegeo.data.dataset import GeoDataset
from activegeo.eval.metrics import paired_difference
from activegeo.eval.policies import make_policy
from activegeo.eval.run import episode_specs, prompt_batch, prompt_priors, subsample
from activegeo.geometry.pose_prior import VIEW_TRACKS_WEIGHT, ViewTracks, pose_prior_for
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.models.reid import point_cell
from activegeo.rollout.engine import run_episodes
from activegeo.rollout.policies import FixedKPolicy
from activegeo.utils.precision import autocast

LATER_VIEWS = 3


class TrackHead(nn.Module):
    """(R, N) re-id logits of a view's cells, (R, N) the prompt's band there -> (R, N) log-probs
    that each cell holds the target's point: the band-restricted match plus a learned correction
    from the two maps seen on the view's (gh, gw) grid."""

    def __init__(self, grid: tuple[int, int], band_scale: float, hidden: int = 32):
        super().__init__()
        self.grid, self.band_scale = tuple(grid), band_scale
        self.net = nn.Sequential(nn.Conv2d(3, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, 1, 3, padding=1))

    def forward(self, logits: torch.Tensor, band: torch.Tensor) -> torch.Tensor:
        logits, band = logits.float(), self.band_scale * band.float()
        match = torch.log_softmax(logits + band, -1)
        # log-probabilities are in the tens of nats: a tenth keeps the inputs near unit size
        maps = torch.stack([torch.log_softmax(logits, -1), band, match], 1) / 10
        return torch.log_softmax(match + self.net(maps.view(len(maps), 3, *self.grid)).flatten(1), -1)


@dataclasses.dataclass(frozen=True)
class HeadTracks(ViewTracks):
    """The view tracks with the head's cell probabilities in place of the band-restricted match."""

    head: TrackHead | None = None

    def log_prior(self, view_ids, match_logits, band=None):
        with torch.no_grad():
            return super().log_prior(view_ids, self.head(match_logits, band))  # softmax(log p) = p


@torch.no_grad()
def later_view_pairs(loc, tok, ds, cache, prior, episodes, prompt, precision) -> dict[str, torch.Tensor]:
    """Per episode and later view (fixed-k's first three; the last repeated where fewer):
    ``logits`` and ``band`` (E, 3, N), the target point's ``cell`` and whether the view ``shown``
    it (E, 3)."""
    px, grid = loc.config["uav_px"], loc.view_grid
    chunks: list[dict[str, torch.Tensor]] = []
    for lo in range(0, len(episodes), 128):
        eps = episodes[lo:lo + 128]
        feats = cache.get_many([e.scene for e in eps])
        targets = [ds.target(e.scene, e.target) for e in eps]
        batch = make_prompt_batch(eps, px, tok, prompt)
        with autocast(precision, "cpu"):
            tokens, pad = loc.encode_prompt(batch)
            q1 = loc.init_query(tokens, pad, torch.stack([f.views[e.initial_view - 1] for e, f in
                                                          zip(eps, feats, strict=True)]))
        bands = prior.view_log_prior(torch.tensor([e.initial_view for e in eps]), batch.location(), grid)
        orders = [FixedKPolicy(4).view_order(e, f.available.numpy()) for e, f in zip(eps, feats, strict=True)]
        parts: dict[str, list] = {"logits": [], "band": [], "cell": [], "shown": []}
        for step in range(LATER_VIEWS):
            ids = [o[min(step, len(o) - 1)] for o in orders]
            views = torch.stack([f.views[v - 1] for v, f in zip(ids, feats, strict=True)])
            points = [t.points[v - 1] for t, v in zip(targets, ids, strict=True)]
            parts["logits"].append(loc.reid_logits(q1, pad, views).float())
            parts["band"].append(bands[torch.arange(len(eps)), torch.tensor(ids) - 1])
            parts["cell"].append(torch.tensor([point_cell(p, px, grid) if p is not None else 0 for p in points]))
            parts["shown"].append(torch.tensor([p is not None for p in points]))
        chunks.append({k: torch.stack(v, 1) for k, v in parts.items()})  # (E_chunk, 3, ...)
    return {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}


def shown_rows(pairs: dict) -> dict:
    keep = pairs["shown"].flatten()
    return {k: v.flatten(0, 1)[keep] for k, v in pairs.items() if k != "shown"}


def top1(head: TrackHead, rows: dict) -> tuple[float, float]:
    """(the band-restricted match's, the head's) share of rows whose top cell is the point's."""
    with torch.no_grad():
        plain = (rows["logits"] + head.band_scale * rows["band"]).argmax(1)
        learned = head(rows["logits"], rows["band"]).argmax(1)
    return float((plain == rows["cell"]).float().mean()), float((learned == rows["cell"]).float().mean())


def train_head(head: TrackHead, rows: dict, steps: int, batch: int, seed: int) -> tuple[int, float]:
    """Train on 85% of ``rows``, keep the weights of the best held-out top-1 (checked every 100
    steps) -> (that step, its held-out top-1)."""
    gen = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(rows["cell"]), generator=gen)
    cut = int(len(order) * 0.85)
    fit = {k: v[order[:cut]] for k, v in rows.items()}
    held = {k: v[order[cut:]] for k, v in rows.items()}
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3, weight_decay=1e-4)
    best = (-1.0, {}, 0)
    for step in range(steps + 1):
        if step % 100 == 0:
            score = top1(head, held)[1]
            if score > best[0]:
                best = (score, {k: v.clone() for k, v in head.state_dict().items()}, step)
        if step == steps:
            break
        idx = torch.randint(0, cut, (batch,), generator=gen)
        loss = F.cross_entropy(head(fit["logits"][idx], fit["band"][idx]), fit["cell"][idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.load_state_dict(best[1])
    return best[2], best[0]


def main() -> None:
    ap = episode_probe_parser(__doc__.splitlines()[0], episodes=2000)
    ap.add_argument("--train-scenes", type=int, default=400, help="the first N training scenes give the pairs")
    ap.add_argument("--train-episodes", type=int, default=8000, help="episodes drawn from those scenes")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    probe = open_episode_probe(args)
    loc, tok, ds, precision = probe.loc, probe.tok, probe.ds, probe.precision
    torch.manual_seed(args.seed)
    t0 = time.time()
    train = GeoDataset(args.data, "train")
    scenes = set(sorted({e.scene for e in train.episodes})[:args.train_scenes])
    fit_eps = subsample([e for e in train.episodes if e.scene in scenes], args.train_episodes, args.seed)
    fit_rows = shown_rows(later_view_pairs(loc, tok, train, FeatureCache(loc, train, "cpu", precision=precision),
                                           pose_prior_for(train, loc.sat_grid), fit_eps, args.prompt, precision))
    prior = pose_prior_for(ds, loc.sat_grid)
    tracks = prior.view_tracks(loc.view_grid, VIEW_TRACKS_WEIGHT)
    head = TrackHead(loc.view_grid, tracks.band_scale)
    step, held = train_head(head, fit_rows, args.steps, 256, args.seed)
    head.eval()
    rows = shown_rows(later_view_pairs(loc, tok, ds, probe.cache, prior, probe.episodes, args.prompt, precision))
    plain, learned = top1(head, rows)
    print(f"{args.localizer}: head trained on {len(fit_rows['cell'])} later views of {len(fit_eps)} train episodes "
          f"({len(scenes)} scenes), kept step {step} (held-out top-1 {held:.3f}), {time.time() - t0:.0f} s")
    print(f"{args.split} ({len(probe.episodes)} episodes, {len(rows['cell'])} later views that show the target): "
          f"top-1 cell, band-restricted match {plain:.3f}, head {learned:.3f}")
    eps = probe.episodes  # the evaluation's own seeded subset
    specs, batch = episode_specs(ds, eps), prompt_batch(ds, eps, tok, args.prompt)
    priors = prompt_priors(ds, loc, eps, batch, True, True, VIEW_TRACKS_WEIGHT)
    sat_px = int(ds.load_satellite(eps[0].scene).shape[1])
    with_head = {**priors, "view_tracks": HeadTracks(tracks.cells, tracks.weight, tracks.band_scale, head)}
    ious = {}
    for name, engine_priors, ks in (("match", priors, (1, 2, 3, 4)), ("head", with_head, (2, 3, 4))):
        for k in ks:
            policy, _ = make_policy("fixed-k", loc, tok, args.data, k, 0, args.prompt)
            records = run_episodes(loc, probe.cache, specs, batch, policy, sat_px, precision=precision,
                                   **engine_priors)
            ious[(name, k)] = np.array([r.final_iou for r in records])
    scenes_of = [e.scene for e in eps]
    one = ious[("match", 1)]
    print(f"engine, fixed k views (pose prior, band, view tracks x {VIEW_TRACKS_WEIGHT:g}), paired:")
    for (name, k), v in ious.items():
        d = paired_difference(v.tolist(), one.tolist(), scenes_of)
        line = f"  {k} views, {name + ' tracks':12s} mIoU {v.mean():.4f}  vs 1 view {d['diff']:+.4f} [{d['lo']:+.4f}, {d['hi']:+.4f}]"
        if name == "head":
            h = paired_difference(v.tolist(), ious[("match", k)].tolist(), scenes_of)
            line += f"  vs match tracks {h['diff']:+.4f} [{h['lo']:+.4f}, {h['hi']:+.4f}]"
        print(line)


if __name__ == "__main__":
    main()

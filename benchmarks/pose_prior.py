"""What the cameras' known poses tell: the pose prior of one view, and of more views.

    python benchmarks/pose_prior.py --data data/demo --localizer runs/demo/runs/multiview \
        [--split test] [--episodes 2000] [--prompt P+B+L]

The pixel that shows the target back-projects, through the known camera pose, to a ground track
on the satellite (:mod:`activegeo.geometry.pose_prior`).  Rows, each a mean IoU on the same
episodes with its paired difference to ``1 view`` (95% interval, clustered by scene); views 2-4
are those of the fixed-k baselines:
- ``1 view``: Q_1 decoded, no prior;
- ``1 view + its pose prior``: the prompt's track in the initial view (what ``activegeo eval
  --pose-prior`` adds);
- ``k views + GT tracks (perfect re-id)``: also the track of the target's own point in views
  2..k (none where a view does not show it), Q_1 decoded: what triangulating the target from
  more views can add when each view's target pixel is known;
- ``k views + the model's re-id tracks``: the same with each later view's pixel taken from the
  localizer's re-identification (its cosine match over the view's cells, a mixture of the
  cells' tracks, :class:`~activegeo.geometry.pose_prior.ViewTracks` at weight 1, no band);
- ``k views + band re-id tracks x w``: the same match restricted by the prompt's epipolar band
  (sharpened to ``track_band_sigma``), its tracks' log-mixture weighted by ``--track-weight``:
  the view tracks that ``activegeo eval --view-tracks w`` adds, with Q_1 decoded;
- ``k views + GT cell tracks (C m)``: perfect re-id at the re-id's own precision: the track of
  the cell holding the target's point in views 2..k (none where a view does not show it),
  in a tube of ``--cell-sigma-m`` C, at weight 1; ``k views + band re-id cell tracks (C m)``:
  the band-restricted match's mixture of the same cells' tracks in the same tube — the two
  rows differ only in which cell is right.
Then the band-restricted match's top-1 cell in views 2..k that show the target.
With ``--by-ambiguity`` every row's difference to ``1 view + its pose prior`` follows on the
episodes where no look-alike fits the prompt's track and on those a later view can resolve
(:mod:`activegeo.eval.ambiguity`).
``--pose-noise-deg D`` gives every ray a yaw and pitch error ~ N(0, D degrees), the same for
one view's pixel and independent across views (the poses a drone measures rather than knows;
:class:`~activegeo.geometry.pose_prior.PosePrior`), ``--sigma-m`` and ``--band-sigma`` widen the
tube and the band to match.
The last line: perfect re-id with 2 views minus the first view's prior alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from bench_localizer import episode_probe_parser, open_episode_probe
from fusion_ceiling import top_iou

from activegeo.data.samples import satellite_target
from activegeo.eval.ambiguity import STRATA, dataset_episode_ambiguity, stratum
from activegeo.eval.metrics import paired_difference
from activegeo.geometry.pose_prior import VIEW_TRACKS_WEIGHT, ViewTracks, pose_prior_for
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.models.reid import point_cell
from activegeo.rollout.policies import FixedKPolicy
from activegeo.utils.precision import autocast


@torch.no_grad()
def chunk_rows(loc, tok, ds, cache, prior, eps, prompt, precision, unbanded, banded_tracks,
               cell_tracks, cell_sigma) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray]]:
    """-> (per-episode IoUs by row, per view k = 2..4 whether the band-restricted match's top
    cell is the target's, on the episodes whose view k shows the target)."""
    px, sat_px = loc.config["uav_px"], loc.config["sat_px"]
    feats = cache.get_many([e.scene for e in eps])
    targets = [ds.target(e.scene, e.target) for e in eps]
    later = [FixedKPolicy(4).view_order(e, f.available.numpy())[:3] for e, f in zip(eps, feats, strict=True)]
    sat = torch.stack([f.sat for f in feats])
    gt = torch.stack([satellite_target(t, sat_px, sat_px) for t in targets])
    batch = make_prompt_batch(eps, px, tok, prompt)
    out, top1 = {}, {}
    with autocast(precision, sat.device):
        tokens, pad = loc.encode_prompt(batch)
        q1 = loc.init_query(tokens, pad, torch.stack([f.views[e.initial_view - 1] for e, f in zip(eps, feats, strict=True)]))
        out["1 view"] = top_iou(loc.decode(q1, pad, sat), gt)
        initial = torch.tensor([e.initial_view for e in eps])
        first = prior.log_prior(initial, batch.location())
        out["1 view + its pose prior"] = top_iou(loc.decode(q1, pad, sat, sat_log_prior=first), gt)
        perfect, model, banded, true_cells, model_cells = (first.clone() for _ in range(5))
        bands = prior.view_log_prior(initial, batch.location(), loc.view_grid)  # (B, M, N)
        for step in range(3):
            k = step + 2
            ids = [o[step] for o in later]
            own = torch.tensor([t.points[v - 1] if t.points[v - 1] is not None else (float("nan"),) * 2
                                for t, v in zip(targets, ids, strict=True)]) / px
            perfect = perfect + prior.log_prior(torch.tensor(ids), own)
            out[f"{k} views + GT tracks (perfect re-id)"] = top_iou(loc.decode(q1, pad, sat, sat_log_prior=perfect), gt)
            views = torch.stack([f.views[v - 1] for v, f in zip(ids, feats, strict=True)])
            logits = loc.reid_logits(q1, pad, views)  # (B, N) from Q_1's target slot; None without re-id
            if logits is None:
                continue
            ids = torch.tensor(ids)
            model = model + unbanded.log_prior(ids, logits)
            out[f"{k} views + the model's re-id tracks"] = top_iou(loc.decode(q1, pad, sat, sat_log_prior=model), gt)
            band = bands[torch.arange(len(eps)), ids - 1]
            banded = banded + banded_tracks.log_prior(ids, logits, band)
            out[f"{k} views + band re-id tracks x {banded_tracks.weight:g}"] = top_iou(
                loc.decode(q1, pad, sat, sat_log_prior=banded), gt)
            shown = torch.tensor([t.points[v - 1] is not None for t, v in zip(targets, ids.tolist(), strict=True)])
            cell = torch.tensor([point_cell(t.points[v - 1], px, loc.view_grid) if t.points[v - 1] is not None else 0
                                 for t, v in zip(targets, ids.tolist(), strict=True)])
            one_hot = torch.full_like(logits, -1e4, dtype=torch.float32).scatter(1, cell[:, None], 0.0)
            sigma = f"{cell_sigma:g}"
            true_cells = true_cells + cell_tracks.log_prior(ids, one_hot) * shown[:, None]
            out[f"{k} views + GT cell tracks ({sigma} m)"] = top_iou(loc.decode(q1, pad, sat, sat_log_prior=true_cells), gt)
            model_cells = model_cells + cell_tracks.log_prior(ids, logits, band)
            out[f"{k} views + band re-id cell tracks ({sigma} m)"] = top_iou(
                loc.decode(q1, pad, sat, sat_log_prior=model_cells), gt)
            match = (logits.float() + cell_tracks.band_scale * band.float()).argmax(1)
            top1[k] = (match == cell)[shown].numpy()
    return out, top1


def main() -> None:
    ap = episode_probe_parser(__doc__.splitlines()[0], episodes=2000)
    ap.add_argument("--track-weight", type=float, default=VIEW_TRACKS_WEIGHT,
                    help="weight of the band re-id tracks' log-mixture (the engine's --view-tracks)")
    ap.add_argument("--by-ambiguity", action="store_true", help="each row's gain on the ambiguity strata too")
    ap.add_argument("--cell-sigma-m", type=float, default=8.0,
                    help="the tube of the cell-track rows, metres (a view cell is ~13 m wide at the scene centre)")
    ap.add_argument("--pose-noise-deg", type=float, default=0.0, help="yaw and pitch error of each view's pose, sd")
    ap.add_argument("--sigma-m", type=float, default=None, help="the satellite tube's width (default: the prior's)")
    ap.add_argument("--band-sigma", type=float, default=None, help="the band's width, image widths (default: the prior's)")
    args = ap.parse_args()
    probe = open_episode_probe(args)
    loc, tok, ds, cache, eps, precision = probe.loc, probe.tok, probe.ds, probe.cache, probe.episodes, probe.precision
    prior = pose_prior_for(ds, loc.sat_grid)
    prior = dataclasses.replace(prior, pose_noise_deg=args.pose_noise_deg, sigma_m=args.sigma_m or prior.sigma_m,
                                band_sigma=args.band_sigma or prior.band_sigma)
    banded = prior.view_tracks(loc.view_grid, args.track_weight)
    unbanded = ViewTracks(banded.cells, 1.0)
    cell_tracks = dataclasses.replace(prior, sigma_m=args.cell_sigma_m).view_tracks(loc.view_grid, 1.0)
    chunks = [chunk_rows(loc, tok, ds, cache, prior, eps[lo:lo + 128], args.prompt, precision, unbanded, banded,
                         cell_tracks, args.cell_sigma_m)
              for lo in range(0, len(eps), 128)]
    ious = {k: np.concatenate([c[0][k] for c in chunks]) for k in chunks[0][0]}
    top1 = {k: np.concatenate([c[1][k] for c in chunks]) for k in chunks[0][1]}
    scenes = [e.scene for e in eps]
    noise = f"; pose noise {args.pose_noise_deg:g} deg, tube {prior.sigma_m:g} m, band {prior.band_sigma:g}" \
        if args.pose_noise_deg else ""
    print(f"{args.localizer} on {args.split} ({len(eps)} episodes, prompt {args.prompt}; later views = fixed-k's{noise})")
    for k, v in ious.items():
        d = paired_difference(v.tolist(), ious["1 view"].tolist(), scenes)
        print(f"  {k:38s} mIoU {v.mean():.3f}  vs 1 view {d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]")
    if args.by_ambiguity:
        strata = np.array([stratum(dataset_episode_ambiguity(ds, prior, e)) for e in eps])
        counts = ", ".join(f"{s} {np.sum(strata == s)}" for s in STRATA)
        print(f"by ambiguity of the initial view ({counts}), vs 1 view + its pose prior:")
        ref = ious["1 view + its pose prior"]
        for k, v in ious.items():
            cells = []
            for s in STRATA[:2]:
                m = strata == s
                d = paired_difference(v[m].tolist(), ref[m].tolist(), np.array(scenes)[m].tolist()) if m.any() else None
                cells.append(f"{s} {d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]" if d else f"{s} -")
            print(f"  {k:38s} " + "  ".join(cells))
    if top1:
        print("band-restricted match, top-1 cell in the later views that show the target: "
              + ", ".join(f"view {k} {v.mean():.3f} ({len(v)})" for k, v in top1.items() if len(v)))
    d = paired_difference(ious["2 views + GT tracks (perfect re-id)"].tolist(),
                          ious["1 view + its pose prior"].tolist(), scenes)
    print(f"a second view's track with perfect re-id - the first view's prior alone: {d['diff']:+.3f} "
          f"[{d['lo']:+.3f}, {d['hi']:+.3f}]")


if __name__ == "__main__":
    main()

"""Where the IoU goes: the wrong object, or a loose box on the right one?

    python benchmarks/error_budget.py --data data/demo --localizer runs/demo/runs/multiview \
        [--split test] [--episodes 2000] [--prompt P+B+L]

The same episodes through the multi-view localizer, views 2-4 those of the fixed-k baselines:
- ``1 view``: Q_1 decoded, no prior; ``1 view + pose prior``: with the prompt's pose prior
  (what ``activegeo eval --pose-prior`` adds);
- ``k views + prior + band + tracks``: Attn_mv reads views 2..k with the prompt's epipolar
  band (``--epipolar``), decoded with the pose prior and each read view's tracks
  (``--view-tracks``, weight ``--view-tracks``; 0 leaves them out): what the demo's fixed-k
  rows do;
- ``1 view + GT cell``: the prior replaced by the target's own satellite cell (all others
  ruled out): the box the decoder draws once the cell is known.

Columns: ``mIoU``; ``on target``: share of episodes whose top box centre lies inside the
ground-truth box; ``IoU | on``: the mean IoU of those; ``GT centre``: the mean IoU with the
predicted box moved to the ground-truth centre (its size kept); ``GT size``: the predicted
centre with the ground-truth size; ``err px``: the median centre error in satellite pixels; ``vs prior``: the paired mIoU difference
to ``1 view + pose prior`` (95% interval, clustered by scene).
The last lines: for the demo's 1-view row (with the prior), what finding the right object
every time could add at most (``IoU | on`` - ``mIoU``, if the episodes now off target were as
tight as those on it), and what exact centres would add (``GT centre`` - ``mIoU``).
"""

from __future__ import annotations

import numpy as np
import torch
from bench_localizer import episode_probe_parser, open_episode_probe

from activegeo.data.samples import satellite_target
from activegeo.eval.metrics import paired_difference
from activegeo.geometry import boxes as bx
from activegeo.geometry.pose_prior import VIEW_TRACKS_WEIGHT, pose_prior_for
from activegeo.models.blocks import top_box
from activegeo.models.losses import centre_cell
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.rollout.policies import FixedKPolicy
from activegeo.utils.precision import autocast


def box_columns(box: torch.Tensor, gt: torch.Tensor, sat_px: int) -> dict[str, np.ndarray]:
    """Top boxes and ground truth (B, 4) normalized cxcywh -> per-episode IoU, on-target flag,
    IoU at the GT centre, IoU with the GT size, centre error (satellite pixels)."""
    box, gt = box.double(), gt.double()

    def iou(b):
        return bx.iou(bx.cxcywh_to_xyxy(b), bx.cxcywh_to_xyxy(gt)).numpy()

    inside = ((box[:, :2] - gt[:, :2]).abs() <= gt[:, 2:] / 2).all(1).numpy()
    return {"iou": iou(box), "on": inside, "gt_centre": iou(torch.cat([gt[:, :2], box[:, 2:]], 1)),
            "gt_size": iou(torch.cat([box[:, :2], gt[:, 2:]], 1)),
            "err": ((box[:, :2] - gt[:, :2]) * sat_px).norm(dim=1).numpy()}


def later_label(k: int, tracks) -> str:
    """The row name of k views (the read views' tracks named when they count)."""
    return f"{k} views + prior + band" + (f" + tracks x {tracks.weight:g}" if tracks.weight else "")


@torch.no_grad()
def chunk_rows(loc, tok, ds, cache, prior, tracks, eps, prompt, precision) -> dict[str, dict[str, np.ndarray]]:
    px, sat_px = loc.config["uav_px"], loc.config["sat_px"]
    feats = cache.get_many([e.scene for e in eps])
    later = [FixedKPolicy(4).view_order(e, f.available.numpy())[:3] for e, f in zip(eps, feats, strict=True)]
    sat = torch.stack([f.sat for f in feats])
    gt = torch.stack([satellite_target(ds.target(e.scene, e.target), sat_px, sat_px) for e in eps])
    batch = make_prompt_batch(eps, px, tok, prompt)
    first_view, where = torch.tensor([e.initial_view for e in eps]), batch.location()
    first = prior.log_prior(first_view, where)
    bands = prior.view_log_prior(first_view, where, loc.view_grid)
    cell = centre_cell(gt, loc.sat_grid)
    known = torch.full_like(first, -1e4).scatter_(1, cell[:, None], 0.0)
    out = {}
    with autocast(precision, sat.device):
        tokens, pad = loc.encode_prompt(batch)
        q = loc.init_query(tokens, pad, torch.stack([f.views[e.initial_view - 1] for e, f in zip(eps, feats,
                                                                                                    strict=True)]))
        for name, lp in (("1 view", None), ("1 view + pose prior", first), ("1 view + GT cell", known)):
            out[name] = top_box(loc.decode(q, pad, sat, sat_log_prior=lp))[0]
        for step in range(3):
            ids = torch.tensor([o[step] for o in later])
            views = torch.stack([f.views[v - 1] for v, f in zip(ids.tolist(), feats, strict=True)])
            band = bands[torch.arange(len(eps)), ids - 1]
            if tracks.weight:  # the read view's match, from the slot before it, as in the engine
                first = first + tracks.log_prior(ids, loc.reid_logits(q, pad, views), band)
            q = loc.update_query(q, pad, views, view_log_prior=band)
            out[later_label(step + 2, tracks)] = top_box(loc.decode(q, pad, sat, sat_log_prior=first))[0]
    return {k: box_columns(v.float(), gt, sat_px) for k, v in out.items()}


def main() -> None:
    ap = episode_probe_parser(__doc__.splitlines()[0], episodes=2000)
    ap.add_argument("--view-tracks", type=float, default=VIEW_TRACKS_WEIGHT,
                    help="weight of the read views' tracks in the k-view rows (0 = none)")
    args = ap.parse_args()
    probe = open_episode_probe(args)
    prior = pose_prior_for(probe.ds, probe.loc.sat_grid)
    tracks = prior.view_tracks(probe.loc.view_grid, args.view_tracks)
    chunks = [chunk_rows(probe.loc, probe.tok, probe.ds, probe.cache, prior, tracks, probe.episodes[lo:lo + 128],
                         args.prompt, probe.precision) for lo in range(0, len(probe.episodes), 128)]
    rows = {k: {c: np.concatenate([ch[k][c] for ch in chunks]) for c in chunks[0][k]} for k in chunks[0]}
    print(f"{args.localizer} on {args.split} ({len(probe.episodes)} episodes, prompt {args.prompt}; "
          "later views = fixed-k's)")
    print(f"  {'':40s}{'mIoU':>7}{'on target':>11}{'IoU | on':>10}{'GT centre':>11}{'GT size':>9}{'err px':>8}"
          f"  vs prior")
    scenes = [e.scene for e in probe.episodes]
    for name in ("1 view", "1 view + pose prior", *(later_label(k, tracks) for k in (2, 3, 4)), "1 view + GT cell"):
        r = rows[name]
        d = paired_difference(r["iou"].tolist(), rows["1 view + pose prior"]["iou"].tolist(), scenes)
        print(f"  {name:40s}{r['iou'].mean():7.3f}{r['on'].mean():11.3f}{r['iou'][r['on']].mean():10.3f}"
              f"{r['gt_centre'].mean():11.3f}{r['gt_size'].mean():9.3f}{np.median(r['err']):8.2f}"
              f"  {d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]")
    r = rows["1 view + pose prior"]
    print(f"1 view + pose prior: the right object every time could add at most "
          f"{r['iou'][r['on']].mean() - r['iou'].mean():+.3f}; exact centres would add "
          f"{r['gt_centre'].mean() - r['iou'].mean():+.3f}")


if __name__ == "__main__":
    main()

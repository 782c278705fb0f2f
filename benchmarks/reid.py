"""Re-identification: does the localizer find the prompted target again in a later view?

    python benchmarks/reid.py --data data/demo --localizer runs/demo/runs/multiview \
        [--split test] [--pairs 600] [--prompt P+B+L]
    python benchmarks/reid.py --data data/demo --localizer runs/demo/runs/multiview --pose-prior
    python benchmarks/reid.py --data data/demo --encoder runs/demo/runs/encoder   # the encoder alone

Probe pairs (target, view a, view b) with the target's visibility >= 0.5 in both
(:mod:`activegeo.eval.reid`).  Rows:
- ``localizer Attn_mv``: the prompt in view a gives Q_1 = Attn_init(P, F_a); the cell of
  view b that Attn_mv attends to most when it reads view b, against the target's cell;
- with ``--pose-prior`` (the demo's localizer: pose prior and epipolar band),
  ``localizer Attn_mv + band``: the same with the prompt's epipolar band in view b added to
  the re-id match (``PosePrior.view_log_prior``), and ``epipolar band alone``: the band's
  best cell, the camera geometry without any image;
- ``localizer sat heat map``: the satellite cell with the highest target-centre logit of
  Q_1 (view a -> satellite), against the cell holding the target's box centre;
- ``features NN drone->drone`` / ``drone->satellite``: cosine nearest neighbour of view a's
  feature at the target's cell among view b's (the satellite's) cells — the view-robust
  encoder's embeddings for a ``dual`` localizer, the image encoder's tokens without their
  positional encoding otherwise.
Top-1 and within-one-cell accuracies against chance, top-1 by azimuth gap, and ``on target``:
the share whose predicted cell lies on the target's own visible box (its centre inside the box
grown by half a cell) — a miss of the point's cell that still finds the object.  The last
line is the localizer's drone -> drone top-1 (with the band under ``--pose-prior``; the
encoder's with ``--encoder`` alone).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import prompt_item
from activegeo.eval.reid import nearest_neighbour_cells, on_box, probe_pairs, score
from activegeo.geometry.boxes import cxcywh_to_xyxy, denormalize
from activegeo.geometry.pose_prior import pose_prior_for
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.feature_cache import images_to_tensor
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.models.reid import DualEncoder
from activegeo.train.encoder import load_trained_encoder


def feature_fn(encoder):
    """Images -> (B, N, e) features for nearest-neighbour matching (no positional encoding)."""
    if isinstance(encoder, DualEncoder):
        return encoder.reid_embeddings
    if hasattr(encoder, "body") and hasattr(encoder, "proj"):  # SmallCNN
        return lambda x: encoder.proj(encoder.body(x * 2 - 1)).flatten(2).transpose(1, 2)
    raise SystemExit(f"no feature probe for a {type(encoder).__name__} encoder")


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--localizer", help="a multiview (or base) localizer run")
    ap.add_argument("--encoder", help="a view-robust encoder run (`activegeo train encoder`), probed alone")
    ap.add_argument("--split", default="test")
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--prompt", default="P+B+L")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pose-prior", action="store_true",
                    help="also the localizer with the prompt's epipolar band (needs camera poses)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    if not (args.localizer or args.encoder):
        raise SystemExit("give --localizer RUN or --encoder RUN")
    if args.pose_prior and not args.localizer:
        raise SystemExit("--pose-prior probes a localizer: give --localizer RUN")
    ds = GeoDataset(args.data, args.split)
    pairs = probe_pairs(ds, args.pairs, args.seed)
    if not pairs:
        raise SystemExit("no probe pair (no target seen by two views with visibility >= 0.5)")
    if args.localizer:
        loc, tok, _ = load_trained_localizer(args.localizer)
        nn_fn, sat_fn = feature_fn(loc.uav_encoder), feature_fn(loc.sat_encoder)
    else:
        loc = tok = None
        nn_fn = sat_fn = load_trained_encoder(args.encoder)[0]
    uav_px = int(ds.load_view(pairs[0].scene, pairs[0].view_a).shape[1])
    sat_px = int(ds.load_satellite(pairs[0].scene).shape[1])
    side_v, side_s = -(-uav_px // 8), -(-sat_px // 8)
    truth_b = np.array([p.cell_b for p in pairs])
    truth_s = np.array([p.cell_sat for p in pairs])
    gaps = np.array([p.azimuth_gap_deg for p in pairs])
    prior = pose_prior_for(ds, loc.sat_grid) if args.pose_prior else None
    preds = {k: [] for k in ("attn", "attn_band", "band", "heat", "nn_dd", "nn_ds")}
    for lo in range(0, len(pairs), 64):
        chunk = pairs[lo:lo + 64]
        va = images_to_tensor([ds.load_view(p.scene, p.view_a) for p in chunk], "cpu")
        vb = images_to_tensor([ds.load_view(p.scene, p.view_b) for p in chunk], "cpu")
        sat = images_to_tensor([ds.load_satellite(p.scene) for p in chunk], "cpu")
        if loc is not None:
            items = [prompt_item(ds.target(p.scene, p.target), p.view_a, uav_px) for p in chunk]
            batch = make_prompt_batch(items, uav_px, tok, args.prompt)
            tokens, pad = loc.encode_prompt(batch)
            q1 = loc.init_query(tokens, pad, loc.encode_views(va))
            _, attn = loc.update_query(q1, pad, loc.encode_views(vb), need_weights=True)
            preds["attn"].append(attn.argmax(1).numpy())
            if prior is not None:
                first = torch.tensor([p.view_a for p in chunk])
                later = torch.tensor([p.view_b for p in chunk]) - 1
                bands = prior.view_log_prior(first, batch.location(), loc.view_grid)[torch.arange(len(chunk)), later]
                _, attn = loc.update_query(q1, pad, loc.encode_views(vb), need_weights=True, view_log_prior=bands)
                preds["attn_band"].append(attn.argmax(1).numpy())
                preds["band"].append(bands.argmax(1).numpy())
            preds["heat"].append(loc.decode(q1, pad, loc.encode_satellite(sat))["sat_attn"].argmax(1).numpy())
        cells_a = torch.tensor([p.cell_a for p in chunk])
        preds["nn_dd"].append(nearest_neighbour_cells(nn_fn, va, cells_a, vb))
        fa = torch.nn.functional.normalize(nn_fn(va).float(), dim=-1)[torch.arange(len(chunk)), cells_a]
        fs = torch.nn.functional.normalize(sat_fn(sat).float(), dim=-1)
        preds["nn_ds"].append(torch.einsum("be,bne->bn", fa, fs).argmax(1).numpy())
    preds = {k: np.concatenate(v) for k, v in preds.items() if v}

    print(f"{len(pairs)} probe pairs from {args.split} ({len(ds.scenes)} scenes), prompt {args.prompt}; "
          f"drone grid {side_v}x{side_v}, satellite grid {side_s}x{side_s}")
    print(f"{'probe':<28}{'top-1':>8}{'within 1':>10}{'chance':>9}{'chance w1':>11}"
          f"{'0-60°':>8}{'60-120°':>9}{'120-180°':>10}{'on target':>11}")
    # the target's visible box in view b (xyxy UAV px) and on the satellite (xyxy satellite px)
    boxes_b = np.array([denormalize(cxcywh_to_xyxy(np.asarray(ds.target(p.scene, p.target).views[p.view_b - 1], float)),
                                    uav_px, uav_px) for p in pairs])
    boxes_s = np.array([ds.target(p.scene, p.target).sat_box for p in pairs])
    drone, satellite = (truth_b, side_v, boxes_b, uav_px), (truth_s, side_s, boxes_s, sat_px)
    rows = [("localizer Attn_mv (d->d)", "attn", drone),
            ("localizer Attn_mv + band", "attn_band", drone),
            ("epipolar band alone", "band", drone),
            ("localizer sat heat map", "heat", satellite),
            ("features NN drone->drone", "nn_dd", drone),
            ("features NN drone->sat", "nn_ds", satellite)]
    rows = [(name, preds[key], *where) for name, key, where in rows if key in preds]
    for name, pred, truth, side, boxes, px in rows:
        s = score(pred, truth, side)
        by_gap = [np.mean(pred[m] == truth[m]) if m.any() else float("nan")
                  for m in ((gaps < 60), (gaps >= 60) & (gaps < 120), (gaps >= 120))]
        target = on_box(pred, boxes, px, side).mean()
        print(f"{name:<28}{s['top1']:>8.3f}{s['within1']:>10.3f}{s['chance_top1']:>9.3f}"
              f"{s['chance_within1']:>11.3f}{by_gap[0]:>8.3f}{by_gap[1]:>9.3f}{by_gap[2]:>10.3f}{target:>11.3f}")
    same = float(np.mean(np.array([p.cell_a for p in pairs]) == truth_b))
    print(f"reference: 'the same cell as in view a' scores {same:.3f}")
    if loc is not None:
        key, how = ("attn_band", " with the epipolar band") if prior is not None else ("attn", "")
        print(f"localizer re-identification top-1 (drone -> drone){how}: "
              f"{score(preds[key], truth_b, side_v)['top1']:.3f}")
    else:
        print(f"encoder re-identification top-1 (drone -> drone): {score(preds['nn_dd'], truth_b, side_v)['top1']:.3f}")


if __name__ == "__main__":
    main()

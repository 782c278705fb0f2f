"""How much can a second view add at all?  Fusion with perfect re-identification.

    python benchmarks/fusion_ceiling.py --data data/demo --localizer runs/demo/runs/multiview \
        [--split test] [--episodes 600] [--prompt P+B+L]

Views 2, 3 and 4 are those of the fixed-k baselines (one seeded permutation for every k, no
visibility filter).  Rows, each a mean IoU on the same episodes with its paired difference to the
first view alone (95% interval, clustered by scene):
- ``1 view``: Q_1 decoded (the multi-view model at one view);
- ``2 views, the model``: Attn_mv's update with the second view (what ``fixed 2`` scores);
- ``view 2 alone, its own prompt``: the second view prompted with its ground-truth point,
  box and text, the first ignored (episodes whose target view 2 shows);
- ``perfect re-id, mixture`` / ``product``: the two prompted views' satellite target maps
  combined, ``(p_1 + p_2) / 2`` or ``p_1 p_2``, then decoded with Q_1
  (``Localizer.decode(sat_log_prior=...)``); where view 2 does not show the target it adds
  nothing.  Re-identification is free here, so this bounds what fusing two views' maps can win;
- ``model's re-id, mixture``: the same, but view 2's prompt is the point at the cell Attn_mv
  attends to most (plus the text) — what the model's own re-identification allows;
- ``better of the two (uses GT)``: the per-episode max of view 1 and view 2 prompted;
- ``4 views, the model`` and ``perfect re-id, mixture of 3 / 4 views``: the same with views
  3 and 4 of the fixed-k order (with three or four views the maps can outvote a wrong one).
Then how often both prompted views miss (IoU < 0.1) and whether on the same place (their
boxes overlap by IoU > 0.5): errors the views share are what no fusion can fix.  The last
line is the ceiling: perfect re-id mixture minus one view.
"""

from __future__ import annotations

import numpy as np
import torch
from bench_localizer import episode_probe_parser, open_episode_probe

from activegeo.data.samples import prompt_item, satellite_target
from activegeo.eval.metrics import paired_difference
from activegeo.geometry import boxes as bx
from activegeo.models.blocks import top_box
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.rollout.policies import FixedKPolicy
from activegeo.utils.precision import autocast

ROWS = ("1 view", "2 views, the model", "view 2 alone, its own prompt", "perfect re-id, mixture",
        "perfect re-id, product", "model's re-id, mixture", "better of the two (uses GT)",
        "4 views, the model", "perfect re-id, mixture of 3 views", "perfect re-id, mixture of 4 views")


def top_iou(out: dict, gt: torch.Tensor) -> np.ndarray:
    """Decode output, gt (B, 4) normalized cxcywh -> (B,) IoU of the top box."""
    box = top_box(out)[0].double()
    return bx.iou(bx.cxcywh_to_xyxy(box), bx.cxcywh_to_xyxy(gt.double())).numpy()


def mixture_prior(lp1: torch.Tensor, others: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Log-prior that turns view 1's map ``lp1`` (B, Ns) into the mean of its probabilities and
    those of every other view's map ``lp`` (B, Ns) in the rows where ``use`` (B,) bool holds."""
    total, count = lp1.exp(), torch.ones(lp1.shape[0], 1)
    for lp, use in others:
        total = total + torch.where(use[:, None], lp.exp(), 0.0)
        count = count + use[:, None].float()
    return torch.log((total / count).clamp_min(1e-30)) - lp1


@torch.no_grad()
def fuse_chunk(loc, tok, ds, cache, eps, prompt: str, precision: str) -> dict[str, np.ndarray]:
    """IoUs of every row of ROWS for one chunk of episodes (NaN where a row does not apply)."""
    px, sat_px = loc.config["uav_px"], loc.config["sat_px"]
    grid = loc.uav_encoder.grid(px)
    feats = cache.get_many([e.scene for e in eps])
    targets = [ds.target(e.scene, e.target) for e in eps]
    # views 2, 3, 4 of the fixed-k order (the same permutation for every k)
    later = [FixedKPolicy(4).view_order(e, f.available.numpy())[:3] for e, f in zip(eps, feats, strict=True)]
    sat = torch.stack([f.sat for f in feats])
    gt = torch.stack([satellite_target(t, sat_px, sat_px) for t in targets])

    def tokens_of(step: int) -> torch.Tensor:  # (B, N, d): each episode's view at ``step`` (0 = initial)
        ids = [e.initial_view if step == 0 else order[step - 1] for e, order in zip(eps, later, strict=True)]
        return torch.stack([f.views[v - 1] for v, f in zip(ids, feats, strict=True)])

    def prompted(step: int):
        """Each episode's view ``step`` prompted with its own ground truth -> (its map, shows)."""
        shows = torch.tensor([t.points[o[step - 1] - 1] is not None for t, o in zip(targets, later, strict=True)])
        # rows whose view does not show the target get view 1's prompt; their map is ignored
        items = [prompt_item(t, o[step - 1], px) if s else e
                 for t, o, s, e in zip(targets, later, shows, eps, strict=True)]
        tok_s, pad_s = loc.encode_prompt(make_prompt_batch(items, px, tok, prompt))
        o = loc.decode(loc.init_query(tok_s, pad_s, tokens_of(step)), pad_s, sat)
        return o, shows

    out: dict[str, np.ndarray] = {}
    with autocast(precision, sat.device):
        tokens, pad = loc.encode_prompt(make_prompt_batch(eps, px, tok, prompt))
        q1 = loc.init_query(tokens, pad, tokens_of(0))
        o1 = loc.decode(q1, pad, sat)
        q, attn = loc.update_query(q1, pad, tokens_of(1), need_weights=True)
        out["2 views, the model"] = top_iou(loc.decode(q, pad, sat), gt)
        for step in (2, 3):
            q = loc.update_query(q, pad, tokens_of(step))
        out["4 views, the model"] = top_iou(loc.decode(q, pad, sat), gt)
        maps = [prompted(step) for step in (1, 2, 3)]
        # the model's own re-identification: the cell Attn_mv looks at most, as a point
        cells = attn.float().argmax(1).tolist()
        items3 = [{"point": ((c % grid[1] + 0.5) * px / grid[1], (c // grid[1] + 0.5) * px / grid[0]),
                   "box": None, "text": e.text} for c, e in zip(cells, eps, strict=True)]
        tok3, pad3 = loc.encode_prompt(make_prompt_batch(items3, px, tok, "P+L"))
        o3 = loc.decode(loc.init_query(tok3, pad3, tokens_of(1)), pad3, sat)
        lp1, lp3 = (torch.log_softmax(o["sat_attn"].float(), -1) for o in (o1, o3))
        lps = [(torch.log_softmax(o["sat_attn"].float(), -1), shows) for o, shows in maps]
        for k, name in ((2, "perfect re-id, mixture"), (3, "perfect re-id, mixture of 3 views"),
                        (4, "perfect re-id, mixture of 4 views")):
            out[name] = top_iou(loc.decode(q1, pad, sat, sat_log_prior=mixture_prior(lp1, lps[: k - 1])), gt)
        lp2, shows2 = lps[0]
        product = loc.decode(q1, pad, sat, sat_log_prior=torch.where(shows2[:, None], lp2, 0.0))
        reid_mixed = loc.decode(q1, pad, sat, sat_log_prior=mixture_prior(lp1, [(lp3, torch.ones_like(shows2))]))
    out["1 view"] = top_iou(o1, gt)
    # where the two prompted views' answers land relative to each other
    out["agreement"] = np.where(shows2.numpy(), top_iou(o1, top_box(maps[0][0])[0]), np.nan)
    alone = top_iou(maps[0][0], gt)
    out["view 2 alone, its own prompt"] = np.where(shows2.numpy(), alone, np.nan)
    out["perfect re-id, product"] = top_iou(product, gt)
    out["model's re-id, mixture"] = top_iou(reid_mixed, gt)
    out["better of the two (uses GT)"] = np.where(shows2.numpy(), np.maximum(out["1 view"], alone), out["1 view"])
    return out


def main() -> None:
    args = episode_probe_parser(__doc__.splitlines()[0], episodes=600).parse_args()
    probe = open_episode_probe(args)
    loc, tok, ds, cache, eps, precision = probe.loc, probe.tok, probe.ds, probe.cache, probe.episodes, probe.precision
    chunks = [fuse_chunk(loc, tok, ds, cache, eps[lo:lo + 128], args.prompt, precision)
              for lo in range(0, len(eps), 128)]
    ious = {k: np.concatenate([c[k] for c in chunks]) for k in (*ROWS, "agreement")}
    scenes = np.array([e.scene for e in eps])
    print(f"{args.localizer} on {args.split} ({len(eps)} episodes, prompt {args.prompt}; "
          "second view = fixed 2's)")
    for k in ROWS:
        ok = ~np.isnan(ious[k])
        d = paired_difference(ious[k][ok].tolist(), ious["1 view"][ok].tolist(), scenes[ok].tolist())
        print(f"  {k:32s} mIoU {ious[k][ok].mean():.3f} (n={ok.sum()})  vs 1 view {d['diff']:+.3f} "
              f"[{d['lo']:+.3f}, {d['hi']:+.3f}]")
    # are the views wrong about the same thing?  (episodes whose view 2 shows the target)
    miss1, miss2 = ious["1 view"] < 0.1, ious["view 2 alone, its own prompt"] < 0.1
    shown = ~np.isnan(ious["agreement"])
    both = miss1 & miss2 & shown
    print(f"  view 1 misses (IoU < 0.1) in {miss1[shown].mean():.1%}; of those, view 2 prompted misses too in "
          f"{both.sum() / max((miss1 & shown).sum(), 1):.1%}, on the same place (boxes' IoU > 0.5) in "
          f"{(both & (ious['agreement'] > 0.5)).sum() / max(both.sum(), 1):.1%} of the double misses")
    d = paired_difference(ious["perfect re-id, mixture"].tolist(), ious["1 view"].tolist(), scenes.tolist())
    print(f"ceiling of fusing two views (perfect re-id, mixture) - 1 view: {d['diff']:+.3f} "
          f"[{d['lo']:+.3f}, {d['hi']:+.3f}]")


if __name__ == "__main__":
    main()

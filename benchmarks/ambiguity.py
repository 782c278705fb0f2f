"""Where could a second view pay? Evaluations split by the initial view's geometric ambiguity.

    python benchmarks/ambiguity.py --data runs/demo/data \
        --runs runs/demo/eval/test-PBL-multiview-fixed1 runs/demo/eval/test-PBL-fixed2 ... \
        [--split test] [--margin-m 4]

Model-free strata of the runs' common episodes (:mod:`activegeo.eval.ambiguity`):
``unambiguous`` (no look-alike fits the initial prompt's ground track), ``resolvable`` (one does,
and some later view that shows the target leaves one candidate) and ``unresolvable``.  Per run
and stratum: mIoU; the paired difference to the first run (``--runs``' first, 95% interval
clustered by scene); the share of the stratum's episodes whose flown views include a resolving
one.  Then the bound: if every resolvable episode of the first run scored its unambiguous
episodes' mean, the mIoU would rise by (resolvable share) x (that gap) — what identification
by more views could add at most.  Last, per later run, its views at a cost of ``--lam`` a view:
kept only in the strata where they earn it over the first run
(:func:`~activegeo.eval.ambiguity.keep_where_views_pay`), the mIoU and views of that
combination against the run's own.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from activegeo.data.dataset import GeoDataset
from activegeo.eval.ambiguity import (
    STRATA,
    dataset_episode_ambiguity,
    keep_where_views_pay,
    stratum,
)
from activegeo.eval.metrics import paired_difference
from activegeo.geometry.pose_prior import pose_prior_for
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_jsonl


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--runs", nargs="+", required=True, help="evaluation folders (episodes.jsonl); the first is the reference")
    ap.add_argument("--margin-m", type=float, default=4.0, help="a look-alike fits a track within the target's distance + this")
    ap.add_argument("--lam", type=float, default=0.01, help="cost of a view for the strata where views pay (GRPO's λ)")
    args = ap.parse_args()
    try:
        ds = GeoDataset(args.data, args.split)
        prior = pose_prior_for(ds, (1, 1))
        rows = {}
        for run in args.runs:
            path = Path(run) / "episodes.jsonl"
            if not path.is_file():
                raise UserError("no episodes.jsonl: not an evaluation folder", run)
            rows[Path(run).name] = {r["episode"]: r for r in read_jsonl(path)}
    except UserError as exc:
        sys.exit(f"error: {exc}")
    names = list(rows)
    episodes = {e.episode: e for e in ds.episodes}
    common = sorted(set.intersection(*(set(r) for r in rows.values())) & set(episodes))
    strata, flown_resolves = [], {n: [] for n in names}
    for i in common:
        amb = dataset_episode_ambiguity(ds, prior, episodes[i], args.margin_m)
        strata.append(stratum(amb))
        for n in names:
            flown_resolves[n].append(bool(amb.resolving_views & set(rows[n][i]["views"][1:])))
    strata = np.array(strata)
    scenes = np.array([episodes[i].scene for i in common])
    iou = {n: np.array([rows[n][i]["final_iou"] for i in common]) for n in names}
    views = {n: np.array([rows[n][i]["num_views"] for i in common]) for n in names}
    print(f"{len(common)} episodes in {len(set(scenes))} scenes; margin {args.margin_m:g} m; "
          + ", ".join(f"{s} {np.mean(strata == s):.1%}" for s in STRATA))
    ref = names[0]
    print(f"{'run':34s} {'stratum':13s} {'mIoU':>6s} {'views':>5s}  {'vs ' + ref:>28s}  flown view resolves")
    for n in names:
        for s in ("all",) + STRATA:
            m = np.ones(len(common), bool) if s == "all" else strata == s
            if not m.any():
                continue
            d = paired_difference(iou[n][m], iou[ref][m], scenes[m])
            vs = "" if n == ref else f"{d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]"
            share = np.mean(np.array(flown_resolves[n])[m]) if s == "resolvable" else float("nan")
            print(f"{n:34s} {s:13s} {iou[n][m].mean():6.3f} {views[n][m].mean():5.2f}  {vs:>28s}  "
                  + ("" if np.isnan(share) else f"{share:.1%}"))
    unamb, resolv = strata == "unambiguous", strata == "resolvable"
    bound = resolv.mean() * (iou[ref][unamb].mean() - iou[ref][resolv].mean()) if unamb.any() and resolv.any() else 0.0
    print(f"resolving every resolvable episode of {ref} to its unambiguous mean would add at most {bound:+.3f}")
    for n in names[1:]:
        paid = keep_where_views_pay(strata, iou[ref], views[ref], iou[n], views[n], args.lam)
        print(f"{n} kept only in the strata where its views earn λ = {args.lam:g} a view ({', '.join(paid.kept) or 'none'}): "
              f"mIoU {paid.miou:.3f} at {paid.views:.2f} views against {iou[n].mean():.3f} at {views[n].mean():.2f} "
              f"({paid.miou - iou[n].mean():+.3f})")


if __name__ == "__main__":
    main()

"""What the track head adds: a track-head run's engine with and without its head, paired.

    python benchmarks/track_head.py --data runs/demo/data --localizer runs/demo/runs/track-head \
        [--split test] [--episodes 2000]

``--localizer`` is a run of ``activegeo train track-head`` (the multi-view localizer with its
:class:`~activegeo.models.track_head.TrackHead`).  On ``--split``'s later views that show the
target (fixed-k's first three of each episode) it prints the top-1 cell of the band-restricted
re-id match and of the head against the cell holding the target's point; then the engine's
fixed-k evaluation (``eval.run``'s path with the demo's pose prior, band and view tracks at
``VIEW_TRACKS_WEIGHT``) at 1-4 views with the head in the view tracks and without it (the same
localizer, its plain match), each against 1 view and the head against the match at each k,
paired on the same episodes (95% intervals clustered by scene).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from bench_localizer import episode_probe_parser, open_episode_probe

from activegeo.eval.metrics import paired_difference
from activegeo.eval.policies import make_policy
from activegeo.eval.run import episode_specs, prompt_batch, prompt_priors
from activegeo.geometry.pose_prior import VIEW_TRACKS_WEIGHT, pose_prior_for
from activegeo.rollout.engine import run_episodes
from activegeo.train.track_head import later_view_pairs, shown_rows, top1
from activegeo.utils.errors import UserError


def main() -> None:
    args = episode_probe_parser(__doc__.splitlines()[0], episodes=2000).parse_args()
    probe = open_episode_probe(args)
    loc, tok, ds, eps, precision = probe.loc, probe.tok, probe.ds, probe.episodes, probe.precision
    if loc.track_head is None:
        raise SystemExit(f"error: {args.localizer}: the localizer has no track head (a run of `activegeo train "
                         "track-head`)")
    try:
        prior = pose_prior_for(ds, loc.sat_grid)
    except UserError as exc:
        raise SystemExit(f"error: {exc}") from None
    rows = shown_rows(later_view_pairs(loc, tok, ds, probe.cache, prior, eps, args.prompt, precision))
    plain, learned = top1(loc.track_head, rows)
    print(f"{args.split} ({len(eps)} episodes, {len(rows['cell'])} later views that show the target): "
          f"top-1 cell, band-restricted match {plain:.3f}, head {learned:.3f}")
    specs, batch = episode_specs(ds, eps), prompt_batch(ds, eps, tok, args.prompt)
    with_head = prompt_priors(ds, loc, eps, batch, True, True, VIEW_TRACKS_WEIGHT)
    match = {**with_head, "view_tracks": dataclasses.replace(with_head["view_tracks"], head=None)}
    sat_px = int(ds.load_satellite(eps[0].scene).shape[1])
    ious = {}
    for name, priors, ks in (("match", match, (1, 2, 3, 4)), ("head", with_head, (2, 3, 4))):
        for k in ks:
            policy, _ = make_policy("fixed-k", loc, tok, args.data, k, 0, args.prompt)
            records = run_episodes(loc, probe.cache, specs, batch, policy, sat_px, precision=precision, **priors)
            ious[(name, k)] = np.array([r.final_iou for r in records])
    scenes = [e.scene for e in eps]
    one = ious[("match", 1)]
    print(f"engine, fixed k views (pose prior, band, view tracks x {VIEW_TRACKS_WEIGHT:g}), paired:")
    for (name, k), v in ious.items():
        d = paired_difference(v.tolist(), one.tolist(), scenes)
        line = f"  {k} views, {name + ' tracks':12s} mIoU {v.mean():.4f}  vs 1 view {d['diff']:+.4f} [{d['lo']:+.4f}, {d['hi']:+.4f}]"
        if name == "head":
            h = paired_difference(v.tolist(), ious[("match", k)].tolist(), scenes)
            line += f"  vs match tracks {h['diff']:+.4f} [{h['lo']:+.4f}, {h['hi']:+.4f}]"
        print(line)


if __name__ == "__main__":
    main()

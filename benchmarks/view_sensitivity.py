"""Does the multi-view localizer use a second view? Step-1 IoU against every candidate's.

    python benchmarks/view_sensitivity.py --data data/demo --localizer runs/demo/runs/multiview \
        [--split test] [--episodes 300] [--prompt P+B+L] [--pose-prior [--epipolar] [--view-tracks W]]

For each episode the initial view is decoded, then every unseen available view is added
in turn (the greedy oracle's lookahead, through the evaluation's engine and episode subset) and its IoU recorded.  A
localizer that ignores new views moves no box, and then no view policy, oracle included,
has anything to win.  Prints the mean step-1 IoU, the mean over candidates, the mean of the
best candidate (one oracle step), how much one view moves the IoU, the shares of episodes
where the best view gains more than the oracle's threshold (0.015) and than 0.10, and the
mean gain of one more view by how much of the target it shows (a localizer that fuses
views gains where the target is visible and loses nothing where it is not).
"""

from __future__ import annotations

import numpy as np
import torch
from bench_localizer import add_prior_flags, episode_probe_parser

from activegeo.data.dataset import GeoDataset
from activegeo.eval.run import evaluate
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.rollout.engine import STOP


class LookaheadRecorder:
    """A privileged policy that scores every candidate view once, records it (with the state the
    policy would see and the availability mask), and stops."""

    privileged = True

    def __init__(self):
        self.states: list[np.ndarray] = []
        self.available: list[np.ndarray] = []
        self.first: list[np.ndarray] = []
        self.candidates: list[np.ndarray] = []
        self.episodes: list = []

    def decide(self, ctx):
        rows, M = len(ctx.step), ctx.observed.shape[1]
        views = torch.arange(1, M + 1, device=ctx.observed.device).expand(rows, M)
        self.states.append(ctx.state.cpu().numpy())
        self.available.append(ctx.available.cpu().numpy())
        self.first.append(ctx.privileged.ious.cpu().numpy())
        self.episodes += ctx.episodes
        self.candidates.append(ctx.privileged.lookahead(views, ctx.available & ~ctx.observed).cpu().numpy())
        return torch.full((rows,), STOP, dtype=torch.long)


def main() -> None:
    ap = episode_probe_parser(__doc__.splitlines()[0], episodes=300)
    add_prior_flags(ap)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    loc, tok, _ = load_trained_localizer(args.localizer)
    recorder = LookaheadRecorder()
    ds = GeoDataset(args.data, args.split)
    evaluate(loc, tok, ds, recorder, args.prompt, max_episodes=args.episodes, precision=args.precision,
             pose_prior=args.pose_prior, epipolar=args.epipolar, view_tracks=args.view_tracks)
    u1 = np.concatenate(recorder.first)
    cand = np.concatenate(recorder.candidates)
    gain = cand - u1[:, None]
    best_gain = np.nanmax(gain, axis=1)
    moved = np.abs(gain[~np.isnan(gain)])
    print(f"{args.localizer} on {args.split} ({len(u1)} episodes, prompt {args.prompt})")
    print(f"  step-1 mIoU {u1.mean():.3f} | after one more view: mean over candidates {np.nanmean(cand):.3f}, "
          f"best candidate {np.nanmax(cand, axis=1).mean():.3f}")
    print(f"  |IoU change| per candidate: mean {moved.mean():.4f}, share < 0.005 {np.mean(moved < 0.005):.3f}")
    print(f"  episodes whose best view gains > 0.015: {np.mean(best_gain > 0.015):.3f}, "
          f"> 0.10: {np.mean(best_gain > 0.10):.3f}")
    # (episodes, M) share of the target each candidate view shows
    vis = np.stack([ds.target(e.scene, e.target).visibility for e in recorder.episodes])
    for label, sel in (("visibility >= 0.5", vis >= 0.5), ("0 < visibility < 0.5", (vis > 0) & (vis < 0.5)),
                       ("target not visible", vis <= 0)):
        g = gain[sel & ~np.isnan(gain)]
        print(f"  one more view, {label}: {len(g)} candidates, mean gain {g.mean():+.4f}, "
              f"up > 0.015 {np.mean(g > 0.015):.3f}, down < -0.015 {np.mean(g < -0.015):.3f}")


if __name__ == "__main__":
    main()

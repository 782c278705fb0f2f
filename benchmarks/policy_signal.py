"""Can a policy tell when a second view pays, and which one? The policy's state against the next view's gain.

    python benchmarks/policy_signal.py --data data/demo --localizer runs/demo/runs/multiview \
        [--fit-episodes 3000] [--split val] [--episodes 2000] [--prompt P+B+L] [--lam 0.01] \
        [--pose-prior [--epipolar] [--view-tracks W]]

A learned policy sees only the localizer's state (``Localizer.state_embedding``, what
:class:`~activegeo.policy.policy.ActionPolicy` reads) and which views it has seen.  For train
episodes (the fit) and ``--split`` episodes (the test of the fit) the initial view is decoded, its
state recorded, and every unseen view's IoU after adding it scored (the oracle's look-ahead,
through the evaluation's engine).  Then, on ``--split``:

- **when**: a ridge regression of the fixed-2 order's view gain (the view the ``fixed 2 views``
  row takes) on the standardized state, fit on train; episodes ranked by its prediction; for
  each share continued, the gain over the whole split, per view taken, and net of the GRPO cost
  ``--lam`` per view, beside the same share picked by the ground truth.  A cost-aware policy can
  only win what this ranking can find.
- **which**: a per-(initial view, candidate) table of the mean train gain (all a policy can learn
  from its history alone), its pick against the fixed order's, a uniformly random candidate and
  the best candidate (the oracle).

Last line: the best net gain at ``--lam`` that the state's ranking reaches, and at what share.
"""

from __future__ import annotations

import numpy as np
import torch
from bench_localizer import add_prior_flags, episode_probe_parser
from view_sensitivity import LookaheadRecorder

from activegeo.data.dataset import GeoDataset
from activegeo.eval.run import evaluate
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.rollout.policies import FixedKPolicy
from activegeo.train.oracle import select_episodes

SHARES = (0.1, 0.2, 0.3, 0.5, 1.0)


def probe_split(loc, tok, ds: GeoDataset, args, episodes=None, max_episodes: int | None = None) -> dict[str, np.ndarray]:
    """Step-1 states (E, D), every candidate's gain (E, M) (NaN where not a candidate), the
    fixed order's first view's gain (E,) and the initial view ids (E,) of ``episodes`` (or of
    the evaluation's seeded subset of ``max_episodes``)."""
    recorder = LookaheadRecorder()
    evaluate(loc, tok, ds, recorder, args.prompt, episodes=episodes, max_episodes=max_episodes,
             precision=args.precision, pose_prior=args.pose_prior, epipolar=args.epipolar,
             view_tracks=args.view_tracks)
    gain = np.concatenate(recorder.candidates) - np.concatenate(recorder.first)[:, None]
    fixed = FixedKPolicy(2)
    first = [fixed.view_order(e, a)[0] for e, a in
             zip(recorder.episodes, np.concatenate(recorder.available), strict=True)]
    return {"state": np.concatenate(recorder.states), "gain": gain,
            "fixed": gain[np.arange(len(gain)), np.asarray(first) - 1],
            "initial": np.array([e.initial_view for e in recorder.episodes])}


def ridge_predict(x_fit: np.ndarray, y_fit: np.ndarray, x: np.ndarray, lam: float = 10.0) -> np.ndarray:
    """Ridge regression on standardized features (an intercept unpenalized in effect: its
    column is constant) fit on (x_fit (N, D), y_fit (N,)); predictions for x (E, D)."""
    mu, sd = x_fit.mean(0), x_fit.std(0) + 1e-6
    a = np.c_[(x_fit - mu) / sd, np.ones(len(x_fit))]
    b = np.c_[(x - mu) / sd, np.ones(len(x))]
    return b @ np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ y_fit)


def continue_by_rank(gain: np.ndarray, score: np.ndarray, share: float, lam: float) -> tuple[float, float, float]:
    """Continue (take one more view) in the top ``share`` of episodes by ``score`` ->
    (mean gain over all episodes, gain per view taken, net of ``lam`` per view)."""
    k = int(round(share * len(gain)))
    picked = gain[np.argsort(-score, kind="stable")[:k]]
    total = float(picked.sum() / len(gain))
    return total, float(picked.mean()) if k else 0.0, total - lam * k / len(gain)


def pair_table(initial: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """(M + 1, M) mean gain of each candidate given the initial view id (row 0 unused)."""
    m = gain.shape[1]
    total, count = np.zeros((m + 1, m)), np.zeros((m + 1, m))
    ok = ~np.isnan(gain)
    np.add.at(total, initial, np.where(ok, gain, 0.0))
    np.add.at(count, initial, ok)
    return total / np.maximum(count, 1)


def main() -> None:
    ap = episode_probe_parser(__doc__.splitlines()[0], episodes=2000)
    ap.set_defaults(split="val")
    ap.add_argument("--fit-episodes", type=int, default=3000, help="train episodes the two fits learn from")
    ap.add_argument("--lam", type=float, default=0.01, help="cost per view for the net column (GRPO's λ)")
    add_prior_flags(ap)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    loc, tok, _ = load_trained_localizer(args.localizer)
    train = GeoDataset(args.data, "train")
    fit = probe_split(loc, tok, train, args, episodes=select_episodes(train, args.fit_episodes, 0))
    # the evaluation's subset: on test, the table's episodes
    test = probe_split(loc, tok, GeoDataset(args.data, args.split), args, max_episodes=args.episodes)
    predicted = ridge_predict(fit["state"], fit["fixed"], test["state"])
    print(f"{args.localizer}: fit on {len(fit['fixed'])} train episodes, tested on {len(test['fixed'])} "
          f"{args.split} episodes (prompt {args.prompt}); the fixed order's second view gains "
          f"{fit['fixed'].mean():+.4f} on train, {test['fixed'].mean():+.4f} on {args.split}")
    print(f"when: correlation of the state's prediction with the gain {np.corrcoef(predicted, test['fixed'])[0, 1]:+.3f}")
    print(f"  {'continued':>9}  {'views':>5}  {'state: gain':>11}  {'per view':>8}  {f'net λ={args.lam:g}':>10}  "
          f"{'GT: gain':>8}  {'per view':>8}")
    best = (0.0, 0.0)
    for share in SHARES:
        got, per_view, net = continue_by_rank(test["fixed"], predicted, share, args.lam)
        ideal, ideal_per_view, _ = continue_by_rank(test["fixed"], test["fixed"], share, args.lam)
        best = max(best, (net, share))
        print(f"  {share:>9.0%}  {1 + share:>5.2f}  {got:>+11.4f}  {per_view:>+8.4f}  {net:>+10.4f}  "
              f"{ideal:>+8.4f}  {ideal_per_view:>+8.4f}")
    table = pair_table(fit["initial"], fit["gain"])
    scores = np.where(np.isnan(test["gain"]), -np.inf, table[test["initial"]])
    picked = test["gain"][np.arange(len(scores)), scores.argmax(1)]
    print(f"which (one more view everywhere): learned (initial, candidate) table {picked.mean():+.4f}, "
          f"fixed order {test['fixed'].mean():+.4f}, a random candidate {np.nanmean(test['gain']):+.4f}, "
          f"the best candidate (oracle) {np.nanmax(test['gain'], axis=1).mean():+.4f}")
    print(f"best net gain at λ={args.lam:g} from the state's ranking: {best[0]:+.4f}, continuing in {best[1]:.0%}")


if __name__ == "__main__":
    main()

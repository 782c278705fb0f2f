"""What a stop rule on a trained policy's own beliefs can trade: views against mIoU.

    python benchmarks/stop_frontier.py --data D --localizer runs/demo/runs/track-head \
        --policy runs/demo/runs/sft [--compare runs/demo/runs/grpo-lam0.01 ...] [--episodes 2000] \
        [--costs 0.015,0.02,0.025,0.03,0.04,0.05,0.07] [--plot frontier.png] \
        --pose-prior --epipolar --view-tracks 0.25

The policy's greedy view choice is kept and its stop head replaced by "stop iff the view head's
expected gain of its best unseen view, view_tau x max logit, is at most c" (the rule the demo's
``--stop-target gain`` teaches at c = the oracle's min gain), for each c.  Every row is on the
same episodes as the policy itself: mIoU, avg views, the paired difference to the policy's own
stop (95% interval clustered by scene) and the cost-aware return mIoU - lam (views - 1).  Two
references say what the rule's ranking is worth, both cutting the policy's own later views in
a share of the episodes that fly them: at random, and where their realized gain is lowest (uses
the ground truth: what a perfect stop could keep).  ``--compare`` adds other policy runs (GRPO)
as single points.  Needs a policy trained with ``--view-target gain`` (its view logits are
gains / view_tau).
"""

from __future__ import annotations

import os
import sys

import numpy as np
import torch
from bench_localizer import add_prior_flags, episode_probe_parser, open_episode_probe

from activegeo.eval.metrics import paired_difference
from activegeo.eval.run import evaluate
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.policy.policy import expected_gain_stop
from activegeo.rollout.engine import STOP, Decision, StepContext
from activegeo.rollout.policies import LearnedPolicy, initial_views


class ExpectedGainStop:
    """The greedy view head of ``policy``; Stop by :func:`~activegeo.policy.policy.expected_gain_stop`."""

    def __init__(self, policy, view_tau: float, cost: float):
        self.policy, self.view_tau, self.cost = policy, view_tau, cost

    def decide(self, ctx: StepContext) -> Decision:
        out = self.policy.evaluate(ctx.state, ctx.observed, ctx.available, initial_views(ctx), greedy=True)
        stop = expected_gain_stop(out.view_logits, self.view_tau, self.cost)
        return Decision(torch.where(stop, torch.full_like(stop, STOP, dtype=torch.long), out.view_logits.argmax(-1) + 1))


def finals(records) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(final IoU, first IoU, views) (N,) each and the scene of every record."""
    return (np.array([r.ious[-1] for r in records]), np.array([r.ious[0] for r in records]),
            np.array([len(r.ious) for r in records]), [r.scene for r in records])


def cut_references(final, first, views, shares):
    """For each share s: (avg views, mIoU cutting at random, mIoU cutting the lowest realized gains)
    when the policy's later views are dropped in a share s of the episodes that fly them."""
    flying = np.flatnonzero(views > 1)
    gain = (final - first)[flying]
    rows = []
    for s in shares:
        k = int(round(s * len(flying)))
        avg_views = (views.sum() - (views[flying] - 1).mean() * k) / len(final)
        rows.append((avg_views, final.mean() - gain.mean() * k / len(final),
                     final.mean() - np.sort(gain)[:k].sum() / len(final)))
    return rows


def main() -> None:
    ap = episode_probe_parser(__doc__.splitlines()[0], episodes=2000)
    add_prior_flags(ap)
    ap.add_argument("--policy", required=True, help="an SFT (or GRPO) run trained with --view-target gain")
    ap.add_argument("--compare", nargs="*", default=[], help="other policy runs, evaluated as they are")
    ap.add_argument("--costs", default="0.015,0.02,0.025,0.03,0.04,0.05,0.07")
    ap.add_argument("--lam", type=float, default=0.01, help="the price of a view in the printed return")
    ap.add_argument("--plot", help="write the frontier as a PNG here")
    args = ap.parse_args()
    probe = open_episode_probe(args)
    policy, config = load_trained_policy(args.policy)
    if config.get("view_target") != "gain":
        print(f"{args.policy}: trained with --view-target {config.get('view_target', 'oracle')}; "
              "its view logits are not expected gains", file=sys.stderr)
        raise SystemExit(2)
    view_tau = float(config.get("view_tau", 0.01))
    kw = dict(episodes=probe.episodes, pose_prior=args.pose_prior, epipolar=args.epipolar,
              view_tracks=args.view_tracks, cache=probe.cache, precision=probe.precision)

    def run(p):
        m, records = evaluate(probe.loc, probe.tok, probe.ds, p, args.prompt, **kw)
        return m, finals(records)

    def line(name, m, final, ref, scenes):
        d = paired_difference(final, ref, scenes)
        ret = m["miou"] - args.lam * (m["avg_views"] - 1)
        print(f"{name:<34} mIoU {m['miou']:.4f}  views {m['avg_views']:.2f}  vs its stop head "
              f"{d['diff']:+.4f} [{d['lo']:+.4f}, {d['hi']:+.4f}]  return {ret:.4f}", flush=True)

    own, (final, first, views, scenes) = run(LearnedPolicy(policy))
    print(f"{len(final)} episodes of {args.split} ({args.prompt}), view_tau {view_tau}, return at lam {args.lam}")
    line("its own stop head", own, final, final, scenes)
    frontier = []
    for c in (float(x) for x in args.costs.split(",")):
        m, (f, *_rest) = run(ExpectedGainStop(policy, view_tau, c))
        line(f"stop iff expected gain <= {c:g}", m, f, final, scenes)
        frontier.append((m["avg_views"], m["miou"], c))
    compared = []
    for other in args.compare:
        m, (f, *_rest) = run(LearnedPolicy(load_trained_policy(other)[0]))
        line(other, m, f, final, scenes)
        compared.append((m["avg_views"], m["miou"], other))
    refs = cut_references(final, first, views, (0.2, 0.4, 0.6, 0.8, 1.0))
    for (v, rnd, best), s in zip(refs, (0.2, 0.4, 0.6, 0.8, 1.0), strict=True):
        print(f"cut {s:.0%} of its later views: views {v:.2f}  at random {rnd:.4f}  "
              f"lowest realized gain first (uses GT) {best:.4f}")
    if args.plot:
        plot(args.plot, own, frontier, compared, refs)


def plot(path, own, frontier, compared, refs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([v for v, *_ in frontier], [m for _, m, _ in frontier], "o-", label="stop iff expected gain <= c")
    for v, m, c in frontier:
        ax.annotate(f"{c:g}", (v, m), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.plot([own["avg_views"]] + [v for v, *_ in refs], [own["miou"]] + [r for _, r, _ in refs], "--",
            color="grey", label="its views cut at random")
    ax.plot([own["avg_views"]] + [v for v, *_ in refs], [own["miou"]] + [b for *_, b in refs], ":",
            color="green", label="lowest realized gain cut first (uses GT)")
    ax.plot(own["avg_views"], own["miou"], "k*", markersize=10, label="its own stop head")
    for v, m, name in compared:
        ax.plot(v, m, "s", label=name.rstrip("/").split("/")[-1])
    ax.set_xlabel("avg views")
    ax.set_ylabel("mIoU")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    tmp = f"{path}.tmp.png"
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)


if __name__ == "__main__":
    main()

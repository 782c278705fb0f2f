"""What GRPO's reward says about views an evaluation has already scored (ours).

    python benchmarks/reward_audit.py --eval runs/demo/eval/test-PBL-random [--lam 0.01]

Reads an evaluation folder's ``episodes.jsonl`` (any policy: its per-step IoUs, centre
distances and viewpoints) and groups the episodes by how many times they continued.  Per
group: the episodes, what their views changed in the answer the evaluation scores (final
IoU - first IoU), and the return of the first decision under both rewards of
:mod:`activegeo.rollout.rewards`: SPEC §9's gains over the best IoU so far (``best``) and
ours over the current answer (``last``, which telescopes to final - first - costs), both at
``--lam`` a view.  Where ``best`` falls below ``last`` for long trajectories, the policy
gradient is told that views cost more than they do.  Episodes that never continued are left
out (their return is 0 under both).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from activegeo.rollout.rewards import GAIN_OVER, RewardConfig, returns_to_go, step_rewards


def audit(records: list[dict], lam: float) -> list[dict]:
    """Rows per number of Continue decisions (1, 2, ...): ``n``, ``views_gain`` (mean final -
    first IoU) and ``return_best`` / ``return_last`` (mean first-decision return)."""
    by_continues: dict[int, list[tuple[float, ...]]] = {}
    for r in records:
        continues = len(r["views"]) - 1
        if continues == 0:
            continue
        stopped = r["stop_reason"] == "policy"
        returns = [returns_to_go(step_rewards(r["ious"], r["rhos"], r["views"], stopped,
                                              RewardConfig(lam=lam, gain_over=g)))[0] for g in GAIN_OVER]
        by_continues.setdefault(continues, []).append((r["ious"][-1] - r["ious"][0], *returns))
    rows = []
    for k in sorted(by_continues):
        a = np.array(by_continues[k])
        rows.append({"continues": k, "n": len(a), "views_gain": float(a[:, 0].mean()),
                     "return_best": float(a[:, 1].mean()), "return_last": float(a[:, 2].mean())})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--eval", required=True, help="an evaluation folder (holds episodes.jsonl)")
    ap.add_argument("--lam", type=float, default=0.01, help="cost per view in both returns")
    args = ap.parse_args()
    path = Path(args.eval) / "episodes.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()]
    print(f"{path}: {len(records)} episodes; first-decision return at λ = {args.lam} "
          "(best = SPEC §9, last = ours)")
    print(f"{'continues':>9} {'episodes':>8} {'final-first IoU':>15} {'return best':>11} {'return last':>11}")
    for row in audit(records, args.lam):
        print(f"{row['continues']:>9} {row['n']:>8} {row['views_gain']:>+15.4f} {row['return_best']:>+11.4f}"
              f" {row['return_last']:>+11.4f}")


if __name__ == "__main__":
    main()

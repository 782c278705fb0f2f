"""The answer after k views as the mean of the steps' boxes on the same object (ours; a lead).

    python benchmarks/box_mean.py --runs runs/demo/eval/test-PBL-fixed2 runs/demo/eval/test-PBL-sft \
        [--overlap 0.3 0.5 0.7]

Reads evaluation folders' ``episodes.jsonl`` (any policy: the box after every observation,
xyxy satellite pixels, and the ground-truth box).  The engine answers with its last box; here
the answer is the mean of every step's box that overlaps the last one by IoU >= ``--overlap``
(the last box always does), so decodes of the same object from several views average out
their noise while a step on a look-alike is left out.  No ground truth enters the answer.
Per run and threshold: mIoU, and the paired difference against the last box with its 95%
interval clustered by scene.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from activegeo.eval.metrics import paired_difference
from activegeo.geometry.boxes import iou


def same_object_mean(boxes: list[list[float]], overlap: float) -> np.ndarray:
    """(4,) xyxy: the mean of the boxes (T, 4) whose IoU with the last one is >= ``overlap``."""
    b = np.asarray(boxes, dtype=np.float64)
    return b[iou(b, b[-1:]) >= overlap].mean(axis=0)


def score(records: list[dict], overlap: float) -> np.ndarray:
    """(N,) IoU against the ground truth of each episode's same-object mean box."""
    answers = np.stack([same_object_mean(r["boxes"], overlap) for r in records])
    return iou(answers, np.asarray([r["gt_box"] for r in records], dtype=np.float64))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, help="evaluation folders (each holds episodes.jsonl)")
    ap.add_argument("--overlap", nargs="+", type=float, default=[0.3, 0.5, 0.7],
                    help="IoU with the last box from which a step's box joins the mean")
    args = ap.parse_args()
    print(f"{'run':<34} {'views':>5} {'last box':>8} " + " ".join(f"{'mean, IoU >= ' + str(t):>33}" for t in args.overlap))
    for run in args.runs:
        records = [json.loads(line) for line in (Path(run) / "episodes.jsonl").read_text().splitlines()]
        last = np.asarray([r["ious"][-1] for r in records])
        scenes = [r["scene"] for r in records]
        cells = []
        for t in args.overlap:
            mean = score(records, t)
            d = paired_difference(mean, last, scenes)
            cells.append(f"{mean.mean():.4f} {d['diff']:+.4f} [{d['lo']:+.4f}, {d['hi']:+.4f}]")
        views = np.mean([len(r["views"]) for r in records])
        print(f"{Path(run).name:<34} {views:>5.2f} {last.mean():>8.4f} " + " ".join(f"{c:>33}" for c in cells))


if __name__ == "__main__":
    main()

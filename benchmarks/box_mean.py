"""The answer after k views as the mean of the steps' decodes on the same object, against the latest decode.

    python benchmarks/box_mean.py --runs runs/demo/eval/test-PBL-fixed2 runs/demo/eval/test-PBL-sft \
        [--overlap 0.3 0.5 0.7] [--truth-anchor]

Reads evaluation folders' ``episodes.jsonl`` (any policy): the localizer's own decode after
every observation (``decodes``, kept when the localizer answers with the same-object mean,
``Localizer.set_answer_overlap``; otherwise ``boxes``, which then are the decodes), xyxy
satellite pixels, and the ground-truth box.  Per run and threshold: the mIoU of the mean of
every step's decode that overlaps the latest one by IoU >= ``--overlap`` (the latest always
does; no ground truth enters it), and its paired difference against the latest decode alone,
with the 95% interval clustered by scene.  On an evaluation of a localizer with the rule, the
policy's flights were chosen with it; the pairing holds for fixed-k's views.

``--truth-anchor`` adds a row per run with the mean anchored at the step whose own decode
overlaps the ground truth most instead of the latest: a ceiling on any rule that picks which
step's box the answer gathers around (the ground truth enters it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from activegeo.eval.metrics import paired_difference
from activegeo.geometry.boxes import iou, same_object_mean


def own_decodes(record: dict) -> np.ndarray:
    """(T, 4) xyxy: the localizer's decode after every observation of one episode row."""
    return np.asarray(record.get("decodes") or record["boxes"], dtype=np.float64)


def score(records: list[dict], overlap: float, truth_anchor: bool = False) -> np.ndarray:
    """(N,) IoU against the ground truth of each episode's same-object mean of its decodes,
    anchored at the latest decode or, with ``truth_anchor``, at the decode nearest the truth."""
    gt = np.asarray([r["gt_box"] for r in records], dtype=np.float64)
    answers = []
    for boxes, truth in zip(map(own_decodes, records), gt, strict=True):
        anchor = int(np.argmax(iou(boxes, truth))) if truth_anchor else len(boxes) - 1
        answers.append(same_object_mean(np.delete(boxes, anchor, 0), boxes[anchor], overlap))
    return iou(np.stack(answers), gt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, help="evaluation folders (each holds episodes.jsonl)")
    ap.add_argument("--overlap", nargs="+", type=float, default=[0.3, 0.5, 0.7],
                    help="IoU with the latest decode from which a step's decode joins the mean")
    ap.add_argument("--truth-anchor", action="store_true",
                    help="also anchor each mean at the decode nearest the ground truth (a ceiling)")
    args = ap.parse_args()
    print(f"{'run':<34} {'views':>5} {'latest':>8} " + " ".join(f"{'mean, IoU >= ' + str(t):>33}" for t in args.overlap))
    for run in args.runs:
        records = [json.loads(line) for line in (Path(run) / "episodes.jsonl").read_text().splitlines()]
        last = iou(np.stack([own_decodes(r)[-1] for r in records]),
                   np.asarray([r["gt_box"] for r in records], dtype=np.float64))
        scenes = [r["scene"] for r in records]
        views = np.mean([len(r["views"]) for r in records])
        rows = [(Path(run).name, False)] + ([(Path(run).name + ":gt-anchor", True)] if args.truth_anchor else [])
        for name, truth_anchor in rows:
            cells = []
            for t in args.overlap:
                mean = score(records, t, truth_anchor)
                d = paired_difference(mean, last, scenes)
                cells.append(f"{mean.mean():.4f} {d['diff']:+.4f} [{d['lo']:+.4f}, {d['hi']:+.4f}]")
            print(f"{name:<34} {views:>5.2f} {last.mean():>8.4f} " + " ".join(f"{c:>33}" for c in cells))


if __name__ == "__main__":
    main()

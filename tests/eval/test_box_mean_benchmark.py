"""``benchmarks/box_mean.py``: the same-object mean of the decodes by hand, and the script on a written folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmark_runner import imported_benchmark, run_benchmark

RECORDS = [
    # two decodes of the target, 2 px apart: their mean is the ground truth; the last box alone has IoU 90 / 110
    {"scene": "a", "views": [1, 2], "boxes": [[0, 0, 10, 10], [2, 0, 12, 10]], "gt_box": [1, 0, 11, 10],
     "ious": [90 / 110, 90 / 110]},
    # the first decode on a look-alike, the second on the target: the look-alike stays out of the mean
    {"scene": "b", "views": [3, 4], "boxes": [[50, 50, 60, 60], [0, 0, 10, 10]], "gt_box": [0, 0, 10, 10],
     "ious": [0.0, 1.0]},
]


@pytest.fixture(scope="module")
def box_mean():
    with imported_benchmark("box_mean") as module:
        yield module


def test_the_same_object_mean_by_hand(box_mean):
    np.testing.assert_allclose(box_mean.score(RECORDS, 0.3), [1.0, 1.0])
    np.testing.assert_allclose(box_mean.score(RECORDS, 0.7), [90 / 110, 1.0])  # IoU 80/120: "a" answers alone
    # a localizer with the rule keeps its own decodes beside its answers: those are what is averaged
    answered = {**RECORDS[0], "boxes": [[0, 0, 10, 10], [1, 0, 11, 10]], "decodes": RECORDS[0]["boxes"]}
    np.testing.assert_allclose(box_mean.own_decodes(answered), RECORDS[0]["boxes"])
    np.testing.assert_allclose(box_mean.score([answered], 0.7), [90 / 110])


def test_the_script_prints_each_threshold_against_the_last_box(tmp_path):
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in RECORDS))
    out = run_benchmark("box_mean.py", "--runs", tmp_path, "--overlap", "0.3", "0.7").stdout.splitlines()
    row = out[1].split()
    assert row[:3] == [tmp_path.name, "2.00", f"{(90 / 110 + 1) / 2:.4f}"]
    assert row[3:5] == ["1.0000", f"{1 - (90 / 110 + 1) / 2:+.4f}"]  # both episodes exact with the mean
    assert row[7] == f"{(90 / 110 + 1) / 2:.4f}" and float(row[8]) == 0  # at 0.7 the first box of "a" stays out


LOOK_ALIKE_LAST = {"scene": "c", "views": [1, 2], "boxes": [[0, 0, 10, 10], [50, 50, 60, 60]],
                   "gt_box": [0, 0, 10, 10], "ious": [1.0, 0.0]}


def test_the_truth_anchor_gathers_around_the_decode_nearest_the_ground_truth(box_mean):
    # the latest decode is on a look-alike: anchored there the answer misses; the ground truth's pick is the first
    np.testing.assert_allclose(box_mean.score([LOOK_ALIKE_LAST], 0.3), [0.0])
    np.testing.assert_allclose(box_mean.score([LOOK_ALIKE_LAST], 0.3, truth_anchor=True), [1.0])
    # where the latest is already the nearest, the two anchors give the same mean
    np.testing.assert_allclose(box_mean.score(RECORDS, 0.3, truth_anchor=True), box_mean.score(RECORDS, 0.3))


def test_the_script_adds_a_truth_anchor_row_per_run(tmp_path):
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [*RECORDS, LOOK_ALIKE_LAST]))
    out = run_benchmark("box_mean.py", "--runs", tmp_path, "--overlap", "0.3", "--truth-anchor").stdout.splitlines()
    latest, anchored = out[1].split(), out[2].split()
    assert latest[0] == tmp_path.name and anchored[0] == tmp_path.name + ":gt-anchor"
    assert latest[3] == f"{2 / 3:.4f}" and anchored[3] == "1.0000"  # "c" answers the look-alike unless anchored
    assert latest[2] == anchored[2] == f"{(90 / 110 + 1 + 0) / 3:.4f}"  # the latest decode alone, both rows
    assert anchored[4] == f"{1 - (90 / 110 + 1 + 0) / 3:+.4f}"  # paired against it

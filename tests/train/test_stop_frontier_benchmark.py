"""``benchmarks/stop_frontier.py``: its cut references by hand, and the script on tiny data."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from benchmark_runner import imported_benchmark, run_benchmark


def test_cut_references_drop_later_views_at_random_and_by_realized_gain():
    with imported_benchmark("stop_frontier") as frontier:
        final = np.array([0.5, 0.6, 0.4, 0.7])
        first = np.array([0.5, 0.3, 0.4, 0.6])
        views = np.array([1, 2, 3, 2])  # episodes 1-3 fly later views, gaining 0.3, 0.0, 0.1
        (v3, rnd3, low3), (v1, rnd1, low1) = frontier.cut_references(final, first, views, (1 / 3, 1.0))
    # one of three cut: 8 - 4/3 views over 4 episodes; at random the mean gain 0.4/3 goes, else the 0.0
    assert v3 == pytest.approx((8 - 4 / 3) / 4)
    assert rnd3 == pytest.approx(0.55 - 0.4 / 3 / 4)
    assert low3 == pytest.approx(0.55)
    assert (v1, rnd1, low1) == pytest.approx((1.0, 0.45, 0.45))  # all cut: the first view's IoU


def _row(lines, start):
    return next(line for line in lines if line.startswith(start)).split()


def test_the_stop_frontier_benchmark_runs_on_tiny(tiny_dataset, tiny_localizer, sft_run, tmp_path):
    png = tmp_path / "frontier.png"
    lines = run_benchmark("stop_frontier.py", "--data", tiny_dataset, "--localizer", tiny_localizer, "--policy",
                          sft_run, "--compare", sft_run, "--split", "val", "--episodes", 12, "--threads", 1,
                          "--costs=-1e9,1e9", "--plot", png).stdout.splitlines()
    assert lines[0].startswith("12 episodes of val (P+B+L)")
    never = _row(lines, "stop iff expected gain <= 1e+09")
    assert never[never.index("views") + 1] == "1.00"
    # stopping at once scores what the policy's episodes scored at their first view
    assert never[never.index("mIoU") + 1] == _row(lines, "cut 100%")[-1]
    always = _row(lines, "stop iff expected gain <= -1e+09")
    assert float(always[always.index("views") + 1]) > 1
    same = _row(lines, str(sft_run))
    own = _row(lines, "its own stop head")
    assert same[same.index("mIoU") + 1] == own[own.index("mIoU") + 1]
    assert same[same.index("head") + 1] == "+0.0000"
    assert png.stat().st_size > 0 and not list(tmp_path.glob("*.tmp.png"))


def test_a_policy_without_gain_logits_is_refused(tiny_dataset, tiny_localizer, sft_run, tmp_path):
    other = tmp_path / "sft-oracle-target"
    shutil.copytree(sft_run, other)
    config = json.loads((other / "train_config.json").read_text())
    (other / "train_config.json").write_text(json.dumps({**config, "view_target": "oracle"}))
    proc = run_benchmark("stop_frontier.py", "--data", tiny_dataset, "--localizer", tiny_localizer, "--policy",
                         other, "--split", "val", "--episodes", 4, "--threads", 1, check=False)
    assert proc.returncode == 2 and "not expected gains" in proc.stderr

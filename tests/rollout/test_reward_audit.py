"""``benchmarks/reward_audit.py``: both returns by hand, and the script on a written folder."""

from __future__ import annotations

import json

import pytest

from benchmark_runner import imported_benchmark, run_benchmark


def _record(views, ious, stop="policy"):
    return {"views": views, "ious": ious, "rhos": [0.1] * len(views), "stop_reason": stop}


RECORDS = [
    _record([1, 2], [0.5, 0.6]),             # 1 Continue: +0.1 either way
    _record([1, 2, 3], [0.6, 0.3, 0.5]),     # 2: best (0.3-0.6) + (0.5-0.6) = -0.4; last 0.5-0.6 = -0.1
    _record([1, 2, 3], [0.2, 0.4, 0.3]),     # 2: best 0.2 + (0.3-0.4) = +0.1; last +0.1
    _record([4], [0.7]),                     # stopped at once: no Continue, left out
]


@pytest.fixture(scope="module")
def reward_audit():
    with imported_benchmark("reward_audit") as module:
        yield module


def test_both_returns_by_hand(reward_audit):
    one, two = reward_audit.audit(RECORDS, lam=0.01)
    assert (one["continues"], one["n"]) == (1, 1)
    assert one["views_gain"] == pytest.approx(0.1) and one["return_best"] == one["return_last"] == pytest.approx(0.09)
    assert (two["continues"], two["n"]) == (2, 2)
    assert two["views_gain"] == pytest.approx(0.0)
    assert two["return_best"] == pytest.approx((-0.42 + 0.08) / 2)
    assert two["return_last"] == pytest.approx((-0.12 + 0.08) / 2)


def test_the_script_prints_a_row_per_number_of_continues(tmp_path):
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in RECORDS))
    out = run_benchmark("reward_audit.py", "--eval", tmp_path, "--lam", "0").stdout.splitlines()
    assert out[0].endswith("first-decision return at λ = 0.0 (best = SPEC §9, last = ours)")
    assert out[2].split() == ["1", "1", "+0.1000", "+0.1000", "+0.1000"]
    assert out[3].split() == ["2", "2", "+0.0000", "-0.1500", "+0.0000"]

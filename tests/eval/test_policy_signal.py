"""``benchmarks/policy_signal.py``: its ranking arithmetic by hand, and the script on tiny data."""

from __future__ import annotations

import numpy as np
import pytest

from benchmark_runner import imported_benchmark, run_benchmark
from models.helpers import DUAL_REID, untrained_run


@pytest.fixture(scope="module")
def signal():
    with imported_benchmark("policy_signal") as module:
        yield module


def test_continuing_the_top_share_by_score_counts_gain_views_and_cost(signal):
    gain = np.array([0.1, -0.05, 0.0, 0.2])
    score = np.array([1.0, 4.0, 0.0, 3.0])
    # top half by score: episodes 1 (-0.05) and 3 (+0.2): +0.15 over 4 episodes, 2 views taken
    total, per_view, net = signal.continue_by_rank(gain, score, 0.5, lam=0.01)
    assert total == pytest.approx(0.0375)
    assert per_view == pytest.approx(0.075)
    assert net == pytest.approx(0.0375 - 0.01 * 0.5)
    assert signal.continue_by_rank(gain, score, 0.0, lam=0.01) == (0.0, 0.0, 0.0)


def test_the_pair_table_is_the_mean_gain_per_initial_view_and_candidate(signal):
    nan = float("nan")
    gain = np.array([[nan, 0.2, 0.0], [nan, 0.4, nan], [0.1, nan, nan]])
    table = signal.pair_table(np.array([1, 1, 2]), gain)
    assert table.shape == (4, 3)
    np.testing.assert_allclose(table[1], [0.0, 0.3, 0.0])
    np.testing.assert_allclose(table[2], [0.1, 0.0, 0.0])


def test_ridge_recovers_a_linear_gain(signal):
    x = np.random.default_rng(0).normal(size=(200, 2))
    y = 2 * x[:, 0] - x[:, 1] + 0.5
    pred = signal.ridge_predict(x, y, x[:5], lam=1e-6)
    np.testing.assert_allclose(pred, y[:5], atol=1e-4)


def test_the_policy_signal_benchmark_runs_on_tiny(tiny_dataset, tmp_path):
    run = untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID)
    lines = run_benchmark("policy_signal.py", "--data", tiny_dataset, "--localizer", run, "--split", "val",
                          "--episodes", 20, "--fit-episodes", 30, "--threads", 1, "--pose-prior", "--epipolar",
                          "--view-tracks", 0.25).stdout.splitlines()
    assert "fit on 30 train episodes, tested on 20 val episodes" in lines[0]
    table = [line.split() for line in lines if line.split() and line.split()[0].endswith("%")]
    assert [row[0] for row in table] == ["10%", "20%", "30%", "50%", "100%"]
    full = table[-1]  # everyone continues: the state's ranking and the ground truth take the same views
    assert full[2] == full[5]
    assert lines[-1].startswith("best net gain at λ=0.01 from the state's ranking:")

"""Re-identification probe pairs and scores."""

from __future__ import annotations

import numpy as np

from activegeo.data.dataset import GeoDataset
from activegeo.eval.reid import chance_near, near, on_box, probe_pairs, score
from activegeo.models.reid import point_cell
from benchmark_runner import run_benchmark
from models.helpers import DUAL_REID, untrained_run


def test_near_and_chance_hand_worked():
    # 3x3 grid: cell 4 is the centre, every cell is within one of it; cell 0 and 8 are not near
    assert near(np.array([0, 8, 2]), np.array([4, 0, 1]), 3).tolist() == [True, False, True]
    # 3x3: rows have 2, 3, 2 cells within one -> (7/3)^2 / 9
    assert abs(chance_near(3) - (7 / 3) ** 2 / 9) < 1e-12
    s = score(np.array([1, 2]), np.array([1, 3]), 4)
    assert s["top1"] == 0.5 and s["within1"] == 1.0 and s["chance_top1"] == 1 / 16


def test_on_box_hand_worked():
    # 4x4 cells of 8 px over a 32-px image: cell 5 (row 1, col 1) has its centre at (12, 12)
    box = [[14.0, 14.0, 20.0, 20.0]] * 3  # grown by half a cell (4 px): 10..24
    assert on_box(np.array([5, 10, 0]), np.array(box), 32, 4).tolist() == [True, True, False]
    # cell 10 centre (20, 20); cell 0 centre (4, 4) lies outside; no margin: cell 5 is off the box
    assert on_box(np.array([5]), np.array(box[:1]), 32, 4, margin_cells=0.0).tolist() == [False]


def test_probe_pairs_answer_with_the_targets_cells(tiny_dataset):
    ds = GeoDataset(tiny_dataset, "test")
    pairs = probe_pairs(ds, 20, seed=3)
    assert len(pairs) == 20
    assert pairs == probe_pairs(ds, 20, seed=3)  # seeded
    px = ds.load_view(pairs[0].scene, pairs[0].view_a).shape[1]
    side = -(-px // 8)
    for p in pairs:
        t = ds.target(p.scene, p.target)
        assert p.view_a != p.view_b
        assert t.visibility[p.view_a - 1] >= 0.5 and t.visibility[p.view_b - 1] >= 0.5
        assert p.cell_b == point_cell(t.points[p.view_b - 1], px, (side, side))
        assert 0 <= p.azimuth_gap_deg <= 180


def test_the_reid_benchmark_on_tiny_scores_the_localizer_with_and_without_the_band(tiny_dataset, tmp_path):
    run = untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID)
    out = run_benchmark("reid.py", "--data", tiny_dataset, "--localizer", run, "--split", "train", "--pairs", 40,
                        "--pose-prior", "--threads", 1).stdout
    rows = {line[:28].strip(): line[28:].split() for line in out.splitlines() if line[:28].strip()}
    for name in ("localizer Attn_mv (d->d)", "localizer Attn_mv + band", "epipolar band alone"):
        top1, within1, on_target = float(rows[name][0]), float(rows[name][1]), float(rows[name][-1])
        assert 0.0 <= top1 <= within1 <= 1.0 and top1 <= on_target <= 1.0  # the point lies on its box
    last = out.strip().splitlines()[-1]
    assert last.startswith("localizer re-identification top-1 (drone -> drone) with the epipolar band: ")
    assert float(last.split(": ")[1]) == float(rows["localizer Attn_mv + band"][0])

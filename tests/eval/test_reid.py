"""Re-identification probe pairs and scores."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.eval.reid import chance_near, near, probe_pairs, score
from activegeo.models.checkpoint import checkpoint_dir, save_localizer
from activegeo.models.localizer import build_localizer
from activegeo.models.reid import point_cell
from activegeo.models.tokenizer import WordTokenizer
from activegeo.train.common import publish_checkpoint


def test_near_and_chance_hand_worked():
    # 3x3 grid: cell 4 is the centre, every cell is within one of it; cell 0 and 8 are not near
    assert near(np.array([0, 8, 2]), np.array([4, 0, 1]), 3).tolist() == [True, False, True]
    # 3x3: rows have 2, 3, 2 cells within one -> (7/3)^2 / 9
    assert abs(chance_near(3) - (7 / 3) ** 2 / 9) < 1e-12
    s = score(np.array([1, 2]), np.array([1, 3]), 4)
    assert s["top1"] == 0.5 and s["within1"] == 1.0 and s["chance_top1"] == 1 / 16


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
    train = GeoDataset(tiny_dataset, "train")
    tok = WordTokenizer.build(t.text for t in train.targets if t.text)
    torch.manual_seed(0)
    loc = build_localizer(d=16, heads=2, ffn=32, num_queries=4, decoder_layers=1, cnn_widths=[8, 8, 16],
                          cnn_extra_blocks=0, image_backbone="dual", reid_dim=8, reid_widths=[8, 8, 8],
                          reid_extra_blocks=0, vocab_size=tok.vocab_size,
                          uav_px=train.load_view(train.scenes[0], 1).shape[1],
                          sat_px=train.load_satellite(train.scenes[0]).shape[1])
    run = tmp_path / "loc"
    save_localizer(checkpoint_dir(run, 1), loc, tok)
    publish_checkpoint(run, 1, done=True)
    script = Path(__file__).parents[2] / "benchmarks" / "reid.py"
    out = subprocess.run([sys.executable, str(script), "--data", str(tiny_dataset), "--localizer", str(run),
                          "--split", "train", "--pairs", "40", "--pose-prior", "--threads", "1"],
                         capture_output=True, text=True, check=True).stdout
    rows = {line[:28].strip(): line[28:].split() for line in out.splitlines() if line[:28].strip()}
    for name in ("localizer Attn_mv (d->d)", "localizer Attn_mv + band", "epipolar band alone"):
        top1, within1 = float(rows[name][0]), float(rows[name][1])
        assert 0.0 <= top1 <= within1 <= 1.0
    last = out.strip().splitlines()[-1]
    assert last.startswith("localizer re-identification top-1 (drone -> drone) with the epipolar band: ")
    assert float(last.split(": ")[1]) == float(rows["localizer Attn_mv + band"][0])

"""The track-head probe (benchmarks/track_head.py): its head, its training and its pairs."""

from __future__ import annotations

import pytest
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.geometry.pose_prior import ViewTracks, pose_prior_for
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.reid import point_cell
from benchmark_runner import imported_benchmark, run_benchmark
from models.helpers import DUAL_REID, untrained_run


@pytest.fixture(scope="module")
def th():
    with imported_benchmark("track_head") as m:
        yield m


def test_a_head_without_its_correction_is_the_band_restricted_match(th):
    head = th.TrackHead((2, 2), band_scale=4.0)
    torch.nn.init.zeros_(head.net[-1].weight)
    torch.nn.init.zeros_(head.net[-1].bias)
    logits, band = torch.tensor([[1.0, 2.0, 0.0, -1.0]]), torch.tensor([[0.0, -0.5, 0.0, -1.0]])
    torch.testing.assert_close(head(logits, band), torch.log_softmax(logits + 4.0 * band, -1))
    cells = torch.softmax(torch.randn(1, 4, 3), -1)
    plain = ViewTracks(cells, 0.25, 4.0).log_prior(torch.tensor([1]), logits, band)
    learned = th.HeadTracks(cells, 0.25, 4.0, head).log_prior(torch.tensor([1]), logits, band)
    torch.testing.assert_close(learned, plain)


def test_training_learns_a_shift_the_match_gets_wrong(th):
    # the match peaks one column left of the point's cell in every row: the head must learn the shift
    gen = torch.Generator().manual_seed(0)
    truth = torch.randint(0, 16, (600,), generator=gen).view(-1, 1) * 4 + torch.randint(1, 4, (600, 1), generator=gen)
    logits = torch.randn(600, 64, generator=gen)
    logits.scatter_(1, truth - 1, 8.0)
    rows = {"logits": logits, "band": torch.zeros(600, 64), "cell": truth[:, 0]}
    head = th.TrackHead((8, 8), band_scale=1.0)
    assert th.top1(head, rows)[0] == 0.0
    step, held = th.train_head(head, rows, steps=300, batch=128, seed=0)
    assert step > 0 and held > 0.9 and th.top1(head, rows)[1] > 0.9


def test_later_view_pairs_hold_fixed_k_s_views_and_the_point_s_cell(th, tiny_dataset, tmp_path):
    run = untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID)
    loc, tok, _ = load_trained_localizer(run)
    ds = GeoDataset(tiny_dataset, "train")
    eps = ds.episodes[:5]
    pairs = th.later_view_pairs(loc, tok, ds, FeatureCache(loc, ds, "cpu"), pose_prior_for(ds, loc.sat_grid),
                                eps, "P+B+L", "fp32")
    n = loc.view_grid[0] * loc.view_grid[1]
    assert pairs["logits"].shape == pairs["band"].shape == (5, 3, n) and pairs["cell"].shape == (5, 3)
    px = loc.config["uav_px"]
    for i, e in enumerate(eps):
        t = ds.target(e.scene, e.target)
        order = th.FixedKPolicy(4).view_order(e, ds.available_views(e.scene))
        for s in range(3):
            point = t.points[order[min(s, len(order) - 1)] - 1]
            assert bool(pairs["shown"][i, s]) == (point is not None)
            if point is not None:
                assert pairs["cell"][i, s] == point_cell(point, px, loc.view_grid)


def test_the_track_head_benchmark_on_tiny_compares_the_engine_s_tracks_paired(tiny_dataset, tmp_path):
    run = untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID)
    out = run_benchmark("track_head.py", "--data", tiny_dataset, "--localizer", run, "--split", "test",
                        "--episodes", 20, "--train-scenes", 4, "--train-episodes", 60, "--steps", 100,
                        "--threads", 1).stdout
    lines = out.strip().splitlines()
    assert "top-1 cell, band-restricted match" in lines[1]
    rows = [line for line in lines if line.startswith("  ")]
    assert len(rows) == 7 and rows[0].split()[:4] == ["1", "views,", "match", "tracks"]
    assert "vs 1 view +0.0000" in rows[0]  # the reference against itself
    assert all("vs match tracks" in r for r in rows[4:])

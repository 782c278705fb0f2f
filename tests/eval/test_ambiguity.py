"""The initial view's geometric ambiguity, on a constructed scene and on tiny data."""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from activegeo.cli.main import main as cli_main
from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset
from activegeo.eval.ambiguity import (
    ambiguous_samples,
    episode_ambiguity,
    is_ambiguous,
    keep_where_views_pay,
    track_distances,
)
from activegeo.geometry.pose_prior import PosePrior, pose_prior_for
from activegeo.geometry.viewpoints import SatelliteFrame, ViewpointGrid
from activegeo.train.batches import sample_trajectories
from benchmark_runner import run_benchmark
from models.helpers import DUAL_REID, untrained_run

GRID = ViewpointGrid()
PRIOR = PosePrior(GRID, extent_m=120.0, sat_grid=(16, 16))
FRAME = SatelliteFrame(120.0, 128)
UAV_PX = 64
POINT_XYZ = np.array([[0.0, -2.0, 2.0]])  # the target's visible point: 2 m up on its centre (0, -2)


def box_at(x: float, y: float) -> list[float]:
    """An 8-pixel satellite box (xyxy pixels) centred on world (x, y)."""
    cx, cy = FRAME.world_to_pixel(np.array([x, y]))
    return [cx - 4, cy - 4, cx + 4, cy + 4]


def target_with(lookalikes: list[tuple[float, float]]) -> SimpleNamespace:
    points = []
    for v in range(1, GRID.num_views + 1):
        uv, depth = GRID.pose(v).project(POINT_XYZ, UAV_PX)
        points.append(tuple(uv[0]) if depth[0] > 0 else None)
    return SimpleNamespace(sat_box=np.array(box_at(0.0, -2.0)), points=points,
                           lookalike_sat_boxes=np.array([box_at(*p) for p in lookalikes]).reshape(-1, 4))


def test_a_lookalike_on_the_prompts_track_is_ambiguous_and_a_side_view_resolves_it():
    # view 1 looks south from the north at 45 degrees: the ray through the point is 9 m up 7 m
    # north of it, so a look-alike at (0, 5) lies on the track (distance 0) like the target
    target = target_with([(0.0, 5.0)])
    point = target.points[0]
    d = track_distances(PRIOR, 1, point, UAV_PX, np.array([[0.0, -2.0], [0.0, 5.0], [20.0, 0.0]]))
    np.testing.assert_allclose(d[:2], 0.0, atol=0.2)
    assert abs(d[2] - 20.0) < 0.5
    amb = episode_ambiguity(PRIOR, FRAME, UAV_PX, target, 1, point, np.ones(GRID.num_views, bool))
    assert amb.ambiguous and is_ambiguous(PRIOR, FRAME, UAV_PX, target, 1, point)
    # view 5 (45 degrees, azimuth 80: from the east) tracks along y ~ -2: (0, 5) is ~7 m off it
    assert 5 in amb.resolving_views
    # view 19 is view 1's azimuth one ring lower: its track runs north-south too and keeps (0, 5)
    assert 19 not in amb.resolving_views and 1 not in amb.resolving_views
    # a view that does not show the target, or is unavailable, resolves nothing
    target.points[4] = None
    assert 5 not in episode_ambiguity(PRIOR, FRAME, UAV_PX, target, 1, point, np.ones(GRID.num_views, bool)).resolving_views
    avail = np.ones(GRID.num_views, bool)
    avail[5] = False
    assert 6 not in episode_ambiguity(PRIOR, FRAME, UAV_PX, target, 1, point, avail).resolving_views


def test_a_lookalike_off_the_track_or_none_is_not_ambiguous():
    for lookalikes in ([(20.0, 0.0)], []):
        target = target_with(lookalikes)
        amb = episode_ambiguity(PRIOR, FRAME, UAV_PX, target, 1, target.points[0], np.ones(GRID.num_views, bool))
        assert not amb.ambiguous and not amb.resolving_views
        assert not is_ambiguous(PRIOR, FRAME, UAV_PX, target, 1, target.points[0])


def test_hard_share_draws_initial_samples_from_the_hard_ones(tiny_dataset):
    samples = TargetViewDataset(GeoDataset(tiny_dataset, "train"))
    plain, _ = sample_trajectories(samples, 16, 2, 3, seed=1, step=5)
    again, _ = sample_trajectories(samples, 16, 2, 3, seed=1, step=5, hard=torch.tensor([0, 1]), hard_share=0.0)
    assert [t.views for t in plain] == [t.views for t in again]  # share 0: the uniform stream
    allowed = {samples.samples[i] for i in (3, 7)}
    trajs, _ = sample_trajectories(samples, 16, 2, 3, seed=1, step=5, hard=torch.tensor([3, 7]), hard_share=1.0)
    assert all((t.scene, t.target, t.views[0]) in allowed for t in trajs)


def test_ambiguous_samples_agree_with_is_ambiguous(tiny_dataset):
    ds = GeoDataset(tiny_dataset, "train")
    samples = TargetViewDataset(ds).samples
    prior = pose_prior_for(ds, (6, 6))
    hard = ambiguous_samples(ds, samples, prior)
    frame = SatelliteFrame(prior.extent_m, ds.satellite_size(ds.scenes[0])[0])
    px = ds.uav_size(ds.scenes[0])[0]
    expect = [i for i, (s, t, v) in enumerate(samples)
              if ds.target(s, t).points[v - 1] is not None
              and is_ambiguous(prior, frame, px, ds.target(s, t), v, ds.target(s, t).points[v - 1])]
    assert hard == expect and 0 < len(hard) < len(samples)


def test_views_are_kept_only_in_the_strata_where_they_earn_their_cost():
    strata = np.array(["unambiguous"] * 4 + ["resolvable"] * 2)
    ref_iou, ref_views = np.full(6, 0.5), np.ones(6)
    # unambiguous: +0.01 for 2 more views (0.005 a view); resolvable: +0.10 for 2 more (0.05 a view)
    run_iou = np.array([0.51] * 4 + [0.6] * 2)
    run_views = np.full(6, 3.0)
    paid = keep_where_views_pay(strata, ref_iou, ref_views, run_iou, run_views, lam=0.01)
    assert paid.kept == ("resolvable",)
    assert paid.miou == pytest.approx((4 * 0.5 + 2 * 0.6) / 6) and paid.views == pytest.approx((4 + 2 * 3) / 6)
    free = keep_where_views_pay(strata, ref_iou, ref_views, run_iou, run_views, lam=0.0)
    assert free.kept == ("unambiguous", "resolvable") and free.miou == pytest.approx(run_iou.mean())
    assert keep_where_views_pay(strata, ref_iou, ref_views, run_iou, run_views, lam=0.1).kept == ()


def test_the_ambiguity_benchmark_splits_two_evaluations_into_strata(tiny_dataset, tmp_path):
    run = untrained_run(tiny_dataset, tmp_path / "loc")
    evals = []
    for k in (1, 2):
        out = tmp_path / f"fixed{k}"
        assert cli_main(["eval", "--data", str(tiny_dataset), "--localizer", str(run), "--policy", "fixed-k",
                         "--k", str(k), "--out", str(out), "--max-episodes", "40"]) == 0
        evals.append(str(out))
    out = run_benchmark("ambiguity.py", "--data", tiny_dataset, "--runs", *evals).stdout
    lines = out.splitlines()
    assert "unambiguous" in lines[0] and "resolvable" in lines[0]
    assert any(line.startswith("fixed2") and "all" in line and "[" in line for line in lines)
    assert lines[-2].startswith("resolving every resolvable episode of fixed1")
    assert re.match(r"fixed2 kept only in the strata where its views earn λ = 0.01 a view \(.*\): mIoU \d", lines[-1])
    bad = run_benchmark("ambiguity.py", "--data", tiny_dataset, "--runs", tmp_path, check=False)
    assert bad.returncode != 0 and "not an evaluation folder" in bad.stderr and "Traceback" not in bad.stderr


def test_the_pose_prior_benchmark_on_tiny_adds_band_rows_and_the_strata(tiny_dataset, tmp_path):
    run = untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID)
    out = run_benchmark("pose_prior.py", "--data", tiny_dataset, "--localizer", run, "--split", "train",
                        "--episodes", 30, "--by-ambiguity", "--threads", 1).stdout
    lines = out.splitlines()
    assert sum("band re-id tracks x 0.25" in line for line in lines) == 6  # 3 rows, then 3 strata rows
    assert sum("GT cell tracks (8 m)" in line for line in lines) == 6
    assert sum("band re-id cell tracks (8 m)" in line for line in lines) == 6
    top1 = next(line for line in lines if line.startswith("band-restricted match, top-1 cell"))
    shares = re.findall(r"view \d (\d\.\d+)", top1)
    assert len(shares) == 3 and all(0.0 <= float(x) <= 1.0 for x in shares)
    head = next(i for i, line in enumerate(lines) if line.startswith("by ambiguity"))
    counts = [int(n) for n in re.findall(r"(?:unambiguous|resolvable|unresolvable) (\d+)", lines[head])]
    assert sum(counts) == 30
    assert lines[-1].startswith("a second view's track with perfect re-id")
    noisy = run_benchmark("pose_prior.py", "--data", tiny_dataset, "--localizer", run, "--split", "train",
                          "--episodes", 30, "--threads", 1, "--pose-noise-deg", 2, "--sigma-m", 6).stdout.splitlines()
    assert "pose noise 2 deg, tube 6 m, band 0.05" in noisy[0]
    exact, turned = (next(line for line in text if "1 view + its pose prior" in line) for text in (lines, noisy))
    assert exact != turned  # the tube and the tracks moved


def test_the_error_budget_and_view_sensitivity_benchmarks_run_with_view_tracks_on_tiny(tiny_dataset, tmp_path):
    run = untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID)
    common = ("--data", tiny_dataset, "--localizer", run, "--split", "train", "--episodes", 20, "--threads", 1)
    lines = run_benchmark("error_budget.py", *common).stdout.splitlines()
    assert sum("views + prior + band + tracks x 0.25" in line for line in lines) == 3
    plain = run_benchmark("error_budget.py", *common, "--view-tracks", 0).stdout.splitlines()
    assert sum(line.strip().startswith("2 views + prior + band ") for line in plain) == 1
    out = run_benchmark("view_sensitivity.py", *common, "--pose-prior", "--epipolar", "--view-tracks", 0.25).stdout
    assert "episodes whose best view gains > 0.015" in out

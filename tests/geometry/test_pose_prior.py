"""The pose prior: a drone pixel's ground track and the satellite tube around it."""

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from activegeo.geometry.pose_prior import PosePrior, ViewTracks, pose_prior_for, satellite_extent_m
from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.utils.errors import UserError

PRIOR = PosePrior(ViewpointGrid(), extent_m=120.0, sat_grid=(16, 16))


def test_the_image_centre_of_a_northern_45_degree_view_tracks_through_the_scene_centre():
    # view 1: ring 1 (45 degrees), azimuth 0 (north); the camera looks south at the origin, so
    # the ray through the image centre is at height 9 m 9 m north of it and reaches the ground
    # at the origin; 6 m farther south is the track's far end
    far, near = PRIOR.ground_track(1, (0.5, 0.5))
    np.testing.assert_allclose(near, [0.0, 9.0], atol=1e-9)
    np.testing.assert_allclose(far, [0.0, -6.0], atol=1e-9)


@pytest.mark.parametrize("view", [1, 7, 23, 40, 54])
def test_the_track_passes_through_a_projected_point_below_the_height_bound(view):
    point = np.array([[7.0, -12.0, 4.0]])  # world xyz, 4 m up
    uv, depth = PRIOR.grid.pose(view).project(point, image_px=1)
    assert depth[0] > 0
    far, near = PRIOR.ground_track(view, tuple(uv[0]))
    ab, ap = near - far, point[0, :2] - far
    t = float(ap @ ab / (ab @ ab))
    assert 0.0 < t < 1.0 and np.linalg.norm(ap - t * ab) < 1e-6


def test_log_prior_rows_are_distributions_peaking_on_the_track_and_unknown_points_add_nothing():
    lp = PRIOR.log_prior(torch.tensor([1, 1]), torch.tensor([[0.5, 0.5], [math.nan, math.nan]]))
    assert lp.shape == (2, 256) and lp.dtype == torch.float32
    assert torch.allclose(lp[0].exp().sum(), torch.tensor(1.0), atol=1e-5)
    assert torch.equal(lp[1], torch.zeros(256))
    # the track runs north-south along x = 0: the best cells are in the two middle columns
    best = lp[0].argmax().item()
    assert best % 16 in (7, 8)
    assert lp[0][7 * 16 + 7] > lp[0][7 * 16 + 2]  # 3.75 m from the track vs 41 m


def test_a_pixel_above_the_horizon_has_no_track_and_adds_nothing():
    with pytest.raises(ValueError, match="horizon"):
        PRIOR.ground_track(54, (0.5, -5.0))
    assert torch.equal(PRIOR.log_prior(torch.tensor([54]), torch.tensor([[0.5, -5.0]])), torch.zeros(1, 256))


def test_satellite_extent_comes_from_the_split_s_generator_and_real_data_has_none():
    manifest = {"generator": {"config": {"generator": {"extent_m": 120.0},
                                         "zeroshot_generator": {"extent_m": 140.0}}}}
    assert satellite_extent_m(manifest, "test") == 120.0
    assert satellite_extent_m(manifest, "zeroshot") == 140.0
    assert satellite_extent_m(None, "test") is None
    assert satellite_extent_m({"format": "university-1652"}, "test") is None


def test_the_prompt_s_band_in_its_own_view_is_its_point_hand_worked():
    # the ray through a pixel projects, in the camera that took it, onto that pixel: the band
    # degenerates to the point, and the cell (3, 3) of an 8 x 8 grid (centre 0.4375, 0.4375) is
    # sqrt(2) / 16 from the image centre: log-weight -(2 / 256) / (2 * 0.05**2) = -1.5625
    bands = PRIOR.view_log_prior(torch.tensor([1]), torch.tensor([[0.5, 0.5]]), (8, 8))
    assert bands.shape == (1, PRIOR.grid.num_views, 64) and bands.dtype == torch.float32
    own = bands[0, 0]
    assert own[3 * 8 + 3].item() == pytest.approx(-1.5625, rel=1e-5)
    assert own.max().item() == pytest.approx(-1.5625, rel=1e-5)  # four cells touch the centre
    assert own[0].item() == pytest.approx(-2 * (0.5 - 1 / 16) ** 2 / (2 * 0.05**2), rel=1e-5)


@pytest.mark.parametrize(("first", "later"), [(1, 20), (7, 40), (30, 2), (54, 9)])
def test_a_point_on_the_ray_below_the_height_bound_lies_on_the_band_of_every_later_view(first, later):
    point = np.array([[7.0, -12.0, 4.0]])  # world xyz, 4 m up
    uv, _ = PRIOR.grid.pose(first).project(point, image_px=1)
    target, _ = PRIOR.grid.pose(later).project(point, image_px=1)
    fine = (64, 64)  # cells of 1/64: the cell holding the point's image is within half a diagonal
    band = PRIOR.view_log_prior(torch.tensor([first]), torch.tensor(uv), fine)[0, later - 1]
    cell = int(target[0, 1] * 64) * 64 + int(target[0, 0] * 64)
    assert band[cell].item() >= -(2 * (0.5 / 64) ** 2) / (2 * PRIOR.band_sigma**2) - 1e-6
    # and the band is narrow: most of the view is far from it
    assert (band < -10).float().mean() > 0.5


def test_a_band_row_without_a_prompt_point_adds_nothing():
    bands = PRIOR.view_log_prior(torch.tensor([1, 3]), torch.tensor([[math.nan, math.nan], [0.5, 0.5]]), (4, 4))
    assert torch.equal(bands[0], torch.zeros(PRIOR.grid.num_views, 16))
    assert (bands[1] < 0).any()


def test_a_manifest_without_camera_poses_gets_one_line_naming_it(tmp_path):
    ds = SimpleNamespace(root=tmp_path, split="test", manifest={"splits": {}})
    with pytest.raises(UserError, match="^" + re.escape(f"{tmp_path}: the manifest records no viewpoint grid")):
        pose_prior_for(ds, (16, 16))


def test_pose_noise_turns_each_ray_by_a_fixed_yaw_and_pitch_of_the_asked_spread():
    noisy = PosePrior(ViewpointGrid(), extent_m=120.0, sat_grid=(16, 16), pose_noise_deg=2.0)
    xy = np.random.default_rng(0).uniform(0.2, 0.8, (4000, 2))
    views = np.full(len(xy), 7)

    def errors_deg(view: int) -> tuple[np.ndarray, np.ndarray]:
        (_, exact), (_, turned) = PRIOR._rays(views * 0 + view, xy), noisy._rays(views * 0 + view, xy)
        np.testing.assert_allclose(np.linalg.norm(turned, axis=1), np.linalg.norm(exact, axis=1))
        turn = np.arctan2(turned[:, 1], turned[:, 0]) - np.arctan2(exact[:, 1], exact[:, 0])
        tilt = np.arctan2(turned[:, 2], np.hypot(*turned[:, :2].T)) - np.arctan2(exact[:, 2], np.hypot(*exact[:, :2].T))
        return np.degrees(np.angle(np.exp(1j * turn))), np.degrees(tilt)

    yaw, pitch = errors_deg(7)
    for err in (yaw, pitch):
        assert abs(err.mean()) < 0.1 and abs(err.std() - 2.0) < 0.1
    assert np.corrcoef(yaw, pitch)[0, 1] ** 2 < 0.01
    np.testing.assert_array_equal(errors_deg(7)[0], yaw)  # the same pixel of a view: the same error
    assert np.corrcoef(errors_deg(8)[0], yaw)[0, 1] ** 2 < 0.01  # another view: an independent one
    unknown = noisy.log_prior(torch.tensor([7]), torch.tensor([[math.nan, math.nan]]))
    assert torch.equal(unknown, torch.zeros_like(unknown))


def test_view_tracks_mix_the_matched_cells_tracks_hand_worked():
    # view 2 of M = 2, N = 2 cells, Ns = 2 satellite cells: cell 0's track is (0.9, 0.1), cell 1's (0.2, 0.8)
    cells = torch.tensor([[[0.5, 0.5], [0.5, 0.5]], [[0.9, 0.1], [0.2, 0.8]]])
    tracks = ViewTracks(cells, weight=0.5, band_scale=2.0)
    even = tracks.log_prior(torch.tensor([2]), torch.zeros(1, 2))  # match 1/2, 1/2 -> mix (0.55, 0.45)
    torch.testing.assert_close(even, 0.5 * torch.log(torch.tensor([[0.55, 0.45]])))
    # the band (0, -ln 3) at scale 2 makes the match (0.9, 0.1) -> mix (0.83, 0.17)
    banded = tracks.log_prior(torch.tensor([2]), torch.zeros(1, 2), torch.tensor([[0.0, -math.log(3.0)]]))
    torch.testing.assert_close(banded, 0.5 * torch.log(torch.tensor([[0.83, 0.17]])))


def test_every_view_cell_s_track_is_the_log_prior_of_its_centre():
    cells = PRIOR.cell_tracks((8, 8))
    assert cells.shape == (54, 64, 256)
    torch.testing.assert_close(cells.sum(-1), torch.ones(54, 64))
    for view, cell in ((1, 0), (20, 27), (54, 63)):
        centre = torch.tensor([[(cell % 8 + 0.5) / 8, (cell // 8 + 0.5) / 8]])
        torch.testing.assert_close(cells[view - 1, cell], PRIOR.log_prior(torch.tensor([view]), centre)[0].exp())
    assert PRIOR.cell_tracks((8, 8)) is cells  # computed once per prior and grid
    tracks = PRIOR.view_tracks((8, 8), 0.25)
    assert tracks.cells is cells and tracks.weight == 0.25 and tracks.band_scale == pytest.approx((0.05 / 0.02) ** 2)

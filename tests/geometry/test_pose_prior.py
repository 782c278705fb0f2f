"""The pose prior: a drone pixel's ground track and the satellite tube around it."""

import math

import numpy as np
import pytest
import torch

from activegeo.geometry.pose_prior import PosePrior, satellite_extent_m
from activegeo.geometry.viewpoints import ViewpointGrid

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

import numpy as np
import pytest

from activegeo.geometry.viewpoints import SatelliteFrame, ViewpointGrid, look_at


def test_ids_follow_university1652_rings():
    g = ViewpointGrid()
    assert g.num_views == 54
    assert g.view_id(1, 0) == 1 and g.view_id(1, 17) == 18
    assert g.view_id(2, 0) == 19 and g.view_id(3, 17) == 54
    for v in range(1, 55):
        assert g.view_id(*g.ring_azimuth(v)) == v
    with pytest.raises(ValueError):
        g.ring_azimuth(55)
    assert g.elevation_deg(1) == 45.0 and g.elevation_deg(54) == 15.0
    assert g.azimuth_deg(2) == 20.0


def test_camera_positions_azimuth_from_north_clockwise():
    g = ViewpointGrid(distance_m=100.0)
    north = g.camera_position(1)  # ring 1, azimuth 0
    assert north[0] == pytest.approx(0, abs=1e-9) and north[1] > 0
    east = g.camera_position(g.view_id(1, 4))  # 80 degrees: mostly east
    assert east[0] > 0 and east[0] > abs(east[1])
    assert np.linalg.norm(north) == pytest.approx(100.0)
    assert north[2] == pytest.approx(100 * np.sin(np.radians(45)))


def test_every_camera_sees_the_centre_in_the_middle():
    g = ViewpointGrid()
    for pose in g.poses():
        uv, depth = pose.project(np.zeros((1, 3)), image_px=64)
        np.testing.assert_allclose(uv[0], [32, 32], atol=1e-6)
        assert depth[0] == pytest.approx(g.distance_m)
    # up in the world is up in the image (smaller y)
    pose = g.pose(1)
    uv, _ = pose.project(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10.0]]), 64)
    assert uv[1, 1] < uv[0, 1]


def test_pose_is_computed_once_and_read_only():
    grid = ViewpointGrid()
    pose = grid.pose(20)
    assert grid.pose(np.int64(20)) is pose  # numpy ids (from a tensor) hit the same entry
    fresh = look_at(grid.camera_position(20), np.zeros(3), grid.fov_deg)
    assert np.array_equal(pose.position, fresh.position) and np.array_equal(pose.rotation, fresh.rotation)
    with pytest.raises(ValueError):
        pose.rotation[0, 0] = 1.0  # shared by every caller: nobody may change it
    other = ViewpointGrid(distance_m=50.0).pose(20)
    assert not np.allclose(other.position, pose.position)


def test_angles_between_views():
    g = ViewpointGrid()
    ang = g.angle_between_deg()
    assert ang.shape == (54, 54)
    np.testing.assert_allclose(np.diag(ang), 0, atol=1e-4)
    # same ring, opposite azimuth at 45 deg elevation: 90 degrees apart
    assert ang[0, 9] == pytest.approx(90.0, abs=1e-6)
    assert ang[0, 18] == pytest.approx(15.0, abs=1e-6)  # ring 1 -> ring 2 same azimuth


def test_satellite_frame_round_trip_north_up():
    f = SatelliteFrame(extent_m=160.0, image_px=128)
    assert f.world_to_pixel(np.array([0.0, 0.0])).tolist() == [64.0, 64.0]
    np_pt = f.world_to_pixel(np.array([0.0, 80.0]))  # north edge -> top row
    assert np_pt[1] == pytest.approx(0.0)
    pts = np.array([[12.5, -30.0], [-80.0, 80.0]])
    np.testing.assert_allclose(f.pixel_to_world(f.world_to_pixel(pts)), pts)

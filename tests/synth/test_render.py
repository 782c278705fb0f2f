import io

import numpy as np
from PIL import Image, ImageDraw

from activegeo.geometry.boxes import cxcywh_to_xyxy
from activegeo.geometry.viewpoints import SatelliteFrame, ViewpointGrid
from activegeo.synth.render import render_scene
from activegeo.synth.scene import GeneratorConfig, Scene, generate_scene, prism

GRID = ViewpointGrid()


def _scene(objects, targets):
    return Scene(0, GeneratorConfig(), objects, targets, ["t"] * len(targets), [])


def test_target_behind_tall_box_is_hidden_from_that_side_only():
    target = prism(0, "building", "red", (0, 0), (10, 10), 5)
    wall = prism(1, "building", "white", (0, -11), (14, 6), 30)   # just south of the target
    r = render_scene(_scene([target, wall], [0]), uav_px=64, sat_px=64)
    vis = r.targets[0]["visibility"]
    south, north = GRID.view_id(3, 9), GRID.view_id(3, 0)        # low ring, 180 / 0 degrees
    assert vis[south - 1] < 0.2
    assert vis[north - 1] > 0.95


def test_poses_and_annotations_agree_with_id_buffers():
    target = prism(0, "tank", "red", (0, 0), (6, 6), 6)
    east = prism(1, "tank", "blue", (25, 0), (6, 6), 0.5)  # too low to occlude
    r = render_scene(_scene([target, east], [0]), uav_px=64, sat_px=64)
    ann = r.targets[0]
    for v in range(1, GRID.num_views + 1):
        box, pt, ids = ann["views"][v - 1], ann["points"][v - 1], r.id_buffers[v - 1]
        assert ann["visibility"][v - 1] > 0.9 and box is not None
        # the scene centre projects to the image centre (every camera looks at it)
        assert abs(box[0] - 0.5) < 0.05 and abs(box[1] - 0.5) < 0.1
        assert ids[int(pt[1]), int(pt[0])] == 1                    # point on a target pixel
        x0, y0, x1, y1 = cxcywh_to_xyxy(np.asarray(box)) * 64
        assert x0 <= pt[0] <= x1 and y0 <= pt[1] <= y1
    # an object east of the centre: right half seen from the south, left half from the north
    for v, right in ((GRID.view_id(2, 9), True), (GRID.view_id(2, 0), False)):
        xs = np.nonzero(r.id_buffers[v - 1] == 2)[1]
        assert (xs.mean() > 32) == right
    sat = SatelliteFrame(GeneratorConfig().extent_m, 64).world_to_pixel(np.array([[-6, 6], [6, -6]]))
    np.testing.assert_allclose(ann["sat_box"], sat.ravel(), atol=0.6)


def test_render_is_deterministic_and_jittered():
    scene = generate_scene(4)
    a, b = render_scene(scene, 48, 48), render_scene(scene, 48, 48)

    def png(img):
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        return buf.getvalue()

    assert png(a.satellite) == png(b.satellite)
    assert all(png(x) == png(y) for x, y in zip(a.views, b.views, strict=True))
    assert a.targets == b.targets
    assert np.asarray(a.views[0]).shape == (48, 48, 3)
    assert not np.array_equal(np.asarray(a.views[0]), np.asarray(a.views[1]))


def test_annotations_match_a_direct_count_on_the_id_buffers():
    """Boxes, points and visibility against a per-target recount (odd size: no 8-px words)."""
    scene = generate_scene(11)
    r = render_scene(scene, uav_px=33, sat_px=33)
    seen_somewhere = 0
    for k, t in enumerate(scene.targets):
        ann = r.targets[k]
        for v, ids in enumerate(r.id_buffers):
            ys, xs = np.nonzero(ids == t + 1)
            if len(xs) == 0:
                assert ann["views"][v] is None and ann["points"][v] is None
                assert ann["visibility"][v] == 0
                continue
            seen_somewhere += 1
            box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]) / 33
            np.testing.assert_allclose(cxcywh_to_xyxy(np.asarray(ann["views"][v])), box, atol=1e-4)
            d = (xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2
            j = int(np.argmin(d))
            assert ann["points"][v] == [xs[j] + 0.5, ys[j] + 0.5]
            assert 0 < ann["visibility"][v] <= 1
    assert seen_somewhere > GRID.num_views


def test_pil_fills_polygons_from_float32_buffers():
    """The renderer hands PIL float32 rows, not lists: a Pillow that stopped reading them
    as coordinates would draw nothing or garbage."""
    xy = np.array([3.2, 4.7, 20.5, 6.1, 14.9, 18.3], np.float32)
    a, b = Image.new("L", (24, 24)), Image.new("L", (24, 24))
    ImageDraw.Draw(a).polygon(xy.tolist(), fill=1)
    ImageDraw.Draw(b).draw.draw_polygon(xy, 1, 1)
    assert np.asarray(a).sum() > 50
    assert np.array_equal(np.asarray(a), np.asarray(b))

import pytest

from activegeo.data.stats import compute_stats, move_table
from activegeo.utils.io import atomic_write_json, atomic_write_jsonl


def _ann(scene, target, vis, sat_box, lookalikes=()):
    return {"scene": scene, "target": target, "sat_box": sat_box, "text": "",
            "views": [[0.5, 0.5, 0.1, 0.1]] * 4, "visibility": vis, "points": [[1, 1]] * 4,
            "lookalike_sat_boxes": list(lookalikes)}


def _ep(i, scene, target, view):
    return {"episode": i, "scene": scene, "target": target, "initial_view": view,
            "point": [1, 1], "box": [0, 0, 2, 2]}


@pytest.fixture
def hand_root(tmp_path):
    """4 views (2 rings x 2 azimuths); satellite 100 px."""
    split = {"scenes": ["a"], "unavailable_views": {}, "image_px": {"uav": 8, "satellite": 100}}
    atomic_write_json(tmp_path / "manifest.json", {
        "num_views": 4, "splits": {"train": split, "test": split},
        "viewpoints": {"elevations_deg": [45, 15], "azimuths_per_ring": 2}})
    atomic_write_jsonl(tmp_path / "train" / "annotations.jsonl", [
        _ann("a", 0, [0.3, 1.0, 1.0, 0.2], [0, 0, 10, 10]),
        _ann("a", 1, [1.0, 0.1, 0.9, 0.9], [0, 0, 10, 10])])
    atomic_write_jsonl(tmp_path / "train" / "episodes.jsonl",
                       [_ep(0, "a", 0, 1), _ep(1, "a", 0, 2), _ep(2, "a", 1, 2)])
    atomic_write_jsonl(tmp_path / "test" / "annotations.jsonl", [
        _ann("a", 0, [0.2, 0.6, 0.85, 0.1], [0, 0, 10, 10], [[40, 40, 50, 50]]),
        _ann("a", 1, [1.0, 1.0, 1.0, 1.0], [45, 45, 55, 55])])
    atomic_write_jsonl(tmp_path / "test" / "episodes.jsonl",
                       [_ep(0, "a", 0, 1), _ep(1, "a", 0, 2), _ep(2, "a", 1, 4)])
    return tmp_path


def test_stats_on_hand_built_files(hand_root):
    st = compute_stats(hand_root)
    train, test = st["train"], st["test"]
    # train occluded: (t0 @ 1), (t1 @ 2); view 3 is >= 0.8 for both, the only such view
    assert train["fixed_view_id"] == 3 and train["fixed_view_success"] == 1.0
    assert train["fixed_move"] == "ring 2, azimuth index +0"
    assert train["occluded_share"] == pytest.approx(2 / 3)
    assert test["episodes"] == 3
    assert test["occluded_share"] == pytest.approx(1 / 3)
    assert test["recoverable_share"] == 1.0
    assert test["fixed_view_success"] == 1.0 and test["fixed_relative_success"] == 1.0
    # nearest the centre (50, 50): the look-alike for target 0 (IoU 0), itself for target 1
    assert test["cheat_nearest_centre_miou"] == pytest.approx(1 / 3)
    assert test["cheat_random_miou"] in (pytest.approx(1 / 3), pytest.approx(2 / 3), 1.0)
    assert test["sat_box_median_px"] == 10.0
    assert compute_stats(hand_root) == st  # seeded


def test_move_table_wraps_azimuth_and_marks_off_grid():
    dest, names = move_table(rings=2, azimuths=2)
    ring_up = names.index("ring +1, azimuth index +1")
    assert dest[ring_up].tolist() == [4, 3, 0, 0]   # from ring 2 there is no ring 3
    assert "ring +0, azimuth index +0" not in names

import pytest

from activegeo.eval.metrics import degrees_flown, summarize, view_histograms
from activegeo.geometry.viewpoints import ViewpointGrid


def test_summarize_hand_worked():
    m = summarize([0.1, 0.3, 0.6, 0.25], [1, 2, 3, 2])
    assert m["episodes"] == 4
    assert m["miou"] == pytest.approx(0.3125)
    assert m["acc25"] == pytest.approx(0.75)  # 0.25 counts as a hit
    assert m["acc50"] == pytest.approx(0.25)
    assert m["avg_views"] == pytest.approx(2.0)


def test_summarize_rejects_mismatch_and_empty():
    with pytest.raises(ValueError):
        summarize([], [])
    with pytest.raises(ValueError):
        summarize([0.5], [1, 2])


def test_view_histograms_per_step():
    h = view_histograms([[3, 5], [3, 5, 2], [1]], num_views=6)
    assert sorted(h) == [2, 3]
    assert h[2][4] == pytest.approx(1.0)  # both second views were viewpoint 5
    assert h[3][1] == pytest.approx(1.0)


def test_degrees_flown_hand_worked():
    angles = ViewpointGrid().angle_between_deg()
    # ring 1 (45 degrees up), azimuth 0 -> azimuth 180 (id 10): the camera directions are
    # (0, cos45, sin45) and (0, -cos45, sin45), at 90 degrees; ring 1 -> ring 3 at the same
    # azimuth (id 37, 15 degrees up) is 30 degrees
    flown = degrees_flown([[1], [1, 10], [1, 37, 1]], angles)
    assert flown == pytest.approx([0.0, 90.0, 60.0])


def test_clustered_se_hand_worked():
    from activegeo.eval.metrics import clustered_se, paired_difference

    # within-scene deviations cancel: no between-scene spread, no error
    assert clustered_se([1, 3, 2, 2], ["a", "a", "b", "b"]) == 0.0
    # scene sums -2 and +2 around the mean 2: sqrt(2 / 1 * 8) / 4 = 1
    assert abs(clustered_se([1, 1, 3, 3], ["a", "a", "b", "b"]) - 1.0) < 1e-12
    assert clustered_se([1, 2, 3], ["a", "a", "a"]) == 0.0  # one scene: undefined, reported 0
    d = paired_difference([1, 1, 3, 3], [0, 0, 0, 0], ["a", "a", "b", "b"])
    assert d["diff"] == 2.0 and abs(d["se"] - 1.0) < 1e-12 and abs(d["lo"] - 0.04) < 1e-12

import pytest

from activegeo.eval.metrics import summarize, view_histograms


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

import numpy as np
import pytest
import torch

from activegeo.geometry import boxes as B


def test_format_round_trip_numpy_and_torch():
    xyxy = np.array([[10.0, 20.0, 30.0, 60.0], [0.0, 0.0, 1.0, 1.0]])
    cxcywh = B.xyxy_to_cxcywh(xyxy)
    np.testing.assert_allclose(cxcywh[0], [20.0, 40.0, 20.0, 40.0])
    np.testing.assert_allclose(B.cxcywh_to_xyxy(cxcywh), xyxy)
    t = torch.tensor(xyxy)
    assert torch.allclose(B.cxcywh_to_xyxy(B.xyxy_to_cxcywh(t)), t)


def test_normalize_denormalize():
    box = np.array([32.0, 16.0, 64.0, 48.0])
    n = B.normalize(box, width=128, height=64)
    np.testing.assert_allclose(n, [0.25, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(B.denormalize(n, 128, 64), box)
    tn = B.normalize(torch.tensor(box), 128, 64)
    assert torch.allclose(tn, torch.tensor([0.25, 0.25, 0.5, 0.75], dtype=torch.float64))


def test_iou_hand_worked():
    a = np.array([0.0, 0.0, 2.0, 2.0])
    b = np.array([1.0, 1.0, 3.0, 3.0])  # overlap 1, union 7
    assert B.iou(a, b) == pytest.approx(1 / 7)
    assert B.iou(a, a) == pytest.approx(1.0)
    assert B.iou(a, np.array([5.0, 5.0, 6.0, 6.0])) == 0.0
    # two empty boxes: 0, never NaN
    z = np.zeros(4)
    assert B.iou(z, z) == 0.0


def test_giou_hand_worked():
    a = torch.tensor([0.0, 0.0, 2.0, 2.0])
    b = torch.tensor([1.0, 1.0, 3.0, 3.0])
    # hull 3x3 = 9, union 7: 1/7 - 2/9
    assert B.giou(a, b).item() == pytest.approx(1 / 7 - 2 / 9, abs=1e-6)
    far = torch.tensor([10.0, 10.0, 11.0, 11.0])
    c = torch.tensor([0.0, 0.0, 1.0, 1.0])
    # disjoint: 0 - (121 - 2) / 121
    assert B.giou(c, far).item() == pytest.approx(-(121 - 2) / 121, abs=1e-6)
    assert B.giou(a, a).item() == pytest.approx(1.0, abs=1e-6)


def test_pairwise_shapes_and_values():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 1.0, 1.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [4.0, 4.0, 5.0, 5.0]])
    m = B.pairwise_iou(a, b)
    assert m.shape == (2, 3)
    assert m[0, 1].item() == pytest.approx(1.0)
    assert m[1, 1].item() == pytest.approx(0.25)
    assert B.pairwise_giou(a, b).shape == (2, 3)


def test_giou_gradient_flows():
    a = torch.tensor([[0.1, 0.1, 0.5, 0.6]], requires_grad=True)
    b = torch.tensor([[0.2, 0.2, 0.7, 0.7]])
    (1 - B.giou(a, b)).sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_centre_distance_clip_inside():
    a = np.array([0.0, 0.0, 2.0, 2.0])
    b = np.array([3.0, 4.0, 5.0, 8.0])  # centres (1,1) and (4,6)
    assert B.centre_distance(a, b) == pytest.approx(np.hypot(3, 5))
    np.testing.assert_allclose(B.clip_xyxy(np.array([-5.0, 2.0, 200.0, 50.0]), 128, 40), [0, 2, 128, 40])
    assert B.is_inside(np.array([0.0, 0.0, 128.0, 128.0]), 128, 128)
    assert not B.is_inside(np.array([10.0, 0.0, 5.0, 8.0]), 128, 128)
    assert not B.is_inside(np.array([0.0, 0.0, 129.0, 8.0]), 128, 128)


def test_same_object_mean_by_hand_leaves_the_look_alike_out():
    latest = np.array([10.0, 10.0, 20.0, 20.0])
    history = np.array([[12.0, 10.0, 22.0, 20.0],  # IoU 8/12 = 0.667 with the latest: joins
                        [40.0, 40.0, 50.0, 50.0],  # a look-alike elsewhere: IoU 0, stays out
                        [11.0, 11.0, 21.0, 21.0]])  # IoU 81/119 = 0.681: joins
    expected = np.array([11.0, 10.333333333333334, 21.0, 20.333333333333332])
    np.testing.assert_allclose(B.same_object_mean(history, latest, 0.3), expected)
    # the latest box always joins; above both overlaps it answers alone
    np.testing.assert_allclose(B.same_object_mean(history, latest, 0.7), latest)
    # invalid history rows (padding) never join, whatever they hold
    valid = np.array([True, True, False])
    np.testing.assert_allclose(B.same_object_mean(history, latest, 0.3, valid), [11.0, 10.0, 21.0, 20.0])
    # torch and batched: one row per episode
    t = B.same_object_mean(torch.tensor(np.stack([history, history])), torch.tensor(np.stack([latest, latest])),
                            0.3, torch.tensor([[True, True, True], [True, True, False]]))
    np.testing.assert_allclose(t.numpy(), [expected, [11.0, 10.0, 21.0, 20.0]])

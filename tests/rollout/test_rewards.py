import numpy as np
import pytest

from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.rollout.rewards import RewardConfig, returns_to_go, step_rewards

LAM = RewardConfig(lam=0.01)


def test_gain_against_best_so_far_and_stop_is_zero():
    # u: 0.6 -> 0.3 -> 0.5, then Stop.  r1 = 0.3 - 0.6 - λ; r2 = 0.5 - max(0.6, 0.3) - λ; Stop 0
    r = step_rewards([0.6, 0.3, 0.5], [0.1, 0.2, 0.1], [1, 2, 3], stopped=True, cfg=LAM)
    np.testing.assert_allclose(r, [-0.31, -0.11, 0.0])


def test_gain_over_the_last_answer_telescopes_to_the_final_iou():
    # u: 0.6 -> 0.3 -> 0.5, then Stop.  r1 = 0.3 - 0.6 - λ; r2 = 0.5 - 0.3 - λ (not - 0.6); Stop 0
    cfg = RewardConfig(lam=0.01, gain_over="last")
    r = step_rewards([0.6, 0.3, 0.5], [0.1, 0.2, 0.1], [1, 2, 3], stopped=True, cfg=cfg)
    np.testing.assert_allclose(r, [-0.31, 0.19, 0.0])
    assert returns_to_go(r)[0] == pytest.approx(0.5 - 0.6 - 2 * 0.01)  # final - first - costs
    # the Δρ fallback reads the last distance too: rho 0.2 -> 0.4 -> 0.3 with every IoU 0
    r = step_rewards([0.0, 0.0, 0.0], [0.2, 0.4, 0.3], [1, 2, 3], stopped=False, cfg=cfg)
    np.testing.assert_allclose(r, [-0.21, 0.09])
    with pytest.raises(ValueError, match="gain_over"):
        RewardConfig(gain_over="mean")


def test_delta_rho_when_both_ious_are_zero():
    # u = 0, 0, 0.3; rho = 0.3, 0.2, 0.1; ended by the limit (no Stop decision)
    # r1: u_max = 0 and u2 = 0 -> Δρ = 0.3 - 0.2, minus λ;  r2: u3 > 0 -> 0.3 - 0 - λ
    r = step_rewards([0.0, 0.0, 0.3], [0.3, 0.2, 0.1], [1, 2, 3], stopped=False, cfg=LAM)
    np.testing.assert_allclose(r, [0.09, 0.29])


def test_delta_rho_uses_the_smallest_distance_so_far():
    # rho = 0.2, 0.4, 0.3: r1 = 0.2 - 0.4 - λ; r2 = min(0.2, 0.4) - 0.3 - λ
    r = step_rewards([0.0, 0.0, 0.0], [0.2, 0.4, 0.3], [1, 2, 3], stopped=False, cfg=LAM)
    np.testing.assert_allclose(r, [-0.21, -0.11])


def test_delta_rho_switched_off_charges_only_the_cost():
    cfg = RewardConfig(lam=0.01, delta_rho=False)
    r = step_rewards([0.0, 0.0], [0.5, 0.1], [1, 2], stopped=True, cfg=cfg)
    np.testing.assert_allclose(r, [-0.01, 0.0])


def test_movement_cost_charges_the_angle_flown():
    grid = ViewpointGrid()
    angles = grid.angle_between_deg()
    # views 1 and 10 are opposite azimuths on the 45-degree ring: 180 - 2*45 = 90 degrees apart
    assert angles[0, 9] == pytest.approx(90.0)
    cfg = RewardConfig(lam=0.01, lam_move=0.001)
    r = step_rewards([0.2, 0.5], [0.1, 0.05], [1, 10], stopped=False, cfg=cfg, angles_deg=angles)
    np.testing.assert_allclose(r, [0.3 - 0.01 - 0.09])
    with pytest.raises(ValueError):
        step_rewards([0.2, 0.5], [0.1, 0.05], [1, 10], stopped=False, cfg=cfg)


def test_return_to_go():
    np.testing.assert_allclose(returns_to_go([0.29, -0.11, 0.0]), [0.18, -0.11, 0.0])
    np.testing.assert_allclose(returns_to_go([1.0, 2.0, 3.0]), [6.0, 5.0, 3.0])
    assert returns_to_go([]).shape == (0,)

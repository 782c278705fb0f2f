import math

import pytest
import torch

from activegeo.models.losses import (
    centre_cell,
    detr_loss,
    multiview_loss,
    preserve_improve_loss,
    single_view_loss,
    target_centre_loss,
    top_iou,
)
from activegeo.models.matcher import HungarianMatcher

from .helpers import random_prompt, tiny_localizer


def _pi(u1, ut, **kw):
    return preserve_improve_loss(torch.tensor([u1]), torch.tensor([ut]), reduction="none", **kw).item()


def test_pi_appendix_example():
    # u1 = 0.3 -> uT = 0.4 at tau = 0.5: improved, so only the reach term: 0.1 unweighted
    assert _pi(0.3, 0.4, w_s=1, w_m=1, w_r=1) == pytest.approx(0.1)
    assert _pi(0.3, 0.4) == pytest.approx(0.05)


def test_pi_each_branch():
    assert _pi(0.6, 0.4) == pytest.approx(3 * 0.1)  # success lost: w_s * (0.5 - 0.4)
    assert _pi(0.6, 0.55) == 0.0  # still above tau
    assert _pi(0.4, 0.2) == pytest.approx(1 * 0.2 + 0.5 * 0.3)  # got worse and below tau
    assert _pi(0.3, 0.7) == 0.0
    assert _pi(0.5, 0.45) == pytest.approx(3 * 0.05)  # u1 == tau is the success branch


def test_pi_never_pushes_step_one_down():
    u1 = torch.tensor([0.4, 0.7], requires_grad=True)
    ut = torch.tensor([0.2, 0.3], requires_grad=True)
    preserve_improve_loss(u1, ut).backward()
    assert u1.grad is None or torch.all(u1.grad == 0)
    assert torch.all(ut.grad < 0)


def test_detr_loss_hand_worked():
    # two queries, one target; query 1 sits exactly on the target, query 0 is off by 0.1 in cx
    target = torch.tensor([[0.5, 0.5, 0.2, 0.2]])
    out = {"pred_logits": torch.tensor([[0.0, 0.0]]),
           "pred_boxes": torch.tensor([[[0.6, 0.5, 0.2, 0.2], [0.5, 0.5, 0.2, 0.2]]])}
    terms = detr_loss(out, target)
    assert terms["l1"].item() == pytest.approx(0.0, abs=1e-6)
    assert terms["giou"].item() == pytest.approx(0.0, abs=1e-6)
    # BCE(0, 1) = BCE(0, 0) = ln 2, weighted mean over (1, 0.1) is ln 2
    assert terms["ce"].item() == pytest.approx(math.log(2))
    assert terms["loss"].item() == pytest.approx(math.log(2))
    # only the off query left: L1 = 0.1, GIoU = IoU = 0.1^2.. exact: overlap 0.1 x 0.2
    out1 = {"pred_logits": torch.tensor([[2.0]]), "pred_boxes": torch.tensor([[[0.6, 0.5, 0.2, 0.2]]])}
    t1 = detr_loss(out1, target)
    inter, union = 0.1 * 0.2, 2 * 0.04 - 0.1 * 0.2
    hull = 0.3 * 0.2
    giou = inter / union - (hull - union) / hull
    assert t1["l1"].item() == pytest.approx(0.1, abs=1e-6)
    assert t1["giou"].item() == pytest.approx(1 - giou, abs=1e-6)
    assert t1["ce"].item() == pytest.approx(math.log1p(math.exp(-2.0)), abs=1e-6)
    assert t1["loss"].item() == pytest.approx(t1["ce"].item() + 5 * 0.1 + 2 * (1 - giou), abs=1e-5)


def test_batched_one_target_path_equals_the_matcher_loop():
    # (B, 4) targets take the batched argmin path, a list of (1, 4) the Hungarian loop
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(6, 5, generator=g, requires_grad=True)
    boxes = (torch.rand(6, 5, 4, generator=g) * 0.5 + 0.25).requires_grad_(True)
    targets = torch.rand(6, 4, generator=g) * 0.5 + 0.25
    fast = detr_loss({"pred_logits": logits, "pred_boxes": boxes}, targets)
    loop = detr_loss({"pred_logits": logits, "pred_boxes": boxes}, list(targets[:, None]))
    for k in ("ce", "l1", "giou", "loss"):
        assert fast[k].item() == pytest.approx(loop[k].item(), abs=1e-6)
    g_fast = torch.autograd.grad(fast["loss"], (logits, boxes))
    g_loop = torch.autograd.grad(loop["loss"], (logits, boxes))
    for a, b in zip(g_fast, g_loop, strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_matcher_is_general_and_picks_the_closest():
    m = HungarianMatcher()
    logits = torch.zeros(1, 3)
    boxes = torch.tensor([[[0.2, 0.2, 0.1, 0.1], [0.8, 0.8, 0.1, 0.1], [0.5, 0.5, 0.1, 0.1]]])
    (q, t), = m(logits, boxes, [torch.tensor([[0.79, 0.8, 0.1, 0.1], [0.21, 0.2, 0.1, 0.1]])])
    assert dict(zip(t.tolist(), q.tolist(), strict=True)) == {0: 1, 1: 0}


def test_centre_cell_and_loss():
    boxes = torch.tensor([[0.05, 0.05, 0.1, 0.1], [0.99, 0.5, 0.1, 0.1], [1.0, 1.0, 0.1, 0.1]])
    assert centre_cell(boxes, (4, 5)).tolist() == [0, 2 * 5 + 4, 19]
    logits = torch.full((3, 20), -20.0)
    logits[torch.arange(3), centre_cell(boxes, (4, 5))] = 20.0
    assert target_centre_loss(logits, boxes, (4, 5)).item() < 1e-6


def test_top_iou_uses_the_top_query():
    out = {"pred_logits": torch.tensor([[0.0, 3.0]]),
           "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2], [0.5, 0.5, 0.1, 0.2]]])}
    assert top_iou(out, torch.tensor([[0.5, 0.5, 0.2, 0.2]])).item() == pytest.approx(0.5)


def _batch(loc, b=6, t=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    sat_img = torch.rand(b, 3, 48, 48, generator=g)
    view_img = torch.rand(b, t, 3, 32, 32, generator=g)
    target = torch.cat([torch.rand(b, 2, generator=g) * 0.6 + 0.2, torch.full((b, 2), 0.15)], 1)
    return sat_img, view_img, target


def test_multiview_loss_terms_and_every_step():
    loc = tiny_localizer()
    sat_img, view_img, target = _batch(loc)
    sat = loc.encode_satellite(sat_img)
    views = loc.encode_views(view_img.flatten(0, 1)).view(6, 3, -1, loc.d)
    mask = torch.tensor([[1, 1, 1], [1, 1, 0]] * 3, dtype=torch.bool)
    outs = loc(sat, views, mask, random_prompt(6))
    terms = multiview_loss(outs, target, mask, loc.sat_grid)
    for k in ("det_first", "det_final", "det_final/l1", "pi", "centre", "loss"):
        assert torch.isfinite(terms[k])
    total = terms["det_first"] + terms["det_final"] + terms["pi"] + terms["centre"]
    assert terms["loss"].item() == pytest.approx(total.item(), rel=1e-6)
    every = multiview_loss(outs, target, mask, loc.sat_grid, every_step=True)
    assert every["det_final"].item() != pytest.approx(terms["det_final"].item())
    off = multiview_loss(outs, target, mask, loc.sat_grid, use_pi=False, weights={"centre": 0})
    assert off["pi"].item() == 0.0
    assert off["loss"].item() == pytest.approx((terms["det_first"] + terms["det_final"]).item(), rel=1e-6)
    terms["loss"].backward()
    assert loc.attn_mv.attn.q.weight.grad is not None


def test_loss_falls_on_random_tiny_data():
    torch.set_num_threads(1)
    loc = tiny_localizer()
    sat_img, view_img, target = _batch(loc, b=8, t=1)
    prompt = random_prompt(8)
    opt = torch.optim.AdamW(loc.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        out = loc(loc.encode_satellite(sat_img), loc.encode_views(view_img[:, 0])[:, None],
                  torch.ones(8, 1, dtype=torch.bool), prompt)[0]
        loss = single_view_loss(out, target, loc.sat_grid)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.6 * sum(losses[:5]) / 5

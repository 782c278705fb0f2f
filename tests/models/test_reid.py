"""The view-robust encoder's pieces: cells, the cell InfoNCE, the dual encoder."""

from __future__ import annotations

import math

import torch

from activegeo.models.localizer import build_localizer
from activegeo.models.reid import DualEncoder, ReidBody, cell_infonce, point_cell


def test_point_cell_row_major_on_the_stride_8_grid():
    # 64 px, 8x8 grid: (x=9, y=17) is column 1, row 2 -> 2*8 + 1
    assert point_cell((9.0, 17.0), 64, (8, 8)) == 17
    assert point_cell((0.0, 0.0), 64, (8, 8)) == 0
    assert point_cell((63.9, 63.9), 64, (8, 8)) == 63
    assert point_cell((64.0, 70.0), 64, (8, 8)) == 63  # on / past the edge: the last cell
    # 40 px images have a ceil(40 / 8) = 5 grid
    assert point_cell((39.0, 8.0), 40, (5, 5)) == 1 * 5 + 4


def test_cell_infonce_hand_worked():
    # two candidates at cosine 1 and 0 with tau = 1: CE = log(1 + e^-1) - 0 ... = -log(e / (e + 1))
    anchors = torch.tensor([[1.0, 0.0]])
    candidates = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    loss = cell_infonce(anchors, candidates, torch.tensor([0]), tau=1.0)
    assert math.isclose(float(loss), -math.log(math.e / (math.e + 1)), rel_tol=1e-6)
    # the look-alike as the answer costs more; a lower tau sharpens the right answer
    assert float(cell_infonce(anchors, candidates, torch.tensor([1]), tau=1.0)) > float(loss)
    assert float(cell_infonce(anchors, candidates, torch.tensor([0]), tau=0.1)) < float(loss)


def test_reid_body_embeddings_are_unit_norm_without_position():
    body = ReidBody(16, (8, 8, 16), 1)
    images = torch.rand(2, 3, 40, 40)
    emb = body(images)
    assert emb.shape == (2, 25, 16)
    assert torch.allclose(emb.norm(dim=-1), torch.ones(2, 25), atol=1e-5)
    # no positional encoding: a constant image gives the same embedding in every interior cell
    flat = body(torch.full((1, 3, 40, 40), 0.5))[0].view(5, 5, 16)
    assert torch.allclose(flat[1, 1], flat[2, 2], atol=1e-5)


def test_dual_encoder_keeps_the_reid_body_frozen():
    enc = DualEncoder(16, (8, 8, 16), 0, 8, (8, 8, 8), 0)
    assert all(not p.requires_grad for p in enc.reid.parameters())
    assert enc.reid.always_frozen
    out = enc(torch.rand(2, 3, 40, 40))
    assert out.shape == (2, 25, 16 + 8)  # d model channels, then the e unit embeddings
    assert torch.allclose(out[..., 16:].norm(dim=-1), torch.ones(2, 25), atol=1e-5)
    out[..., :16].sum().backward()
    assert all(p.grad is None for p in enc.reid.parameters())
    assert enc.reid_proj.weight.grad is not None and enc.cnn.proj.weight.grad is not None


def _dual_localizer():
    torch.manual_seed(0)
    return build_localizer(d=16, heads=2, ffn=32, num_queries=4, decoder_layers=1, uav_px=40, sat_px=48,
                           cnn_widths=[8, 8, 16], cnn_extra_blocks=0, image_backbone="dual",
                           reid_dim=8, reid_widths=[8, 8, 8], reid_extra_blocks=0).eval()


def test_localizer_with_dual_backbone_carries_a_target_slot():
    loc = _dual_localizer()
    assert loc.reid_dim == 8 and loc.state_dim == 16 + 7
    views = loc.encode_views(torch.rand(3, 3, 40, 40))
    assert views.shape == (3, 25, 24)
    tokens = torch.randn(3, 2, 16)
    pad = torch.tensor([[False, False], [False, True], [False, False]])
    q1, grounding = loc.init_query(tokens, pad, views, need_grounding=True)
    assert q1.shape == (3, 3, 16) and grounding.shape == (3, 25)
    # the slot holds the unit embedding the grounding head points at, zeros after it
    assert torch.allclose(q1[:, 2, :8].norm(dim=1), torch.ones(3), atol=1e-5)
    assert torch.all(q1[:, 2, 8:] == 0)
    q2, attn = loc.update_query(q1, pad, views, need_weights=True)
    assert torch.equal(q2, loc.update_query(q1, pad, views))
    assert q2.shape == (3, 3, 16) and attn.shape == (3, 25)
    assert torch.allclose(attn.sum(1), torch.ones(3), atol=1e-5)
    # the slot accumulates: a second unit vector is added
    assert torch.all(q2[:, 2, :8].norm(dim=1) > 1.0)
    out = loc.decode(q2, pad, loc.encode_satellite(torch.rand(3, 3, 48, 48)))
    assert out["pred_boxes"].shape == (3, 4, 4) and out["sat_attn"].shape == (3, 36)
    assert loc.state_embedding(q2, pad, out).shape == (3, 23)


def test_a_closed_view_gate_leaves_the_query_and_the_target_slot_as_they_were():
    loc = _dual_localizer()
    loc.enable_mv_gate()
    views = loc.encode_views(torch.rand(3, 3, 40, 40))
    tokens, pad = torch.randn(3, 2, 16), torch.tensor([[False, False], [False, True], [False, False]])
    with torch.no_grad():
        q1 = loc.init_query(tokens, pad, views)
        assert torch.equal(loc.update_query(q1, pad, views), q1)
        loc.mv_gate.copy_(torch.tensor([0.0, 0.1]))  # only the slot's update opens
        q2 = loc.update_query(q1, pad, views)
    assert torch.equal(q2[:, :2], q1[:, :2])
    assert torch.all(q2[:, 2, :8].norm(dim=1) > 1.0)  # a fraction of the found embedding joined


def test_the_target_slot_scores_the_satellite_cell_that_matches_it():
    loc = _dual_localizer()
    with torch.no_grad():
        loc.reid_sat_weight.fill_(100.0)  # let the re-id term dominate the learned scores
    sat = loc.encode_satellite(torch.rand(1, 3, 48, 48))
    emb = sat[..., 16:]
    q = loc._with_slot(torch.zeros(1, 2, 16), emb[0, 7])  # the slot equals cell 7's embedding
    out = loc.decode(q, torch.zeros(1, 2, dtype=torch.bool), sat)
    assert int(out["sat_attn"].argmax()) == 7


def test_a_view_log_prior_of_zeros_changes_nothing_and_a_sharp_one_makes_attn_mv_read_that_cell():
    loc = _dual_localizer()
    views = loc.encode_views(torch.rand(6, 3, 40, 40)).view(3, 2, 25, -1)
    tokens, pad = torch.randn(3, 2, 16), torch.zeros(3, 2, dtype=torch.bool)
    q1 = loc.init_query(tokens, pad, views[:, 0])
    plain, attn = loc.update_query(q1, pad, views[:, 1], need_weights=True)
    zeros, _ = loc.update_query(q1, pad, views[:, 1], need_weights=True, view_log_prior=torch.zeros(3, 25))
    torch.testing.assert_close(zeros, plain)
    cell = 7
    sharp = torch.full((3, 25), -1e4)
    sharp[:, cell] = 0.0
    q2, attn = loc.update_query(q1, pad, views[:, 1], need_weights=True, view_log_prior=sharp)
    assert (attn.argmax(1) == cell).all()
    # the re-id match found the embedding at that cell: the slot gained exactly it
    emb = views[:, 1, cell, 16:]
    torch.testing.assert_close(q2[:, 2, :8] - q1[:, 2, :8], emb / emb.norm(dim=1, keepdim=True), atol=1e-5, rtol=0)

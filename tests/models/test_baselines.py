import math

import numpy as np
import pytest
import torch

from activegeo.models.baselines import (
    BASELINES,
    DEFAULTS,
    anchor_loss,
    anchor_targets,
    build_baseline,
    decode_anchors,
    detgeo_click_map,
    gaussian_click_map,
    kmeans_anchors,
)
from activegeo.models.blocks import top_box
from activegeo.models.prompt_encoder import PromptBatch
from activegeo.utils.errors import UserError

SMALL = dict(d=32, cnn_widths=[8, 16, 32], uav_px=32, sat_px=48)
B = 3


def small(arch, seed=0, **kw):
    torch.manual_seed(seed)
    return build_baseline(arch, **{**SMALL, **kw})


def point_prompt(points, has_point=None):
    b = points.shape[0]
    has_point = torch.ones(b, dtype=torch.bool) if has_point is None else has_point
    return PromptBatch(points, has_point, torch.zeros(b, 4), torch.zeros(b, dtype=torch.bool),
                       torch.zeros(b, 1, dtype=torch.long), torch.ones(b, 1, dtype=torch.bool),
                       torch.zeros(b, dtype=torch.bool))


def inputs(b=B, seed=0):
    g = torch.Generator().manual_seed(seed)
    sat_img, view_img = torch.rand(b, 3, 48, 48, generator=g), torch.rand(b, 3, 32, 32, generator=g)
    prompt = point_prompt(torch.rand(b, 2, generator=g) * 0.8 + 0.1)
    return sat_img, view_img, prompt


@pytest.mark.parametrize("arch", sorted(BASELINES))
def test_protocol_shapes_boxes_and_broadcast(arch):
    m = small(arch)
    sat_img, view_img, prompt = inputs()
    sat = m.encode_satellite(sat_img)
    assert m.sat_grid == (6, 6) and sat.shape == (B, 36, 32)
    views = m.encode_views(view_img)
    assert views.shape == (B, 32 * 32, 3)
    assert torch.equal(views[1, 5 * 32 + 7], view_img[1, :, 5, 7])  # row-major, channels last
    points, pad = m.encode_prompt(prompt)
    assert torch.equal(points, prompt.point[:, None]) and pad.shape == (B, 1) and not pad.any()
    q = m.init_query(points, pad, views)
    n_q = {"detgeo": 1, "ocgnet": 2, "recot": 8, "trogeo": 16}[arch]
    assert q.shape == (B, n_q, 32)
    out = m.decode(q, pad, sat)
    k = {"detgeo": 36 * 9, "ocgnet": 36 * 9, "recot": 1, "trogeo": 144 * 9}[arch]
    assert out["pred_logits"].shape == (B, k) and out["pred_boxes"].shape == (B, k, 4)
    assert out["sat_attn"].shape == (B, 36)
    if arch == "recot":
        assert out["step_boxes"].shape == (B, 6, 4)
        assert torch.equal(out["pred_boxes"][:, 0], out["step_boxes"][:, -1])
        assert not out["pred_logits"].any()
    else:
        grid = (12, 12) if arch == "trogeo" else (6, 6)
        assert out["anchor_raw"].shape == (B, *grid, 9, 5)
        # sat_attn peaks at the satellite cell of the top prediction (2x2 cells on TROGeo's grid)
        cell = out["pred_logits"].argmax(1) // 9
        up = grid[0] // 6
        top_cell = (cell // grid[1]) // up * 6 + (cell % grid[1]) // up
        assert torch.equal(out["sat_attn"].argmax(1), top_cell)
    boxes = out["pred_boxes"]
    assert torch.isfinite(boxes).all() and (boxes >= 0).all() and (boxes <= 1).all()
    # candidates sharing one satellite: batch 1 broadcasts like an expanded copy
    one = m.decode(q, pad, sat[:1])
    expanded = m.decode(q, pad, sat[:1].expand(B, -1, -1))
    for key, value in expanded.items():
        torch.testing.assert_close(one[key], value, atol=1e-5, rtol=1e-5)
    # the engine's path: distinct satellites + a row -> satellite index
    index = torch.arange(B).flip(0)
    indexed, gathered = m.decode(q, pad, sat, sat_index=index), m.decode(q, pad, sat[index])
    for key, value in gathered.items():
        torch.testing.assert_close(indexed[key], value, atol=1e-5, rtol=1e-5)
    # forward = the first view's decode (+ query, prompt_pad); later views ignored
    fwd = m(sat, torch.stack([views, views.flip(0)], 1), torch.ones(B, 2, dtype=torch.bool), prompt)
    assert len(fwd) == 1 and torch.equal(fwd[0]["prompt_pad"], pad)
    torch.testing.assert_close(fwd[0]["query"], q)
    torch.testing.assert_close(fwd[0]["pred_boxes"], boxes)
    state = m.state_embedding(q, pad, out)
    top, score = top_box(out)
    assert state.shape == (B, m.state_dim) == (B, 37) and not state.requires_grad
    torch.testing.assert_close(state, torch.cat([q.mean(1), top, score[:, None]], 1))
    assert m.frozen_in_multiview() == []


@pytest.mark.parametrize("arch", sorted(BASELINES))
def test_training_steps_lower_the_loss(arch):
    m = small(arch)
    sat_img, view_img, prompt = inputs(b=4, seed=1)
    targets = torch.tensor([[0.3, 0.3, 0.10, 0.12], [0.7, 0.4, 0.20, 0.10],
                            [0.5, 0.8, 0.08, 0.08], [0.2, 0.6, 0.15, 0.25]])
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        sat, views = m.encode_satellite(sat_img), m.encode_views(view_img)[:, None]
        out = m(sat, views, torch.ones(4, 1, dtype=torch.bool), prompt)[0]
        terms = m.single_view_loss(out, targets)
        assert set(terms) == ({"l1", "giou", "loss"} if arch == "recot" else {"conf", "xy", "wh", "loss"})
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        losses.append(terms["loss"].item())
    assert losses[-1] < 0.5 * losses[0], losses
    if arch != "recot":  # the click channel of the fuse conv is trained
        fuse = (m.sat_encoder if arch == "trogeo" else m.query_encoder).fuse
        assert fuse.weight[:, 3].abs().sum() > 0


def test_anchor_decoding_hand_worked():
    anchors = torch.tensor([[0.1, 0.1], [0.25, 0.125]])
    raw = torch.zeros(1, 4, 4, 2, 5)
    raw[..., 4] = -5.0
    raw[0, 1, 2, 1] = torch.tensor([0.0, 0.0, math.log(2.0), 0.0, 5.0])
    logits, boxes = decode_anchors(raw, anchors)
    assert logits.shape == (1, 32) and boxes.shape == (1, 32, 4)
    assert int(logits.argmax()) == (1 * 4 + 2) * 2 + 1
    box, score = top_box({"pred_logits": logits, "pred_boxes": boxes})
    torch.testing.assert_close(box[0], torch.tensor([0.625, 0.375, 0.5, 0.125]))
    torch.testing.assert_close(score, torch.sigmoid(torch.tensor([5.0])))
    # a wild tw stays finite and no wider than the satellite
    raw[0, 0, 0, 0, 2] = 1e4
    _, boxes = decode_anchors(raw, anchors)
    assert torch.isfinite(boxes).all() and float(boxes[0, 0, 2]) == 1.0


def test_anchor_target_assignment_hand_worked():
    anchors = torch.tensor([[0.1, 0.1], [0.25, 0.125], [0.5, 0.5]])
    gt = torch.tensor([[0.6, 0.3, 0.2, 0.1]])
    # centre cell: col floor(2.4) = 2, row floor(1.2) = 1; shape IoUs 0.5, 0.64, 0.08 -> anchor 1
    index, t = anchor_targets(gt, anchors, (4, 4))
    assert int(index) == (1 * 4 + 2) * 3 + 1
    torch.testing.assert_close(t[0], torch.tensor([0.4, 0.2, math.log(0.8), math.log(0.8)]))
    # raw outputs equal to those targets (and a sure confidence) give zero box terms
    raw = torch.zeros(1, 4, 4, 3, 5)
    raw[..., 4] = -30.0
    raw[0, 1, 2, 1] = torch.tensor([math.log(0.4 / 0.6), math.log(0.2 / 0.8), math.log(0.8), math.log(0.8), 30.0])
    terms = anchor_loss(raw, anchors, gt)
    assert float(terms["loss"]) < 1e-6
    raw[0, 1, 2, 1, 2] += 0.5  # tw off by 0.5 -> wh = 0.25, loss = 5 * 0.25
    assert abs(float(anchor_loss(raw, anchors, gt)["loss"]) - 1.25) < 1e-5


def test_click_maps():
    # click at the centre of pixel (row 3, col 2) of an 8x8 image
    point = torch.tensor([[2.5 / 8, 3.5 / 8]])
    m = detgeo_click_map(point, 8, 8)
    assert m.shape == (1, 1, 8, 8) and float(m[0, 0, 3, 2]) == pytest.approx(1.0)
    diag = math.sqrt(8**2 + 8**2)
    assert float(m[0, 0, 0, 0]) == pytest.approx((1 - math.sqrt(2**2 + 3**2) / diag) ** 2, rel=1e-5)
    assert float(m[0, 0, 7, 7]) == pytest.approx((1 - math.sqrt(5**2 + 4**2) / diag) ** 2, rel=1e-5)
    assert float(m.max()) == pytest.approx(1.0)
    g = gaussian_click_map(point, 8, 8, sigma=0.1)
    assert float(g[0, 0, 3, 2]) == pytest.approx(1.0) and int(g.flatten().argmax()) == 3 * 8 + 2
    assert float(g[0, 0, 3, 3]) == pytest.approx(math.exp(-((1 / 8) ** 2) / (2 * 0.1**2)), rel=1e-5)


@pytest.mark.parametrize("arch", sorted(BASELINES))
def test_user_errors(arch):
    m = small(arch)
    _, view_img, prompt = inputs()
    points, pad = m.encode_prompt(prompt)
    q = m.init_query(points, pad, m.encode_views(view_img))
    with pytest.raises(UserError, match="single-view baseline: evaluate it with --policy passive"):
        m.update_query(q, pad, m.encode_views(view_img))
    no_point = point_prompt(torch.rand(B, 2), torch.tensor([True, False, True]))
    with pytest.raises(UserError, match=f"{arch} takes a point prompt"):
        m.encode_prompt(no_point)


def test_kmeans_anchors():
    rng = np.random.default_rng(0)
    wh = rng.uniform(0.02, 0.3, (200, 2))
    a = kmeans_anchors(wh, k=9, seed=3)
    assert a == kmeans_anchors(wh, k=9, seed=3)
    assert len(a) == 9 and all(len(p) == 2 for p in a)
    areas = [w * h for w, h in a]
    assert areas == sorted(areas)
    centres = np.array([[0.04, 0.05], [0.10, 0.20], [0.30, 0.15]])
    clusters = np.concatenate([c + rng.normal(0, 0.003, (50, 2)) for c in centres])
    rng.shuffle(clusters)
    got = np.array(kmeans_anchors(clusters, k=3, seed=0))
    np.testing.assert_allclose(got, centres, atol=0.005)
    with pytest.raises(ValueError):
        kmeans_anchors(wh[:5], k=9)


@pytest.mark.parametrize("arch", sorted(BASELINES))
def test_config_round_trip_and_hash(arch):
    m = small(arch, vocab_size=20, reuse_init_for_mv=False, freeze_pretrained=True)
    assert m.config["architecture"] == arch
    assert set(m.config) == set(DEFAULTS[arch]) | {"architecture"}
    again = build_baseline(**m.config)
    s1, s2 = m.state_dict(), again.state_dict()
    assert list(s1) == list(s2) and all(s1[k].shape == s2[k].shape for k in s1)
    # no tensor is stored twice (safetensors refuses shared storage; TROGeo shares its encoder)
    ptrs = [t.data_ptr() for t in s1.values() if t.numel()]
    assert len(ptrs) == len(set(ptrs))
    assert again.config == m.config
    assert m.encoder_hash() == small(arch).encoder_hash()
    with torch.no_grad():
        next(m.parameters()).add_(1.0)
    assert m.encoder_hash() != small(arch).encoder_hash()
    with pytest.raises(TypeError, match="unknown"):
        build_baseline(arch, num_queries=4)


def test_ocgnet_descriptor_is_gap_and_click_weighted_average():
    m = small("ocgnet")
    _, view_img, prompt = inputs()
    views = m.encode_views(view_img)
    tokens = m.query_encoder(view_img, gaussian_click_map(prompt.point, 32, 32, 0.1))
    q = m.init_query(*m.encode_prompt(prompt), views)
    torch.testing.assert_close(q[:, 0], tokens.mean(1))
    # a click in the top-left token cell weights that token most
    corner = point_prompt(torch.full((B, 2), 4 / 32))
    q_corner = m.init_query(*m.encode_prompt(corner), views)
    d_first = (q_corner[:, 1] - tokens[:, 0]).norm(dim=1)
    d_last = (q_corner[:, 1] - tokens[:, -1]).norm(dim=1)
    assert (d_first < d_last).all() and not torch.allclose(q_corner[:, 1], q[:, 1])


def test_trogeo_one_encoder_for_both_views():
    m = small("trogeo")
    sat_img, view_img, prompt = inputs()
    assert not any(k.startswith("query_encoder") for k in m.state_dict())
    points, pad = m.encode_prompt(prompt)
    q = m.init_query(points, pad, m.encode_views(view_img))
    click = gaussian_click_map(prompt.point, 32, 32, m.config["click_sigma"])
    assert torch.equal(q, m.sat_encoder(view_img, click))
    assert torch.equal(m.encode_satellite(sat_img), m.sat_encoder(sat_img, torch.zeros(B, 1, 48, 48)))


def test_default_anchors_fit_small_objects():
    anchors = DEFAULTS["detgeo"]["anchors"]
    assert len(anchors) == 9
    sides = [math.sqrt(w * h) for w, h in anchors]
    assert min(min(p) for p in anchors) >= 0.03 and max(max(p) for p in anchors) <= 0.26
    assert min(abs(s - 13 / 128) for s in sides) < 0.005

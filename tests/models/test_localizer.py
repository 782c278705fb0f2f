import copy

import torch

from activegeo.models.blocks import masked_mean, top_box
from activegeo.models.localizer import build_localizer

from .helpers import random_prompt, tiny_localizer


def _inputs(loc, b=3, t=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    sat = loc.encode_satellite(torch.rand(b, 3, 48, 48, generator=g))
    views = loc.encode_views(torch.rand(b * t, 3, 32, 32, generator=g)).view(b, t, -1, loc.d)
    return sat, views


def test_shapes_of_every_step():
    loc = tiny_localizer()
    sat, views = _inputs(loc)
    assert sat.shape == (3, 36, 32) and loc.sat_grid == (6, 6)
    assert views.shape == (3, 3, 16, 32)
    prompt = random_prompt(3)
    outs = loc(sat, views, torch.ones(3, 3, dtype=torch.bool), prompt)
    assert len(outs) == 3
    p = 3 + prompt.text_ids.shape[1]
    for out in outs:
        assert out["pred_logits"].shape == (3, 4)
        assert out["pred_boxes"].shape == (3, 4, 4)
        assert out["sat_attn"].shape == (3, 36)
        assert out["query"].shape == (3, p, 32)
        assert ((out["pred_boxes"] > 0) & (out["pred_boxes"] < 1)).all()
    boxes, scores = top_box(outs[-1])
    assert boxes.shape == (3, 4) and scores.shape == (3,)
    best = outs[-1]["pred_logits"].argmax(1)
    assert torch.equal(boxes, outs[-1]["pred_boxes"][torch.arange(3), best])
    state = loc.state_embedding(outs[-1]["query"], outs[-1]["prompt_pad"], outs[-1])
    assert state.shape == (3, loc.state_dim) and not state.requires_grad


def test_step_one_depends_only_on_attn_init():
    """A multiview model starting from base weights gives the base output at t = 1,
    whatever Attn_mv holds; later steps do use Attn_mv."""
    base = tiny_localizer()
    multi = copy.deepcopy(base)
    with torch.no_grad():
        for p in multi.attn_mv.parameters():
            p.add_(torch.randn_like(p))
    sat, views = _inputs(base)
    prompt = random_prompt(3)
    mask = torch.ones(3, 3, dtype=torch.bool)
    with torch.no_grad():
        b_out = base(sat, views[:, :1], mask[:, :1], prompt)[0]
        m_outs = multi(sat, views, mask, prompt)
        b_two = base(sat, views, mask, prompt)[1]
    for k in ("pred_logits", "pred_boxes", "sat_attn"):
        assert torch.equal(b_out[k], m_outs[0][k])
    assert not torch.allclose(b_two["pred_boxes"], m_outs[1]["pred_boxes"])


def test_reuse_ablation_updates_with_attn_init():
    loc = tiny_localizer()
    sat, views = _inputs(loc)
    prompt = random_prompt(3)
    tokens, pad = loc.encode_prompt(prompt)
    q1 = loc.init_query(tokens, pad, views[:, 0])
    loc.reuse_init_for_mv = True
    assert torch.equal(loc.update_query(q1, pad, views[:, 1]), loc.attn_init(q1, views[:, 1]).masked_fill(pad[..., None], 0))
    loc.reuse_init_for_mv = False
    assert torch.equal(loc.update_query(q1, pad, views[:, 1]), loc.attn_mv(q1, views[:, 1]).masked_fill(pad[..., None], 0))


def test_padded_steps_repeat_last_real_output():
    loc = tiny_localizer()
    sat, views = _inputs(loc)
    prompt = random_prompt(3)
    mask = torch.tensor([[1, 1, 1], [1, 0, 0], [1, 1, 0]], dtype=torch.bool)
    with torch.no_grad():
        outs = loc(sat, views, mask, prompt)
        short = loc(sat[2:], views[2:, :2], mask[2:, :2], prompt.take(torch.tensor([2])))
    assert torch.allclose(outs[2]["pred_boxes"][1], outs[0]["pred_boxes"][1])
    assert torch.allclose(outs[2]["pred_boxes"][2], outs[1]["pred_boxes"][2])
    assert torch.allclose(outs[1]["pred_boxes"][2], short[1]["pred_boxes"][0], atol=1e-6)


def test_satellite_batch_one_broadcasts():
    loc = tiny_localizer()
    sat, views = _inputs(loc)
    prompt = random_prompt(3)
    with torch.no_grad():
        tokens, pad = loc.encode_prompt(prompt)
        q = loc.init_query(tokens, pad, views[:, 0])
        a = loc.decode(q, pad, sat[:1])
        b = loc.decode(q, pad, sat[:1].expand(3, -1, -1))
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6)


def test_sat_index_reads_distinct_satellites_per_row():
    # the engine's path: 2 distinct satellites, rows 0 and 2 on satellite 1, row 1 on satellite 0
    loc = tiny_localizer()
    sat, views = _inputs(loc)
    prompt = random_prompt(3)
    index = torch.tensor([1, 0, 1])
    with torch.no_grad():
        tokens, pad = loc.encode_prompt(prompt)
        q = loc.init_query(tokens, pad, views[:, 0])
        shared = loc.decode(q, pad, sat[:2], sat_index=index)
        copied = loc.decode(q, pad, sat[:2][index])
    for k in copied:
        assert torch.allclose(shared[k], copied[k], atol=1e-5)


def test_padding_prompt_tokens_do_not_matter():
    loc = tiny_localizer()
    sat, views = _inputs(loc)
    prompt = random_prompt(3)
    prompt.has_point[:] = False
    other = copy.deepcopy(prompt)
    other.point += 0.3  # absent point: its value must not change anything
    with torch.no_grad():
        a = loc(sat, views, torch.ones(3, 3, dtype=torch.bool), prompt)[-1]
        b = loc(sat, views, torch.ones(3, 3, dtype=torch.bool), other)[-1]
    assert torch.allclose(a["pred_boxes"], b["pred_boxes"], atol=1e-6)


def test_masked_mean_ignores_padding():
    x = torch.tensor([[[1.0], [3.0], [100.0]]])
    assert masked_mean(x, torch.tensor([[False, False, True]])).item() == 2.0


def test_encoder_hash_tracks_encoder_weights_only():
    loc = tiny_localizer()
    h = loc.encoder_hash()
    with torch.no_grad():
        loc.attn_mv.norm1.weight.add_(1.0)
    assert loc.encoder_hash() == h
    with torch.no_grad():
        loc.sat_encoder.proj.bias.add_(1.0)
    assert loc.encoder_hash() != h


def test_satellite_log_prior_zeros_change_nothing_and_a_sharp_prior_moves_the_centre():
    loc = tiny_localizer().eval()
    sat, views = _inputs(loc)
    prompt = random_prompt(3)
    tokens, pad = loc.encode_prompt(prompt)
    q = loc.init_query(tokens, pad, views[:, 0])
    plain = loc.decode(q, pad, sat)
    zeros = loc.decode(q, pad, sat, sat_log_prior=torch.zeros(3, 36))
    torch.testing.assert_close(zeros["pred_boxes"], plain["pred_boxes"])
    torch.testing.assert_close(zeros["pred_logits"], plain["pred_logits"])
    # a prior that all but rules out every cell but one pulls the map onto that cell
    cell = 14  # row 2, column 2 of the 6 x 6 grid: centre (2.5 / 6, 2.5 / 6)
    prior = torch.full((3, 36), -1e4)
    prior[:, cell] = 0.0
    sharp = loc.decode(q, pad, sat, sat_log_prior=prior)
    assert (sharp["sat_attn"].argmax(1) == cell).all()
    assert torch.allclose(torch.softmax(sharp["sat_attn"], 1)[:, cell], torch.ones(3))


def test_a_closed_view_gate_answers_every_step_as_the_first_and_an_open_one_does_not():
    loc = tiny_localizer()
    assert "mv_gate" not in loc.config  # an ungated model's config stays as before the gate
    loc.enable_mv_gate()
    assert loc.config["mv_gate"] and torch.equal(loc.mv_gate.detach(), torch.zeros(2))
    sat, views = _inputs(loc)
    prompt, mask = random_prompt(3), torch.ones(3, 3, dtype=torch.bool)
    with torch.no_grad():
        outs = loc(sat, views, mask, prompt)
        for out in outs[1:]:
            assert torch.equal(out["pred_boxes"], outs[0]["pred_boxes"])
        loc.mv_gate.fill_(0.1)  # tanh(10 * 0.1) = 0.76 of Attn_mv's update
        opened = loc(sat, views, mask, prompt)
    assert torch.equal(opened[0]["pred_boxes"], outs[0]["pred_boxes"])
    assert not torch.allclose(opened[1]["pred_boxes"], outs[0]["pred_boxes"])
    # the gate rebuilds from the config (a stage-1 checkpoint of a gated model)
    rebuilt = build_localizer(**loc.config)
    assert rebuilt.mv_gate is not None and set(rebuilt.state_dict()) == set(loc.state_dict())

import pytest
import torch

from activegeo.models.backbones import (
    SmallCNN,
    build_image_encoder,
    build_text_encoder,
    sine_pos_2d,
)
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.utils.errors import UserError

from .helpers import tiny_localizer


def test_sine_positions_are_distinct_per_cell():
    pos = sine_pos_2d(4, 5, 16)
    assert pos.shape == (20, 16)
    assert torch.cdist(pos, pos).add(torch.eye(20)).min() > 1e-3


@pytest.mark.parametrize("px", [32, 48, 64, 96, 128])
def test_cnn_grid_matches_tokens(px):
    enc = SmallCNN(16, widths=(4, 8, 8), extra_blocks=1)
    h, w = enc.grid(px)
    assert enc(torch.rand(2, 3, px, px)).shape == (2, h * w, 16) and h == -(-px // 8)


def test_unknown_backbones_and_missing_dirs_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="unknown image backbone"):
        build_image_encoder("resnet", 16)
    with pytest.raises(UserError, match="unknown text backbone"):
        build_text_encoder("bert", 16)
    with pytest.raises(UserError, match="local model directory"):
        build_image_encoder("dinov2", 16, dinov2_path=str(tmp_path / "nope"))


def test_word_text_encoder_handles_empty_rows():
    enc = build_text_encoder("words", 16, vocab_size=10, heads=2, max_len=6)
    ids = torch.tensor([[3, 4, 0], [0, 0, 0]])
    pad = ids == 0
    out = enc(ids, pad)
    assert out.shape == (2, 3, 16) and torch.isfinite(out).all()


def test_dinov2_from_local_dir(tiny_dinov2):
    enc = build_image_encoder("dinov2", 16, dinov2_path=str(tiny_dinov2))
    assert enc.grid(48) == (6, 6)
    out = enc(torch.rand(2, 3, 48, 48))
    assert out.shape == (2, 36, 16)
    assert not any(p.requires_grad for p in enc.model.parameters())
    assert enc.proj.weight.requires_grad


def test_clip_text_from_local_dir(tiny_clip):
    from activegeo.models.tokenizer import HFTokenizer

    tok = HFTokenizer(tiny_clip)
    ids, pad = tok.encode_batch(["the red tower", "", "tank"], max_len=10)
    assert ids.shape[0] == 3 and pad[1].all() and not pad[0].any()
    enc = build_text_encoder("clip", 16, clip_path=str(tiny_clip))
    out = enc(ids, pad)
    assert out.shape == (3, ids.shape[1], 16) and torch.isfinite(out).all()


def test_localizer_with_both_pretrained_backbones(tiny_dinov2, tiny_clip):
    from activegeo.models.tokenizer import HFTokenizer

    loc = tiny_localizer(image_backbone="dinov2", text_backbone="clip", dinov2_path=str(tiny_dinov2),
                         clip_path=str(tiny_clip), sat_px=48)
    assert loc.sat_grid == (6, 6)
    prompt = make_prompt_batch([{"point": [3, 4], "text": "red tower"}], 32, HFTokenizer(tiny_clip))
    sat = loc.encode_satellite(torch.rand(1, 3, 48, 48))
    views = loc.encode_views(torch.rand(1, 3, 32, 32))[:, None]
    out = loc(sat, views, torch.ones(1, 1, dtype=torch.bool), prompt)[0]
    assert out["pred_boxes"].shape == (1, 4, 4) and out["sat_attn"].shape == (1, 36)

import pytest
import torch

from activegeo.models.prompt_encoder import (
    PromptEncoder,
    fourier_features,
    make_prompt_batch,
    parse_prompt_spec,
)
from activegeo.models.tokenizer import WordTokenizer
from activegeo.utils.errors import UserError

from .helpers import tiny_localizer

ITEMS = [
    {"point": [16, 8], "box": [0, 0, 32, 16], "text": "the red tower"},
    {"point": [8, 24], "box": [4, 4, 12, 12], "text": None},
]
TOK = WordTokenizer.build(["the red tower", "a white tank"])


def test_make_prompt_batch_normalizes_and_masks():
    pb = make_prompt_batch(ITEMS, 32, TOK, use="P+B+L")
    assert pb.point.tolist() == [[0.5, 0.25], [0.25, 0.75]]
    assert pb.box[0].tolist() == [0.0, 0.0, 1.0, 0.5]
    assert pb.has_point.tolist() == [True, True] and pb.has_box.tolist() == [True, True]
    assert pb.has_text.tolist() == [True, False]
    assert pb.text_ids.shape == (2, 3) and pb.text_pad[1].all() and not pb.text_pad[0].any()


def test_per_item_specs_and_empty_prompt():
    pb = make_prompt_batch(ITEMS, 32, TOK, use=["L", {"B"}])
    assert pb.has_point.tolist() == [False, False]
    assert pb.has_box.tolist() == [False, True] and pb.has_text.tolist() == [True, False]
    with pytest.raises(UserError, match="prompt item 1"):
        make_prompt_batch(ITEMS, 32, TOK, use="L")
    with pytest.raises(UserError):
        parse_prompt_spec("P+X")


def test_encoder_tokens_layout_and_padding():
    loc = tiny_localizer()
    tok = WordTokenizer.build(["the red tower"])
    pb = make_prompt_batch(ITEMS, 32, tok, use=["P+L", "B"])
    tokens, pad = loc.encode_prompt(pb)
    assert tokens.shape == (2, 3 + 3, 32)
    assert pad.tolist() == [[False, True, True, False, False, False], [True, False, False, True, True, True]]
    assert torch.all(tokens[pad] == 0)
    assert torch.all(tokens[~pad].abs().sum(-1) > 0)


def test_no_text_column_when_no_item_has_text():
    enc = PromptEncoder(16, torch.nn.Identity(), num_freqs=2)
    pb = make_prompt_batch(ITEMS, 32, TOK, use="P")
    tokens, pad = enc(pb)
    assert tokens.shape == (2, 3, 16) and pad[:, 1:].all()


def test_fourier_features_distinguish_points():
    f = fourier_features(torch.tensor([[0.1, 0.2], [0.2, 0.1]]), 4)
    assert f.shape == (2, 16) and not torch.allclose(f[0], f[1])

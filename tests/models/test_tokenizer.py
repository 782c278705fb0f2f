import json

import pytest

from activegeo.models.tokenizer import WordTokenizer, split_words
from activegeo.utils.errors import UserError


def test_build_encode_unknown_and_pad():
    tok = WordTokenizer.build(["The red tower, north of the tank.", "the white tank"])
    assert tok.vocab[:3] == ["<pad>", "<unk>", "the"]
    assert split_words("North-East of X2!") == ["north", "east", "of", "x2"]
    ids, pad = tok.encode_batch(["the red dragon", "", "tank"], max_len=2)
    assert ids.shape == (3, 2)
    assert ids[0].tolist() == [tok.index["the"], tok.index["red"]]
    assert pad[1].all() and ids[1].tolist() == [0, 0]
    assert ids[2, 0] == tok.index["tank"] and pad[2].tolist() == [False, True]
    assert tok.encode("dragon") == [1]


def test_save_load_round_trip_and_bad_files(tmp_path):
    tok = WordTokenizer.build(["a b c"])
    tok.save(tmp_path / "vocab.json")
    assert WordTokenizer.load(tmp_path / "vocab.json").vocab == tok.vocab
    (tmp_path / "bad.json").write_text(json.dumps({"format": "activegeo-vocab", "vocab": ["a"]}))
    with pytest.raises(UserError, match="bad.json"):
        WordTokenizer.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("[1, 2]")
    with pytest.raises(UserError, match="other.json"):
        WordTokenizer.load(tmp_path / "other.json")

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from activegeo.models.checkpoint import (
    load_localizer,
    read_checkpoint,
    save_checkpoint,
    save_localizer,
)
from activegeo.models.tokenizer import WordTokenizer
from activegeo.utils.errors import UserError

from .helpers import random_prompt, tiny_localizer


def _out(loc):
    g = torch.Generator().manual_seed(1)
    sat = loc.encode_satellite(torch.rand(2, 3, 48, 48, generator=g))
    views = loc.encode_views(torch.rand(2, 3, 32, 32, generator=g))[:, None]
    return loc(sat, views, torch.ones(2, 1, dtype=torch.bool), random_prompt(2))[0]


def test_round_trip(tmp_path):
    loc = tiny_localizer(seed=3)
    tok = WordTokenizer.build(["the red tower"])
    save_localizer(tmp_path / "ck", loc, tok, extra={"step": 7})
    loaded, tok2, extra = load_localizer(tmp_path / "ck", reuse_init_for_mv=True)
    assert tok2.vocab == tok.vocab and extra == {"step": 7} and loaded.reuse_init_for_mv
    loaded.reuse_init_for_mv = False
    with torch.no_grad():
        a, b = _out(loc), _out(loaded)
    for k in ("pred_logits", "pred_boxes", "sat_attn"):
        assert torch.equal(a[k], b[k])
    assert not list(tmp_path.glob("ck/.*"))  # no temp files left


def test_truncated_weights_rejected(tmp_path):
    save_localizer(tmp_path / "ck", tiny_localizer())
    w = tmp_path / "ck" / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-100])
    with pytest.raises(UserError, match=r"model\.safetensors.*truncated"):
        load_localizer(tmp_path / "ck")
    (tmp_path / "ck" / "model.safetensors").unlink()
    with pytest.raises(UserError, match="missing"):
        load_localizer(tmp_path / "ck")


def _rewrite_weights(ck, change):
    w = ck / "model.safetensors"
    state = load_file(str(w))
    change(state)
    save_file(state, str(w))
    cfg = json.loads((ck / "config.json").read_text())
    from activegeo.utils.io import sha256_file

    cfg["weights_sha256"] = sha256_file(w)
    (ck / "config.json").write_text(json.dumps(cfg))


def test_wrong_shape_dtype_and_other_architecture_rejected(tmp_path):
    ck = tmp_path / "ck"
    save_localizer(ck, tiny_localizer())
    _rewrite_weights(ck, lambda s: s.__setitem__("class_head.bias", torch.zeros(2)))
    with pytest.raises(UserError, match=r"class_head\.bias.*\(2,\)"):
        load_localizer(ck)
    _rewrite_weights(ck, lambda s: s.__setitem__("class_head.bias", torch.zeros(1, dtype=torch.float64)))
    with pytest.raises(UserError, match="float64"):
        load_localizer(ck)
    _rewrite_weights(ck, lambda s: s.pop("class_head.bias"))
    with pytest.raises(UserError, match="another architecture"):
        load_localizer(ck)
    # a checkpoint built with other numbers cannot be loaded as this one
    other = tmp_path / "other"
    save_localizer(other, tiny_localizer(num_queries=6))
    cfg = json.loads((other / "config.json").read_text())
    cfg["config"]["num_queries"] = 4
    (other / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UserError, match="num_queries|query_embed"):
        load_localizer(other)
    with pytest.raises(UserError, match="cannot override"):
        load_localizer(other, d=16)


def test_other_kind_rejected(tmp_path):
    save_checkpoint(tmp_path / "pol", torch.nn.Linear(2, 2), "policy", {"hidden": 2})
    with pytest.raises(UserError, match="'policy'"):
        load_localizer(tmp_path / "pol")
    meta, state, tok = read_checkpoint(tmp_path / "pol", "policy")
    assert meta["config"] == {"hidden": 2} and set(state) == {"weight", "bias"} and tok is None


def test_the_answer_overlap_travels_with_the_checkpoint_and_a_bad_one_is_refused(tmp_path):
    loc = tiny_localizer()
    assert loc.answer_overlap is None and "answer_overlap" not in loc.config
    loc.set_answer_overlap(0.3)
    save_localizer(tmp_path / "ck", loc)
    loaded, _, _ = load_localizer(tmp_path / "ck")
    assert loaded.answer_overlap == 0.3 and loaded.config["answer_overlap"] == 0.3
    loaded.set_answer_overlap(None)  # back to the latest decode: the config forgets it
    assert loaded.answer_overlap is None and "answer_overlap" not in loaded.config
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        loc.set_answer_overlap(1.5)
    cfg = json.loads((tmp_path / "ck" / "config.json").read_text())
    cfg["config"]["answer_overlap"] = 0.0
    (tmp_path / "ck" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UserError, match=r"config\.json.*answer's overlap"):
        load_localizer(tmp_path / "ck")

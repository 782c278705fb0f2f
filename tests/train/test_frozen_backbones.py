"""Frozen pretrained backbones (tiny random DINOv2 + CLIP from local folders) stay frozen in
both stages, are one instance, get no optimizer state and are referenced by checkpoints."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from activegeo.models.checkpoint import (
    latest_checkpoint,
    load_localizer,
    load_trained_localizer,
    save_localizer,
)
from activegeo.train.common import STATE_FILE
from activegeo.train.localizer import preset, train_localizer
from activegeo.utils.errors import UserError

transformers = pytest.importorskip("transformers")


def _model(dinov2, clip, **kw):
    return {"d": 32, "ffn": 64, "num_queries": 4, "decoder_layers": 1, "image_backbone": "dinov2",
            "dinov2_path": str(dinov2), "text_backbone": "clip", "clip_path": str(clip), **kw}


def _train(data, out, model=None, stage="single", init=None, steps=3, **kw):
    cfg = dataclasses.replace(preset("tiny", stage), data=str(data), out=str(out), stage=stage, init=init,
                              steps=steps, checkpoint_every=steps, log_every=steps,
                              **({"model": model} if model else {}), **kw)
    train_localizer(cfg, progress=False)
    return latest_checkpoint(Path(out))[0]


def _pristine(dinov2, clip):
    return (transformers.Dinov2Model.from_pretrained(dinov2).state_dict(),
            transformers.CLIPTextModel.from_pretrained(clip).state_dict())


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def frozen_run(tiny_dataset, tiny_dinov2, tiny_clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("frozen") / "base"
    return out, _train(tiny_dataset, out, _model(tiny_dinov2, tiny_clip))


def test_frozen_backbones_are_bit_identical_after_both_stages(tiny_dataset, tiny_dinov2, tiny_clip,
                                                              frozen_run, tmp_path):
    run, _ = frozen_run
    dino, clip = _pristine(tiny_dinov2, tiny_clip)
    loc, tok, _ = load_trained_localizer(run)
    assert loc.uav_encoder.model is loc.sat_encoder.model  # one shared instance
    assert _same(loc.uav_encoder.model.state_dict(), dino)
    assert _same(loc.prompt_encoder.text_encoder.model.state_dict(), clip)
    assert tok.kind == "hf"  # CLIP's own tokenizer, from clip_path
    mv = _train(tiny_dataset, tmp_path / "mv", stage="multiview", init=str(run), steps=2)
    loc2, _, _ = load_localizer(mv)
    assert _same(loc2.uav_encoder.model.state_dict(), dino)
    assert _same(loc2.prompt_encoder.text_encoder.model.state_dict(), clip)


def test_checkpoint_references_frozen_weights_and_has_no_optimizer_state_for_them(frozen_run, tiny_dinov2):
    run, ckpt = frozen_run
    meta = json.loads((ckpt / "config.json").read_text())
    refs = meta["references"]
    assert set(refs) == {"uav_encoder.model", "sat_encoder.model", "prompt_encoder.text_encoder.model"}
    assert refs["uav_encoder.model"] == refs["sat_encoder.model"]
    assert refs["uav_encoder.model"]["source"] == str(tiny_dinov2)
    stored = load_file(str(ckpt / "model.safetensors"))
    assert not any(".model." in k for k in stored)
    loc, _, _ = load_trained_localizer(run)
    frozen = loc.frozen_modules()
    frozen_bytes = sum(t.numel() * t.element_size() for m in frozen.values() for t in m.state_dict().values())
    kept = {k: v for k, v in loc.state_dict().items() if not k.startswith(tuple(f"{n}." for n in frozen))}
    kept_bytes = sum(t.numel() * t.element_size() for t in kept.values())
    size = (ckpt / "model.safetensors").stat().st_size
    assert kept_bytes <= size < kept_bytes + 32_000 and frozen_bytes > 0  # weights + a header
    state = torch.load(ckpt / STATE_FILE, weights_only=True)
    frozen_params = {id(p) for m in frozen.values() for p in m.parameters()}
    trainable = [p for p in loc.parameters() if id(p) not in frozen_params]
    assert frozen_params and sum(len(g["params"]) for g in state["optimizer"]["param_groups"]) == len(trainable)
    assert len(state["optimizer"]["state"]) <= len(trainable)  # (Attn_mv gets no gradient in stage single)


def test_reload_equals_and_a_changed_or_missing_folder_is_one_clear_line(tiny_dinov2, tiny_clip, tmp_path):
    from activegeo.models.localizer import build_localizer

    dino = tmp_path / "dino"
    shutil.copytree(tiny_dinov2, dino)
    torch.manual_seed(1)
    loc = build_localizer(**_model(dino, tiny_clip), uav_px=32, sat_px=48)
    save_localizer(tmp_path / "ck", loc)
    back, _, _ = load_localizer(tmp_path / "ck")
    assert _same(back.state_dict(), loc.state_dict())
    torch.manual_seed(2)  # other weights in the same folder
    transformers.Dinov2Model(transformers.Dinov2Config.from_pretrained(dino)).save_pretrained(dino)
    with pytest.raises(UserError, match="pretrained weights differ") as err:
        load_localizer(tmp_path / "ck")
    assert str(dino) in str(err.value) and "\n" not in str(err.value)
    shutil.rmtree(dino)
    with pytest.raises(UserError, match="local model directory"):
        load_localizer(tmp_path / "ck")


def test_freeze_pretrained_false_fine_tunes_at_its_own_lr(tiny_dataset, tiny_dinov2, tiny_clip, tmp_path):
    ckpt = _train(tiny_dataset, tmp_path / "ft", _model(tiny_dinov2, tiny_clip, freeze_pretrained=False),
                  pretrained_lr_mult=0.5)
    dino, _ = _pristine(tiny_dinov2, tiny_clip)
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["references"] == {}
    stored = load_file(str(ckpt / "model.safetensors"))
    tuned = {k.removeprefix("uav_encoder.model."): v for k, v in stored.items() if k.startswith("uav_encoder.model.")}
    assert tuned.keys() == dino.keys() and not _same(tuned, dino)
    groups = torch.load(ckpt / STATE_FILE, weights_only=True)["optimizer"]["param_groups"]
    assert [g["initial_lr"] for g in groups] == [1e-3, 5e-4]

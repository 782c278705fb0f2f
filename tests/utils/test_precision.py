"""The --precision setting: resolution, casting back, and what it does to a training step."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset
from activegeo.train import localizer as trainer
from activegeo.train.common import DistContext
from activegeo.train.localizer import preset, train_localizer
from activegeo.utils.errors import UserError
from activegeo.utils.precision import autocast, cpu_has_fast_bf16, resolve_precision, to_fp32


def test_resolve_precision():
    assert resolve_precision("fp32") == "fp32"
    assert resolve_precision("bf16") == "bf16"
    assert resolve_precision("auto", "cpu") == ("bf16" if cpu_has_fast_bf16() else "fp32")
    with pytest.raises(UserError, match="fp16 needs a CUDA"):
        resolve_precision("fp16", "cpu")
    with pytest.raises(UserError, match="must be one of"):
        resolve_precision("int8")


def test_autocast_runs_matmuls_in_bf16_and_to_fp32_casts_back():
    a = torch.randn(4, 8)
    with autocast("bf16"):
        out = {"x": a @ a.T, "n": torch.tensor([1]), "list": [a @ a.T]}
    assert out["x"].dtype == torch.bfloat16
    back = to_fp32(out)
    assert back["x"].dtype == torch.float32 and back["list"][0].dtype == torch.float32
    assert back["n"].dtype == torch.int64
    with autocast("fp32"):
        assert (a @ a.T).dtype == torch.float32


def test_precision_round_trips_through_the_saved_config(tiny_dataset, tmp_path):
    base = preset("tiny", "single")
    run = train_localizer(dataclasses.replace(base, data=str(tiny_dataset), out=str(tmp_path / "r"), steps=2,
                                              checkpoint_every=2, precision="bf16",
                                              model={**base.model, "image_backbone": "cnn"}), progress=False)
    saved = json.loads((run / "train_config.json").read_text())
    facts = json.loads((run / "run.json").read_text())
    assert saved["precision"] == "bf16" and facts["precision_resolved"] == "bf16"
    assert dataclasses.replace(base, **{k: saved[k] for k in ("data", "out", "precision")}).precision == "bf16"


def test_a_bf16_step_gives_a_finite_loss_close_to_fp32(tiny_dataset):
    base = preset("tiny", "single")
    cfg = dataclasses.replace(base, data=str(tiny_dataset), out="unused", model={**base.model, "image_backbone": "cnn"})
    train = GeoDataset(tiny_dataset, "train")
    samples = TargetViewDataset(train)
    torch.manual_seed(0)
    loc, tok, _ = trainer._build_or_resume(cfg, train, None)
    losses = {}
    for precision in ("fp32", "bf16"):
        g = torch.Generator()
        terms = trainer._single_step(cfg, loc, samples, tok, 0, DistContext(), g, precision)
        assert terms["loss"].dtype == torch.float32
        losses[precision] = float(terms["loss"])
    assert torch.isfinite(torch.tensor(losses["bf16"]))
    assert losses["bf16"] == pytest.approx(losses["fp32"], rel=0.03)

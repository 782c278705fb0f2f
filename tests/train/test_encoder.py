"""The view-robust encoder trainer: its positives, its loss, resume, and that the localizer
stages leave the encoder untouched."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import activegeo.train.common as common
from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset
from activegeo.models.checkpoint import load_localizer, model_dir
from activegeo.models.reid import ReidBody, point_cell
from activegeo.pipeline import merge_reid
from activegeo.train.encoder import (
    CorrespondencePairs,
    correspondence_loss,
    load_trained_encoder,
    preset,
    train_encoder,
)
from activegeo.train.localizer import preset as loc_preset
from activegeo.train.localizer import train_localizer
from activegeo.utils.errors import UserError


@pytest.fixture(scope="module")
def pairs(tiny_dataset):
    return CorrespondencePairs(TargetViewDataset(GeoDataset(tiny_dataset, "train")), 0.5)


def test_positives_are_the_same_object_and_not_its_look_alikes(pairs):
    b = pairs.batch(6, seed=0, step=0)
    assert b.views_a.shape[0] == b.sats.shape[0] == 6 and len(b.cells) == len(b.positives) >= 6
    assert torch.equal(b.cells, pairs.batch(6, seed=0, step=0).cells)  # a pure function of the step
    px, spx = b.views_a.shape[-1], b.sats.shape[-1]
    gv, gs = (-(-px // 8),) * 2, (-(-spx // 8),) * 2
    n_v, n_s = gv[0] * gv[1], gs[0] * gs[1]
    lookalike_checked = 0
    for (ca, cb, cs), (scene, tid, a, bv) in zip(b.cells.tolist(), b.positives, strict=True):
        row = ca // n_v
        assert cb // n_v == row and cs // n_s == row  # one row: one scene, one pair of views
        t = pairs.ds.target(scene, tid)
        assert t.visibility[a - 1] >= 0.5 and t.visibility[bv - 1] >= 0.5 and a != bv
        assert ca % n_v == point_cell(t.points[a - 1], px, gv)  # the same object in view a ...
        assert cb % n_v == point_cell(t.points[bv - 1], px, gv)  # ... in view b ...
        own = point_cell(((t.sat_box[0] + t.sat_box[2]) / 2, (t.sat_box[1] + t.sat_box[3]) / 2), spx, gs)
        assert cs % n_s == own  # ... and on the satellite
        for box in t.lookalike_sat_boxes if t.lookalike_sat_boxes is not None else []:
            cell = point_cell(((box[0] + box[2]) / 2, (box[1] + box[3]) / 2), spx, gs)
            if cell != own:  # a look-alike elsewhere is one of the negatives, never the answer
                assert cs % n_s != cell
                lookalike_checked += 1
    assert lookalike_checked > 0


def test_correspondence_loss_goes_down_on_a_fixed_batch(pairs):
    torch.manual_seed(0)
    body = ReidBody(16, (8, 16, 16), 1)
    opt = torch.optim.AdamW(body.parameters(), lr=3e-3)
    batch = pairs.batch(8, seed=0, step=1)
    losses = []
    for _ in range(40):
        terms = correspondence_loss(body, batch, tau=0.1)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        losses.append(terms["loss"].item())
    assert losses[-1] < 0.7 * losses[0]


def test_encoder_run_resumes_to_the_same_weights(tiny_dataset, tmp_path, monkeypatch):
    settings = dataclasses.replace(preset("tiny"), data=str(tiny_dataset), precision="fp32")
    train_encoder(dataclasses.replace(settings, out=str(tmp_path / "a")), progress=False)
    real_check = common.check_finite

    def crash_at_13(loss, step, run):
        if step == 13:
            raise UserError("simulated crash", run)
        real_check(loss, step, run)

    monkeypatch.setattr(common, "check_finite", crash_at_13)
    with pytest.raises(UserError, match="simulated crash"):
        train_encoder(dataclasses.replace(settings, out=str(tmp_path / "b")), progress=False)
    monkeypatch.setattr(common, "check_finite", real_check)
    train_encoder(dataclasses.replace(settings, out=str(tmp_path / "b"), resume=True), progress=False)
    a, _ = load_trained_encoder(tmp_path / "a")
    b, numbers = load_trained_encoder(tmp_path / "b")
    assert numbers["dim"] == settings.dim
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name


def test_stages_0_and_1_leave_the_encoder_bit_identical(tiny_dataset, tmp_path):
    enc_run = train_encoder(dataclasses.replace(preset("tiny"), data=str(tiny_dataset), out=str(tmp_path / "enc"),
                                                steps=4), progress=False)
    encoder, _ = load_trained_encoder(enc_run)
    single = merge_reid(loc_preset("tiny", "single"), "single")
    single = dataclasses.replace(single, data=str(tiny_dataset), out=str(tmp_path / "base"), steps=4,
                                 checkpoint_every=4, model={**single.model, "reid_encoder": str(enc_run)})
    base = train_localizer(single, progress=False)
    multi = dataclasses.replace(merge_reid(loc_preset("tiny", "multiview"), "multiview"), data=str(tiny_dataset),
                                out=str(tmp_path / "mv"), init=str(base), steps=3, checkpoint_every=3)
    mv = train_localizer(multi, progress=False)
    for run in (base, mv):
        loc, _, _ = load_localizer(model_dir(run))
        for side in (loc.uav_encoder, loc.sat_encoder):
            for name, t in encoder.state_dict().items():
                assert torch.equal(side.reid.state_dict()[name], t), (run.name, name)

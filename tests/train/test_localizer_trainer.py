"""The localizer trainer on the tiny preset: loss falls, resume is exact, DDP runs."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import activegeo.train.common as common
import activegeo.train.localizer as trainer
from activegeo.models.checkpoint import latest_checkpoint, load_localizer
from activegeo.train.localizer import preset, train_localizer
from activegeo.utils.errors import UserError


def _cfg(data, out, stage="single", **kw):
    return dataclasses.replace(preset("tiny", stage), data=str(data), out=str(out), stage=stage, **{**kw})


def _weights(run):
    return load_file(str(latest_checkpoint(Path(run))[0] / "model.safetensors"))


def _losses(run):
    rows = [json.loads(line) for line in (Path(run) / "log.jsonl").read_text().splitlines()]
    return [r["losses/loss"] for r in rows]


@pytest.fixture(scope="module")
def base_run(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "base"
    train_localizer(_cfg(tiny_dataset, out, steps=60, log_every=5, checkpoint_every=30), progress=False)
    return out


def test_single_view_loss_falls_and_checkpoint_is_published(base_run):
    losses = _losses(base_run)
    assert len(losses) == 12
    assert sum(losses[-3:]) / 3 < sum(losses[:3]) / 3
    folder, info = latest_checkpoint(base_run)
    assert info["done"] and info["step"] == 60
    cfg = json.loads((base_run / "train_config.json").read_text())
    facts = json.loads((base_run / "run.json").read_text())
    assert cfg["stage"] == "single" and facts["model_resolved"]["d"] == 32


def test_resume_after_interruption_gives_the_same_weights(tiny_dataset, tmp_path, monkeypatch):
    full = tmp_path / "full"
    train_localizer(_cfg(tiny_dataset, full, steps=20, checkpoint_every=10), progress=False)

    real_check = common.check_finite

    def crash_at_13(loss, step, run):
        if step == 13:
            raise UserError("simulated crash", run)
        real_check(loss, step, run)

    part = tmp_path / "part"
    monkeypatch.setattr(common, "check_finite", crash_at_13)
    with pytest.raises(UserError, match="simulated crash"):
        train_localizer(_cfg(tiny_dataset, part, steps=20, checkpoint_every=10), progress=False)
    assert latest_checkpoint(part)[1]["step"] == 10
    monkeypatch.setattr(common, "check_finite", real_check)
    with pytest.raises(UserError, match="pass --resume"):
        train_localizer(_cfg(tiny_dataset, part, steps=20, checkpoint_every=10), progress=False)
    train_localizer(_cfg(tiny_dataset, part, steps=20, checkpoint_every=10, resume=True), progress=False)
    a, b = _weights(full), _weights(part)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_multiview_freezes_encoders_and_attn_init(tiny_dataset, base_run, tmp_path):
    mv = tmp_path / "mv"
    train_localizer(_cfg(tiny_dataset, mv, "multiview", init=str(base_run), steps=6), progress=False)
    base, new = _weights(base_run), _weights(mv)
    frozen = [k for k in base if k.split(".")[0] in ("uav_encoder", "sat_encoder", "prompt_encoder", "attn_init")]
    assert frozen
    assert all(torch.equal(base[k], new[k]) for k in frozen)
    assert not all(torch.equal(base[k], new[k]) for k in base if k.startswith("attn_mv."))
    assert not all(torch.equal(base[k], new[k]) for k in base if k.startswith("decoder."))


def test_multiview_starts_attn_mv_as_a_copy_of_attn_init(tiny_dataset, base_run, tmp_path):
    base = _weights(base_run)
    for copy_init in (True, False):
        mv = tmp_path / f"mv-{copy_init}"
        train_localizer(_cfg(tiny_dataset, mv, "multiview", init=str(base_run), steps=1, lr=1e-12,
                             mv_from_init=copy_init), progress=False)
        new = _weights(mv)
        source = "attn_init." if copy_init else "attn_mv."
        for k in (k for k in base if k.startswith("attn_mv.")):
            torch.testing.assert_close(new[k], base[source + k.removeprefix("attn_mv.")], rtol=0, atol=1e-9)


def test_multiview_with_a_view_gate_opens_it_and_reloads_it(tiny_dataset, base_run, tmp_path):
    mv = tmp_path / "mv-gate"
    train_localizer(_cfg(tiny_dataset, mv, "multiview", init=str(base_run), steps=6, mv_gate=True),
                    progress=False)
    gate = _weights(mv)["mv_gate"]
    assert gate.shape == (2,) and bool((gate != 0).any())  # trained from zero
    loc, _, _ = load_localizer(latest_checkpoint(mv)[0])
    assert loc.config["mv_gate"] and torch.equal(loc.mv_gate.detach(), gate)
    assert "mv_gate" not in _weights(base_run)


def test_multiview_needs_init(tiny_dataset, tmp_path):
    with pytest.raises(UserError, match="needs --init"):
        train_localizer(_cfg(tiny_dataset, tmp_path / "x", "multiview"), progress=False)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tiny_dataset, tmp_path, monkeypatch):
    real = trainer.single_view_loss

    def nan_after_12(out, *a, **kw):
        terms = real(out, *a, **kw)
        nan_after_12.calls += 1
        if nan_after_12.calls > 12:
            terms["loss"] = terms["loss"] * float("nan")
        return terms

    nan_after_12.calls = 0
    monkeypatch.setattr(trainer, "single_view_loss", nan_after_12)
    run = tmp_path / "nan"
    with pytest.raises(UserError, match="at step 12"):
        train_localizer(_cfg(tiny_dataset, run, steps=20, checkpoint_every=10), progress=False)
    assert latest_checkpoint(run)[1]["step"] == 10


@pytest.mark.skipif(shutil.which("torchrun") is None and not Path(sys.executable).with_name("torchrun").exists(),
                    reason="torchrun not installed")
def test_two_process_gloo_run(tiny_dataset, tmp_path, master_port):
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [torchrun, "--nproc_per_node=2", f"--master_port={master_port}", "-m", "activegeo.cli.main", "train",
         "localizer", "--data", str(tiny_dataset), "--out", str(out), "--preset", "tiny", "--steps", "4",
         "--checkpoint-every", "2", "--no-progress"],
        capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert latest_checkpoint(out)[1] == {"step": 4, "dir": "ckpt-0000004", "done": True}
    assert json.loads((out / "run.json").read_text())["world_size"] == 2


def test_multiview_with_the_pose_prior_and_band_feeds_them_to_every_step(tiny_dataset, base_run, tmp_path,
                                                                        monkeypatch):
    seen = []
    real = trainer._trajectory_priors

    def spy(prior, trajs, prompt, loc, epipolar, device):
        out = real(prior, trajs, prompt, loc, epipolar, device)
        seen.append((trajs, out))
        return out

    monkeypatch.setattr(trainer, "_trajectory_priors", spy)
    mv = tmp_path / "mv-pp"
    train_localizer(_cfg(tiny_dataset, mv, "multiview", init=str(base_run), steps=3, pose_prior=True,
                         epipolar=True), progress=False)
    assert len(seen) == 3 and all(torch.isfinite(torch.tensor(_losses(mv))))
    trajs, priors = seen[0]
    loc, _, _ = load_localizer(latest_checkpoint(mv)[0])
    ns, n = loc.sat_grid[0] * loc.sat_grid[1], loc.view_grid[0] * loc.view_grid[1]
    T = max(len(t.views) for t in trajs)
    assert priors["sat_log_prior"].shape == (len(trajs), ns)
    assert priors["view_log_prior"].shape == (len(trajs), T, n)
    short = [i for i, t in enumerate(trajs) if len(t.views) < T]
    for i in short:  # padded steps add nothing
        assert torch.equal(priors["view_log_prior"][i, len(trajs[i].views):], torch.zeros(T - len(trajs[i].views), n))
    cfg = json.loads((mv / "train_config.json").read_text())
    assert cfg["pose_prior"] and cfg["epipolar"]
    with pytest.raises(UserError, match="needs the pose prior"):
        train_localizer(_cfg(tiny_dataset, tmp_path / "y", "multiview", init=str(base_run), epipolar=True),
                        progress=False)
    with pytest.raises(UserError, match="stage multiview only"):
        train_localizer(_cfg(tiny_dataset, tmp_path / "z", pose_prior=True), progress=False)


def test_a_zero_prior_in_the_multiview_forward_changes_no_output(tiny_dataset, base_run):
    from models.helpers import random_prompt

    loc, _, _ = load_localizer(latest_checkpoint(base_run)[0])
    loc.eval()
    g = torch.Generator().manual_seed(0)
    px, spx = loc.config["uav_px"], loc.config["sat_px"]
    sat = loc.encode_satellite(torch.rand(2, 3, spx, spx, generator=g))
    views = loc.encode_views(torch.rand(6, 3, px, px, generator=g)).view(2, 3, -1, loc.d)
    prompt = random_prompt(2, vocab=loc.config["vocab_size"])
    mask = torch.ones(2, 3, dtype=torch.bool)
    with torch.no_grad():
        plain = loc(sat, views, mask, prompt)
        zeros = loc(sat, views, mask, prompt, sat_log_prior=torch.zeros(2, sat.shape[1]),
                    view_log_prior=torch.zeros(2, 3, views.shape[2]))
    for a, b in zip(plain, zeros, strict=True):
        torch.testing.assert_close(a["pred_boxes"], b["pred_boxes"], atol=1e-5, rtol=1e-5)

"""SFT on the tiny oracle trajectories: the loss falls, the kept policy is the best val
epoch, resume is exact, and two gloo processes run it."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import activegeo.train.common as common
from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import latest_checkpoint, load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.train.common import DistContext
from activegeo.train.oracle import (
    Trajectories,
    join_trajectories,
    load_trajectories,
    run_oracle,
    select_episodes,
)
from activegeo.train.oracle import preset as oracle_preset
from activegeo.train.sft import (
    best_entry,
    closed_loop,
    preset,
    stop_balance_weight,
    train_sft,
)
from activegeo.utils.errors import UserError

TORCHRUN = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))


def _cfg(data, loc, oracle, out, **kw):
    return dataclasses.replace(preset("tiny"), oracle=str(oracle), localizer=str(loc), data=str(data), out=str(out), **{**kw})


def _log(run):
    return [json.loads(line) for line in (Path(run) / "log.jsonl").read_text().splitlines()]


def test_loss_falls_and_the_kept_policy_is_the_best_val_epoch(sft_run, tiny_dataset, tiny_localizer):
    rows = _log(sft_run)
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert rows[-1]["losses/loss"] < rows[0]["losses/loss"]
    assert all(r["losses/loss"] == pytest.approx(r["losses/stop_bce"] + r["losses/view_ce"]) for r in rows)
    m = json.loads((sft_run / "metrics.json").read_text())
    history = m["history"]
    assert [h["miou"] for h in history] == [r["val/miou"] for r in rows]
    assert m["selected_step"] == best_entry(history)["step"]
    assert all(h["miou"] <= m["miou"] for h in history)
    assert m["split"] == "val" and m["policy"] == "sft" and m["prompt"] == "P+B+L"
    # the saved best policy reproduces its val result closed-loop
    loc, tok, _ = load_trained_localizer(tiny_localizer)
    val = GeoDataset(tiny_dataset, "val")
    policy, cfg = load_trained_policy(sft_run)
    precision = json.loads((sft_run / "run.json").read_text())["precision_resolved"]
    again = closed_loop(loc, tok, val, select_episodes(val, cfg["val_max_episodes"], 0), policy, "P+B+L",
                        FeatureCache(loc, val, "cpu", precision=precision), DistContext(), precision=precision)
    assert again["miou"] == pytest.approx(m["miou"], abs=1e-9)
    assert again["avg_views"] == pytest.approx(m["avg_views"])
    assert latest_checkpoint(sft_run)[1] == {"step": 4, "dir": "ckpt-0000004", "done": True}


def test_best_entry_breaks_ties_by_fewer_views():
    history = [{"step": 1, "miou": 0.30, "avg_views": 2.0}, {"step": 2, "miou": 0.30, "avg_views": 1.5},
               {"step": 3, "miou": 0.29, "avg_views": 1.0}]
    assert best_entry(history)["step"] == 2


def test_resume_after_interruption_gives_the_same_weights(tiny_dataset, tiny_localizer, oracle_run, tmp_path,
                                                          monkeypatch):
    full = tmp_path / "full"
    train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, full), progress=False)
    steps_per_epoch = -(-json.loads((oracle_run / "trajectories.json").read_text())["decisions"] // 32)
    real = common.check_finite

    def crash_in_epoch_2(loss, step, run):
        if step == steps_per_epoch + 1:
            raise UserError("simulated crash", run)
        real(loss, step, run)

    part = tmp_path / "part"
    monkeypatch.setattr(common, "check_finite", crash_in_epoch_2)
    with pytest.raises(UserError, match="simulated crash"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, part), progress=False)
    assert latest_checkpoint(part)[1]["step"] == 1
    monkeypatch.setattr(common, "check_finite", real)
    with pytest.raises(UserError, match="pass --resume"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, part), progress=False)
    train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, part, resume=True), progress=False)
    for sub in (latest_checkpoint(full)[0].name, "best"):
        a, b = load_file(str(full / sub / "model.safetensors")), load_file(str(part / sub / "model.safetensors"))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), sub
    assert json.loads((full / "metrics.json").read_text()) == json.loads((part / "metrics.json").read_text())


def test_stop_balance_weight_and_its_run(sft_run, tiny_dataset, tiny_localizer, oracle_run, tmp_path):
    assert stop_balance_weight(torch.tensor([0, 0, 0, 5, 0, 2])) == 2.0  # 4 Stop, 2 Continue
    assert stop_balance_weight(torch.tensor([0, 0])) == 1.0
    run = train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "bal", epochs=1, stop_balance=True,
                         stop_target="oracle"), progress=False)
    actions = load_file(str(oracle_run / "trajectories.safetensors"))["action"]
    saved = json.loads((run / "train_config.json").read_text())
    facts = json.loads((run / "run.json").read_text())
    assert saved["stop_balance"] and facts["continue_weight"] == stop_balance_weight(actions)
    assert json.loads((sft_run / "run.json").read_text())["continue_weight"] == 1.0  # plain BCE
    with pytest.raises(UserError, match="stop-balance weighs the oracle's Stop labels"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "bal-gain", stop_balance=True),
                  progress=False)


def test_the_presets_view_frames(sft_run, tiny_dataset, tiny_localizer, oracle_run, tmp_path):
    """tiny (like demo) trains in the initial view's frame, turning by the dataset's azimuths;
    the SPEC's absolute frame is one switch away."""
    grid = GeoDataset(tiny_dataset, "val").grid
    policy, _ = load_trained_policy(sft_run)
    assert (policy.cfg.view_frame, policy.cfg.azimuths) == ("initial", grid.azimuths_per_ring)
    assert (preset("paper").view_frame, preset("paper").view_target, preset("paper").stop_target) == (
        "absolute", "oracle", "oracle")
    # the gain stop target prices a view at the oracle's own min gain unless told otherwise
    min_gain = json.loads((oracle_run / "trajectories.json").read_text())["config"]["min_gain"]
    assert json.loads((sft_run / "run.json").read_text())["stop_cost_resolved"] == min_gain
    with pytest.raises(UserError, match="stop-target gain needs --view-target gain"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "bad-stop", view_target="oracle"),
                  progress=False)
    run = train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "abs", epochs=1,
                         view_frame="absolute"), progress=False)
    assert load_trained_policy(run)[0].cfg.view_frame == "absolute"
    with pytest.raises(UserError, match="view-frame must be absolute or initial"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "bad", view_frame="north"),
                  progress=False)


def test_refuses_trajectories_of_another_localizer(tiny_dataset, oracle_run, tmp_path):
    other = tmp_path / "loc"
    shutil.copytree(Path(json.loads((oracle_run / "trajectories.json").read_text())["localizer"]), other)
    ckpt = latest_checkpoint(other)[0]
    meta = json.loads((ckpt / "config.json").read_text())
    meta["weights_sha256"] = "0" * 64  # another model as far as the identity check goes
    (ckpt / "config.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match="another localizer"):
        train_sft(_cfg(tiny_dataset, other, oracle_run, tmp_path / "x"), progress=False)


@pytest.mark.skipif(not Path(TORCHRUN).exists(), reason="torchrun not installed")
def test_two_process_gloo_run(tiny_dataset, tiny_localizer, oracle_run, tmp_path, master_port):
    out = tmp_path / "ddp"
    proc = subprocess.run(
        [TORCHRUN, "--nproc_per_node=2", f"--master_port={master_port}", "-m", "activegeo.cli.main", "train", "sft",
         "--oracle", str(oracle_run), "--localizer", str(tiny_localizer), "--data", str(tiny_dataset),
         "--out", str(out), "--preset", "tiny", "--epochs", "2", "--no-progress"],
        capture_output=True, text=True, timeout=240, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert latest_checkpoint(out)[1] == {"step": 2, "dir": "ckpt-0000002", "done": True}
    assert json.loads((out / "run.json").read_text())["world_size"] == 2
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 16 and len(m["history"]) == 2
    assert "selected step" in proc.stdout


def test_the_gain_view_target_trains_the_view_head_on_the_oracles_scores(oracle_run, tiny_dataset, tiny_localizer,
                                                                        tmp_path):
    run = train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "gain", epochs=2, view_target="gain"),
                    progress=False)
    rows = _log(run)
    assert rows[-1]["losses/view_ce"] < rows[0]["losses/view_ce"]  # the regression's error falls
    assert json.loads((run / "train_config.json").read_text())["view_target"] == "gain"
    with pytest.raises(UserError, match="oracle or gain"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "bad", view_target="argmax"),
                  progress=False)
    with pytest.raises(UserError, match="view-tau must be > 0"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "bad-tau", view_target="gain",
                       view_tau=0.0), progress=False)


def test_the_gain_view_target_refuses_trajectories_without_gains(oracle_run, tiny_dataset, tiny_localizer, tmp_path):
    old = tmp_path / "old-oracle"
    shutil.copytree(oracle_run, old)
    tensors = load_file(str(old / "trajectories.safetensors"))
    del tensors["view_gain"]
    save_file(tensors, str(old / "trajectories.safetensors"))
    with pytest.raises(UserError, match="hold no view gains"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, old, tmp_path / "sft", view_target="gain"), progress=False)


def test_visited_states_join_the_oracles_decisions(sft_run, oracle_run, tiny_dataset, tiny_localizer, tmp_path):
    visited = tmp_path / "visited"
    run_oracle(dataclasses.replace(oracle_preset("tiny"), localizer=str(tiny_localizer), data=str(tiny_dataset),
                                   out=str(visited), policy=str(sft_run), max_episodes=16), progress=False)
    a, b = load_trajectories(oracle_run), load_trajectories(visited)
    joined = join_trajectories(a, b, visited).tensors
    E = len(a.tensors["episode_id"])
    assert joined["state"].shape[0] == a.num_decisions + b.num_decisions
    assert torch.allclose(joined["view_gain"][a.num_decisions:], b.tensors["view_gain"], rtol=0, atol=0,
                          equal_nan=True)
    # each joined decision still points at its own episode (its initial view frames the policy)
    rows = joined["decision_episode"][a.num_decisions:]
    assert torch.equal(rows - E, b.tensors["decision_episode"])
    assert torch.equal(joined["views"][rows, 0], b.tensors["views"][b.tensors["decision_episode"], 0])
    run = train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "sft", epochs=1, visited=str(visited)),
                    progress=False)
    plain = train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "plain", epochs=1), progress=False)
    assert common.run_key(_cfg(tiny_dataset, tiny_localizer, oracle_run, run, visited=str(visited)))["key"] != \
        common.run_key(_cfg(tiny_dataset, tiny_localizer, oracle_run, plain))["key"]
    assert (run / "best" / "model.safetensors").is_file()
    with pytest.raises(UserError, match="needs --stop-target gain"):
        train_sft(_cfg(tiny_dataset, tiny_localizer, oracle_run, tmp_path / "bad", stop_target="oracle",
                       visited=str(visited)), progress=False)
    with pytest.raises(UserError, match="cannot be joined"):
        join_trajectories(a, Trajectories({k: v for k, v in b.tensors.items() if k != "view_gain"}, b.meta), visited)

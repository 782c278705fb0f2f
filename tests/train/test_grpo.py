"""GRPO on the tiny preset: a few iterations with finite logs and acting clipping,
rollouts seeded per episode, the flat decision batch, the selection rule, two gloo processes."""

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import latest_checkpoint, load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.rollout.rewards import RewardConfig, episode_rewards
from activegeo.train.grpo import (
    decision_batch,
    preset,
    rollout,
    select_entry,
    train_grpo,
)
from activegeo.train.oracle import episode_set
from activegeo.utils.errors import UserError

TORCHRUN = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
LOGGED = ("charts/reward_mean", "charts/zero_var_groups", "losses/approx_kl", "charts/clipfrac", "charts/avg_views")


def _log(run):
    return [json.loads(line) for line in (Path(run) / "log.jsonl").read_text().splitlines()]


def test_a_few_iterations_log_finite_values_and_clipping_acts(tiny_dataset, tiny_localizer, sft_run, tmp_path):
    out = tmp_path / "grpo"
    cfg = dataclasses.replace(preset("tiny"), sft=str(sft_run), localizer=str(tiny_localizer), data=str(tiny_dataset), out=str(out), **{"lam_move": 1e-4})
    train_grpo(cfg, progress=False)
    rows = _log(out)
    assert [r["step"] for r in rows] == [1, 2, 3, 4]  # 8 episodes / 2 per batch
    for r in rows:
        assert all(k in r and math.isfinite(r[k]) for k in LOGGED)
        assert r["losses/approx_kl"] >= 0 and 0 <= r["charts/zero_var_groups"] <= 1
        assert 1 <= r["charts/avg_views"] <= 7
    assert any(r["charts/clipfrac"] > 0 for r in rows)  # the passes after the first move the ratio
    assert rows[-1]["losses/approx_kl"] > 0
    m = json.loads((out / "metrics.json").read_text())
    assert [h["step"] for h in m["history"]] == [2, 4]
    assert m["selected_step"] == select_entry(m["history"], m["sft_val"]["avg_views"], cfg.lam, cfg.lam_move)["step"]
    assert latest_checkpoint(out)[1]["done"]
    trained, _ = load_trained_policy(out)
    sft, _ = load_trained_policy(sft_run)
    assert any(not torch.equal(a, b) for a, b in zip(trained.state_dict().values(), sft.state_dict().values(),
                                                       strict=True))


def test_rollouts_are_seeded_per_episode_and_batch_holds_every_decision(tiny_dataset, tiny_localizer, sft_run):
    loc, tok, _ = load_trained_localizer(tiny_localizer)
    ds = GeoDataset(tiny_dataset, "train")
    eset = episode_set(ds, tok, ds.episodes[:3], "random", 0)
    cache = FeatureCache(loc, ds, "cpu")
    policy, _ = load_trained_policy(sft_run)
    together = rollout(loc, cache, eset, [0, 1, 2], policy, 6, seed=0, iteration=5)
    alone = rollout(loc, cache, eset, [2], policy, 6, seed=0, iteration=5)
    assert [r.views for r in together[12:]] == [r.views for r in alone]
    assert len({tuple(r.views) for r in together}) > 1  # sampling, not greedy
    assert [r.views for r in rollout(loc, cache, eset, [0, 1, 2], policy, 6, seed=0, iteration=5)] == [
        r.views for r in together]  # the same iteration samples the same trajectories
    other = rollout(loc, cache, eset, [0, 1, 2], policy, 6, seed=0, iteration=6)
    assert [r.views for r in other] != [r.views for r in together]  # another iteration, other samples
    cfg = RewardConfig(lam=0.05)
    batch = decision_batch(together, 6, cfg, None, "cpu")
    n = sum(len(r.decisions) for r in together)
    assert batch["state"].shape == (n, loc.state_dim) and batch["returns"].shape == (n,)
    assert batch["group"].tolist() == [i // 6 for i, r in enumerate(together) for _ in r.decisions]
    first = episode_rewards(together[0], cfg)
    assert batch["returns"][0].item() == pytest.approx(first.sum())
    assert batch["traj_return"][0].item() == pytest.approx(first.sum())


def test_gain_over_last_returns_final_minus_first_iou_and_a_bad_choice_is_refused(
        tiny_dataset, tiny_localizer, sft_run, tmp_path):
    loc, tok, _ = load_trained_localizer(tiny_localizer)
    ds = GeoDataset(tiny_dataset, "train")
    eset = episode_set(ds, tok, ds.episodes[:3], "random", 0)
    records = rollout(loc, FeatureCache(loc, ds, "cpu"), eset, [0, 1, 2], load_trained_policy(sft_run)[0], 6,
                      seed=0, iteration=5)
    cfg = RewardConfig(lam=0.05, gain_over="last", delta_rho=False)
    batch = decision_batch(records, 6, cfg, None, "cpu")
    row, checked = 0, 0
    for r in records:
        if len(r.views) > 1:  # the first decision's return: what the views changed, minus their cost
            assert batch["returns"][row].item() == pytest.approx(r.ious[-1] - r.ious[0] - 0.05 * (len(r.views) - 1))
            checked += 1
        row += len(r.decisions)
    assert checked > 0
    bad = dataclasses.replace(preset("tiny"), sft=str(sft_run), localizer=str(tiny_localizer), data=str(tiny_dataset),
                              out=str(tmp_path / "g"), gain_over="mean")
    with pytest.raises(UserError, match="--gain-over"):
        train_grpo(bad, progress=False)
    assert not (tmp_path / "g").exists()


def test_batch_advantage_scale_trains_another_policy_under_its_own_key(tiny_dataset, tiny_localizer, sft_run,
                                                                      tmp_path):
    base = dataclasses.replace(preset("tiny"), sft=str(sft_run), localizer=str(tiny_localizer), data=str(tiny_dataset))
    runs = {}
    for scale in ("group", "batch"):
        cfg = dataclasses.replace(base, out=str(tmp_path / scale), advantage_scale=scale)
        train_grpo(cfg, progress=False)
        assert all(math.isfinite(r["losses/loss"]) for r in _log(cfg.out))
        runs[scale] = (json.loads((Path(cfg.out) / "run.json").read_text()), load_trained_policy(cfg.out)[0])
    assert "advantage_scale" not in runs["group"][0]["settings"]  # SPEC's default keeps earlier runs' keys
    assert runs["batch"][0]["settings"]["advantage_scale"] == "batch"
    assert runs["batch"][0]["key"] != runs["group"][0]["key"]
    assert any(not torch.equal(a, b) for a, b in zip(runs["group"][1].state_dict().values(),
                                                       runs["batch"][1].state_dict().values(), strict=True))
    with pytest.raises(UserError, match="--advantage-scale"):
        train_grpo(dataclasses.replace(base, out=str(tmp_path / "bad"), advantage_scale="prompt"), progress=False)
    assert not (tmp_path / "bad").exists()


def test_keep_sft_lets_the_sft_policy_win_the_selection_under_its_own_key(tiny_dataset, tiny_localizer, sft_run,
                                                                           tmp_path):
    # lr 0: every checkpoint is the SFT policy, so each val return ties with step 0's and the tie
    # goes to the earlier entry, the SFT policy itself
    base = dataclasses.replace(preset("tiny"), sft=str(sft_run), localizer=str(tiny_localizer), data=str(tiny_dataset),
                               lr=0.0)
    kept = dataclasses.replace(base, out=str(tmp_path / "kept"), keep_sft=True)
    train_grpo(kept, progress=False)
    m = json.loads((tmp_path / "kept" / "metrics.json").read_text())
    assert [h["step"] for h in m["history"]] == [0, 2, 4]
    assert {k: v for k, v in m["history"][0].items() if k != "step"} == m["sft_val"]
    assert m["selected_step"] == 0
    best, _ = load_trained_policy(tmp_path / "kept")
    sft, _ = load_trained_policy(sft_run)
    assert all(torch.equal(a, b) for a, b in zip(best.state_dict().values(), sft.state_dict().values(), strict=True))
    plain = dataclasses.replace(base, out=str(tmp_path / "plain"))
    train_grpo(plain, progress=False)
    assert json.loads((tmp_path / "plain" / "metrics.json").read_text())["selected_step"] == 2  # not a candidate
    keys = [json.loads((tmp_path / r / "run.json").read_text()) for r in ("kept", "plain")]
    assert keys[0]["settings"]["keep_sft"] is True and "keep_sft" not in keys[1]["settings"]
    assert keys[0]["key"] != keys[1]["key"]


def test_selection_with_the_sft_policy_as_step_0():
    sft = {"step": 0, "miou": 0.622, "avg_views": 2.0}
    worse = [{"step": 10, "miou": 0.615, "avg_views": 1.7}, {"step": 20, "miou": 0.610, "avg_views": 1.3}]
    assert select_entry([sft, *worse], sft_views=2.0, lam=0.01)["step"] == 0  # 0.612 against 0.608 / 0.607
    better = [{"step": 10, "miou": 0.620, "avg_views": 1.5}]  # 0.615
    assert select_entry([sft, *better], sft_views=2.0, lam=0.01)["step"] == 10


def test_selection_keeps_views_at_most_the_sft_policys():
    history = [{"step": 10, "miou": 0.40, "avg_views": 2.2}, {"step": 20, "miou": 0.38, "avg_views": 1.6},
               {"step": 30, "miou": 0.37, "avg_views": 1.4}]
    assert select_entry(history, sft_views=1.8)["step"] == 20
    assert select_entry(history, sft_views=1.0)["step"] == 30  # none qualifies: fewest views


def test_selection_charges_the_runs_view_cost():
    history = [{"step": 10, "miou": 0.624, "avg_views": 1.73}, {"step": 60, "miou": 0.620, "avg_views": 1.17}]
    assert select_entry(history, sft_views=2.0, lam=0.0)["step"] == 10  # the best mIoU
    # 0.624 - 0.01 * 0.73 = 0.6167 against 0.620 - 0.01 * 0.17 = 0.6183
    assert select_entry(history, sft_views=2.0, lam=0.01)["step"] == 60
    assert select_entry(history, sft_views=2.0, lam=0.01)["miou"] == 0.620  # the entry itself, not its score
    moved = [{**h, "avg_flown_deg": d} for h, d in zip(history, (10.0, 40.0), strict=True)]
    assert select_entry(moved, sft_views=2.0, lam=0.01, lam_move=1e-4)["step"] == 10  # 0.6157 against 0.6143


@pytest.mark.skipif(not Path(TORCHRUN).exists(), reason="torchrun not installed")
def test_two_process_gloo_run(tiny_dataset, tiny_localizer, sft_run, tmp_path, master_port):
    out = tmp_path / "ddp"
    proc = subprocess.run(
        [TORCHRUN, "--nproc_per_node=2", f"--master_port={master_port}", "-m", "activegeo.cli.main", "train", "grpo",
         "--sft", str(sft_run), "--localizer", str(tiny_localizer), "--data", str(tiny_dataset),
         "--out", str(out), "--preset", "tiny", "--no-progress"],
        capture_output=True, text=True, timeout=240, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert latest_checkpoint(out)[1] == {"step": 2, "dir": "ckpt-0000002", "done": True}
    assert json.loads((out / "run.json").read_text())["world_size"] == 2
    rows = _log(out)
    assert len(rows) == 2 and all(math.isfinite(r["charts/reward_mean"]) for r in rows)
    sft_val = json.loads((out / "metrics.json").read_text())["sft_val"]
    assert f"(the SFT policy: {sft_val['miou']:.4f}, {sft_val['avg_views']:.3f})" in proc.stdout

"""Oracle trajectories on the tiny preset: what is stored agrees with the engine and the
oracle rule, the summary with the stored IoUs, and reruns resume or do nothing."""

import dataclasses
import json
import shutil

import pytest
import torch

import activegeo.train.oracle as oracle_mod
from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.policy.policy import ActionPolicy
from activegeo.rollout.engine import run_episodes
from activegeo.rollout.policies import LearnedPolicy, OraclePolicy
from activegeo.train.oracle import (
    OracleConfig,
    episode_prompt_specs,
    episode_set,
    load_trajectories,
    run_oracle,
    select_episodes,
)
from activegeo.utils.errors import UserError


def _cfg(data, loc, out, **kw):
    return OracleConfig(localizer=str(loc), data=str(data), out=str(out), **{"chunk": 32, **kw})


def test_trajectories_follow_the_records_and_the_oracle_rule(oracle_run, tiny_dataset, tiny_localizer):
    traj = load_trajectories(oracle_run)
    t, meta = traj.tensors, traj.meta
    E = len(t["episode_id"])
    assert E == meta["episodes"] == len(GeoDataset(tiny_dataset, "train").episodes)
    assert traj.num_decisions == meta["decisions"] == t["state"].shape[0]
    # every decision is the next view taken, and Stop exactly when the oracle stopped
    for i in range(E):
        n = int(t["num_views"][i])
        acts = t["action"][t["decision_episode"] == i].tolist()
        stopped = int(t["stop_reason"][i]) == 0
        assert acts == t["views"][i, 1:n].tolist() + ([0] if stopped else [])
        ious = t["ious"][i, :n]
        assert torch.isnan(t["ious"][i, n:]).all()
        # each Continue was taken below the stop IoU for a lookahead gain above 0.015, and the
        # lookahead IoU is the IoU the episode then got (up to batching noise)
        assert (ious[:-1] <= 0.70 + 1e-6).all()
        assert (ious[1:] - ious[:-1] > 0.015 - 1e-5).all()
    # the first chunk's episodes reproduce through the engine directly
    loc, tok, _ = load_trained_localizer(tiny_localizer)
    ds = GeoDataset(tiny_dataset, "train")
    eset = episode_set(ds, tok, ds.episodes[:5], "random", 0)
    records = run_episodes(loc, FeatureCache(loc, ds, "cpu"), eset.specs, eset.prompt, OraclePolicy(),
                           eset.sat_px)
    for i, rec in enumerate(records):
        assert rec.views == t["views"][i, : rec.num_views].tolist()
    assert meta["prompts"][:5] == eset.subsets


def test_trajectories_carry_the_gain_of_every_view_the_oracle_scored(oracle_run):
    t = load_trajectories(oracle_run).tensors
    gain, act = t["view_gain"], t["action"]
    assert gain.shape == t["observed"].shape and gain.dtype == torch.float32
    scored = ~torch.isnan(gain)
    # only unseen, available views are scored; and a row either scores them all or none
    assert not (scored & (t["observed"] | ~t["available"])).any()
    rows = scored.any(1)
    assert (scored[rows] == (t["available"] & ~t["observed"])[rows]).all()
    # a Continue goes to the best-scored view, above the oracle's 0.015
    cont = act > 0
    assert rows[cont].all()
    best_gain, best = torch.nan_to_num(gain, nan=float("-inf")).max(1)
    assert (best[cont] + 1 == act[cont]).all() and (best_gain[cont] > 0.015).all()
    # scored rows that stop found no view above the threshold
    assert (best_gain[rows & ~cont] <= 0.015).all()


def test_summary_matches_the_stored_ious(oracle_run):
    traj = load_trajectories(oracle_run)
    t = traj.tensors
    n = t["num_views"]
    final = torch.stack([t["ious"][i, n[i] - 1] for i in range(len(n))])
    s = json.loads((oracle_run / "metrics.json").read_text())
    assert 0.0 <= s["improved_share"] <= 1.0
    assert s["improved_share"] == pytest.approx(float((final > t["ious"][:, 0]).double().mean()))
    assert s["avg_views"] == pytest.approx(float(n.double().mean()))
    assert s["final_miou"] == pytest.approx(float(final.mean())) == pytest.approx(s["miou"])
    assert {"split", "prompt", "policy", "episodes", "miou", "acc25", "acc50", "avg_views"} <= set(s)
    assert s["policy"] == "oracle" and s == {**s, **traj.meta["summary"]}


def test_killed_run_resumes_to_the_same_trajectories_and_rerun_is_a_noop(
        oracle_run, tiny_dataset, tiny_localizer, tmp_path, monkeypatch):
    real = oracle_mod.run_episodes
    calls = []

    def die_on_second_chunk(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(oracle_mod, "run_episodes", die_on_second_chunk)
    out = tmp_path / "o"
    with pytest.raises(KeyboardInterrupt):
        run_oracle(_cfg(tiny_dataset, tiny_localizer, out), progress=False)
    assert [p.name for p in (out / "chunks").iterdir()] == ["chunk-00000.safetensors"]
    run_oracle(_cfg(tiny_dataset, tiny_localizer, out), progress=False)  # the missing chunks only
    n_chunks = -(-len(GeoDataset(tiny_dataset, "train").episodes) // 32)
    assert n_chunks >= 2 and len(calls) == 1 + n_chunks and not (out / "chunks").exists()
    a, b = load_trajectories(oracle_run).tensors, load_trajectories(out).tensors
    assert a.keys() == b.keys()
    for k in a:  # NaN pads compare equal
        assert torch.equal(a[k], b[k]) or torch.allclose(a[k], b[k], rtol=0, atol=0, equal_nan=True), k
    run_oracle(_cfg(tiny_dataset, tiny_localizer, out), progress=False)
    assert len(calls) == 1 + n_chunks  # finished: nothing ran
    with pytest.raises(UserError, match="other settings"):
        run_oracle(_cfg(tiny_dataset, tiny_localizer, out, min_gain=0.03), progress=False)


def test_episode_prompts_are_fixed_non_empty_and_bounded_by_whole_scenes(tiny_dataset):
    ds = GeoDataset(tiny_dataset, "train")
    specs = episode_prompt_specs(ds.episodes, "random", 0)
    assert specs == episode_prompt_specs(ds.episodes[::-1], "random", 0)[::-1]  # per episode, not position
    assert len(set(specs)) > 2 and all(s for s in specs)
    assert all(s != "L" or e.text for s, e in zip(specs, ds.episodes, strict=True))
    assert episode_prompt_specs(ds.episodes[:2], "L+P", 0) == ["P+L", "P+L"]
    picked = select_episodes(ds, 20, seed=1)
    assert len(picked) == 20 and picked == sorted(picked, key=ds.episodes.index)
    scenes = {e.scene for e in picked}
    full = [e.scene for e in ds.episodes if e.scene in scenes]
    assert len(full) - len(picked) < max(full.count(s) for s in scenes)  # only the last scene is cut


@pytest.fixture(scope="module")
def flying_policy_run(sft_run, tmp_path_factory):
    """The tiny SFT run with its stop head forced off: it flies to the observation limit."""
    run = tmp_path_factory.mktemp("flying") / "sft"
    shutil.copytree(sft_run, run)
    policy, _ = load_trained_policy(run)
    with torch.no_grad():
        policy.stop_head.bias.fill_(-1e3)
    policy.save(run / "best")
    return run


def test_a_policys_visited_states_carry_the_gain_of_every_unseen_view(
        flying_policy_run, tiny_dataset, tiny_localizer, tmp_path):
    out = tmp_path / "visited"
    summary = run_oracle(_cfg(tiny_dataset, tiny_localizer, out, policy=str(flying_policy_run), max_episodes=12),
                         progress=False)
    traj = load_trajectories(out)
    t = traj.tensors
    assert summary["avg_views"] == 7.0 and summary["stop_share"] == 0.0  # the policy's steps, not the oracle's
    assert json.loads((out / "metrics.json").read_text())["policy"] == str(flying_policy_run)
    # the episodes are the policy's greedy ones through the engine
    loc, tok, _ = load_trained_localizer(tiny_localizer)
    ds = GeoDataset(tiny_dataset, "train")
    eset = episode_set(ds, tok, select_episodes(ds, 12, 0), "random", 0)
    policy, _ = load_trained_policy(flying_policy_run)
    records = run_episodes(loc, FeatureCache(loc, ds, "cpu"), eset.specs, eset.prompt, LearnedPolicy(policy),
                           eset.sat_px)
    assert [r.views for r in records] == [t["views"][i, :r.num_views].tolist() for i, r in enumerate(records)]
    # every unseen available view is scored at every decision
    assert torch.equal(~torch.isnan(t["view_gain"]), t["available"] & ~t["observed"])
    # the gain of the view taken is what the episode's IoU then did
    ep, step, act = t["decision_episode"], t["step"], t["action"]
    taken = t["view_gain"][torch.arange(len(act)), act - 1].double()
    moved = t["ious"][ep, step] - t["ious"][ep, step - 1]
    assert torch.allclose(taken, moved, atol=1e-4)


def test_a_policy_of_another_model_is_refused(sft_run, tiny_dataset, tiny_localizer, tmp_path):
    run = tmp_path / "other"
    shutil.copytree(sft_run, run)
    policy, _ = load_trained_policy(run)
    ActionPolicy(dataclasses.replace(policy.cfg, state_dim=policy.cfg.state_dim + 1)).save(run / "best")
    with pytest.raises(UserError, match="state features"):
        run_oracle(_cfg(tiny_dataset, tiny_localizer, tmp_path / "v", policy=str(run)), progress=False)


def test_the_command_labels_a_policys_flights_and_refuses_a_missing_policy(
        flying_policy_run, tiny_dataset, tiny_localizer, tmp_path, capsys):
    from activegeo.cli.main import main

    base = ["train", "oracle", "--preset", "tiny", "--localizer", str(tiny_localizer), "--data", str(tiny_dataset),
            "--max-episodes", "8", "--no-progress"]
    out = tmp_path / "cli"
    assert main(base + ["--out", str(out), "--policy", str(flying_policy_run)]) == 0
    assert f"{flying_policy_run} labelled by the oracle: 8 episodes" in capsys.readouterr().out
    assert json.loads((out / "train_config.json").read_text())["policy"] == str(flying_policy_run)
    assert main(base + ["--out", str(tmp_path / "bad"), "--policy", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "bad").exists()

"""The track-head trainer: its pairs, its fit, its run (a localizer with its head) and its refusals."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.geometry.pose_prior import pose_prior_for
from activegeo.models.checkpoint import load_trained_localizer, model_dir
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.reid import point_cell
from activegeo.models.track_head import TrackHead
from activegeo.rollout.policies import FixedKPolicy
from activegeo.train.common import input_identity, run_key
from activegeo.train.oracle import episode_prompt_specs
from activegeo.train.track_head import fit_head, later_view_pairs, preset, top1, train_track_head
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_json
from models.helpers import DUAL_REID, untrained_run


def test_fitting_learns_a_shift_the_match_gets_wrong():
    # the match peaks one column left of the point's cell in every row: the head must learn the shift
    gen = torch.Generator().manual_seed(0)
    truth = torch.randint(0, 16, (600,), generator=gen).view(-1, 1) * 4 + torch.randint(1, 4, (600, 1), generator=gen)
    logits = torch.randn(600, 64, generator=gen)
    logits.scatter_(1, truth - 1, 8.0)
    rows = {"logits": logits, "band": torch.zeros(600, 64), "cell": truth[:, 0]}
    head = TrackHead((8, 8), band_scale=1.0)
    assert top1(head, rows) == (0.0, 0.0)  # untrained: the match's cell
    fitted = fit_head(head, rows, steps=300, batch_size=128, lr=2e-3, weight_decay=1e-4, holdout=0.15,
                      check_every=50, seed=0)
    assert fitted["heldout_top1_match"] == 0.0 and fitted["heldout_top1_head"] > 0.9
    assert fitted["kept_step"] > 0 and fitted["loss_last"] < fitted["loss_first"]
    assert top1(head, rows)[1] > 0.9


def test_later_view_pairs_hold_fixed_k_s_views_and_the_point_s_cell(tiny_dataset, tmp_path):
    loc, tok, _ = load_trained_localizer(untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID))
    ds = GeoDataset(tiny_dataset, "train")
    eps = ds.episodes[:5]
    pairs = later_view_pairs(loc, tok, ds, FeatureCache(loc, ds, "cpu"), pose_prior_for(ds, loc.sat_grid),
                             eps, "P+B+L", "fp32")
    n = loc.view_grid[0] * loc.view_grid[1]
    assert pairs["logits"].shape == pairs["band"].shape == (5, 3, n) and pairs["cell"].shape == (5, 3)
    px = loc.config["uav_px"]
    for i, e in enumerate(eps):
        t = ds.target(e.scene, e.target)
        order = FixedKPolicy(4).view_order(e, ds.available_views(e.scene))
        for s in range(3):
            point = t.points[order[min(s, len(order) - 1)] - 1]
            assert bool(pairs["shown"][i, s]) == (point is not None)
            if point is not None:
                assert pairs["cell"][i, s] == point_cell(point, px, loc.view_grid)


@pytest.fixture(scope="module")
def head_run(tiny_dataset, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("track-head")
    loc_run = untrained_run(tiny_dataset, tmp / "loc", **DUAL_REID)
    cfg = dataclasses.replace(preset("tiny"), localizer=str(loc_run), data=str(tiny_dataset), out=str(tmp / "head"))
    return cfg, train_track_head(cfg, progress=False)


def test_the_run_is_the_localizer_with_a_head_no_worse_on_held_out_pairs(head_run):
    cfg, run = head_run
    loc, _, train_cfg = load_trained_localizer(run)
    plain, _, _ = load_trained_localizer(cfg.localizer)
    assert isinstance(loc.track_head, TrackHead) and train_cfg["localizer"] == cfg.localizer
    for name, value in plain.state_dict().items():  # the localizer itself is unchanged
        assert torch.equal(loc.state_dict()[name], value), name
    m = read_json(run / "metrics.json")
    assert m["pairs"] == m["pairs_fit"] + m["pairs_heldout"] > 0
    # step 0 is the plain match, so the kept weights never score below it on the held-out pairs
    assert m["heldout_top1_head"] >= m["heldout_top1_match"]
    assert m["kept_step"] % cfg.check_every == 0 or m["kept_step"] == cfg.steps
    # the run answers with the same-object mean by default; the multi-view run it reads does not
    assert cfg.answer_overlap == 0.3 and loc.answer_overlap == 0.3 and plain.answer_overlap is None


def test_answer_overlap_0_is_the_latest_decode_and_keeps_the_earlier_runs_key(head_run, tmp_path):
    cfg, run = head_run
    paper = train_track_head(dataclasses.replace(cfg, answer_overlap=0.0, out=str(tmp_path / "last")), progress=False)
    loc, _, _ = load_trained_localizer(paper)
    assert loc.answer_overlap is None
    # the same weights: the rule changes no number the head learns
    assert (read_json(model_dir(paper) / "config.json")["weights_sha256"]
            == read_json(model_dir(run) / "config.json")["weights_sha256"])
    # every stage after it sees two localizers: its results are never reused across the rule
    assert input_identity(run) == input_identity(paper) + "+answer_overlap=0.3"
    assert "answer_overlap" not in run_key(dataclasses.replace(cfg, answer_overlap=0.0))["settings"]
    assert run_key(cfg)["settings"]["answer_overlap"] == 0.3
    with pytest.raises(UserError, match="answer-overlap"):
        train_track_head(dataclasses.replace(cfg, answer_overlap=2.0, out=str(tmp_path / "bad")), progress=False)


def test_the_run_is_deterministic_reused_and_refuses_to_be_overwritten(head_run, tmp_path):
    cfg, run = head_run
    sha = read_json(model_dir(run) / "config.json")["weights_sha256"]
    again = train_track_head(dataclasses.replace(cfg, out=str(tmp_path / "again")), progress=False)
    assert read_json(model_dir(again) / "config.json")["weights_sha256"] == sha
    assert train_track_head(dataclasses.replace(cfg, resume=True), progress=False) == run
    with pytest.raises(UserError, match="--resume"):
        train_track_head(cfg, progress=False)
    with pytest.raises(UserError, match="other settings"):
        train_track_head(dataclasses.replace(cfg, steps=cfg.steps + 1, resume=True), progress=False)


def test_a_localizer_without_re_identification_or_with_a_head_is_refused(head_run, tiny_dataset, tmp_path):
    cfg, run = head_run
    plain = untrained_run(tiny_dataset, tmp_path / "plain")  # the paper's encoder: no re-id match to read
    with pytest.raises(UserError, match="no re-identification"):
        train_track_head(dataclasses.replace(cfg, localizer=str(plain), out=str(tmp_path / "a")), progress=False)
    with pytest.raises(UserError, match="already has a track head"):
        train_track_head(dataclasses.replace(cfg, localizer=str(run), out=str(tmp_path / "b")), progress=False)


def test_the_track_head_benchmark_on_tiny_compares_head_and_match_paired(head_run, tiny_dataset):
    from benchmark_runner import run_benchmark

    _, run = head_run
    out = run_benchmark("track_head.py", "--data", tiny_dataset, "--localizer", run, "--split", "test",
                        "--episodes", 20, "--threads", 1).stdout
    lines = out.strip().splitlines()
    assert "top-1 cell, band-restricted match" in lines[0]
    rows = [line for line in lines if line.startswith("  ")]
    assert len(rows) == 7 and rows[0].split()[:4] == ["1", "views,", "match", "tracks"]
    assert "vs 1 view +0.0000" in rows[0]  # the reference against itself
    assert all("vs match tracks" in r for r in rows[4:])


def test_random_prompts_draw_each_episode_s_subset_as_the_oracle_does(tiny_dataset, tmp_path):
    loc, tok, _ = load_trained_localizer(untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID))
    ds = GeoDataset(tiny_dataset, "train")
    eps, cache, prior = ds.episodes[:6], FeatureCache(loc, ds, "cpu"), pose_prior_for(ds, loc.sat_grid)
    mixed = later_view_pairs(loc, tok, ds, cache, prior, eps, "random", "fp32", seed=3)
    specs = episode_prompt_specs(eps, "random", 3)
    assert len(set(specs)) > 1  # several subsets among six episodes
    for i, (e, spec) in enumerate(zip(eps, specs, strict=True)):
        alone = later_view_pairs(loc, tok, ds, cache, prior, [e], spec, "fp32")
        torch.testing.assert_close(mixed["logits"][i], alone["logits"][0], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(mixed["band"][i], alone["band"][0])


def test_a_bad_prompt_is_refused_before_any_work(head_run, tmp_path):
    cfg, _ = head_run
    with pytest.raises(UserError, match="prompt"):
        train_track_head(dataclasses.replace(cfg, prompt="P+X", out=str(tmp_path / "bad")), progress=False)
    assert not (tmp_path / "bad").exists()


def test_the_command_sets_the_answer_rule_and_says_it(head_run, tmp_path, capsys):
    from activegeo.cli.main import main

    cfg, _ = head_run
    out = tmp_path / "cli"
    assert main(["train", "track-head", "--preset", "tiny", "--localizer", cfg.localizer, "--data", cfg.data,
                 "--out", str(out), "--answer-overlap", "0.5", "--no-progress"]) == 0
    assert "the mean of the decodes on the same object (IoU >= 0.5)" in capsys.readouterr().out
    assert load_trained_localizer(out)[0].answer_overlap == 0.5
    assert main(["train", "track-head", "--preset", "tiny", "--localizer", cfg.localizer, "--data", cfg.data,
                 "--out", str(tmp_path / "bad"), "--answer-overlap", "1.5", "--no-progress"]) == 2
    assert not (tmp_path / "bad" / "latest.json").exists()

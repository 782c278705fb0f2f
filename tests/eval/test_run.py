"""The evaluation runner on tiny data: batched == one-at-a-time, metrics keys, CLI output."""

import json

import pytest
import torch

from activegeo.cli.main import main
from activegeo.data.dataset import GeoDataset
from activegeo.eval.policies import make_policy
from activegeo.eval.run import evaluate, miou_by_step, subsample
from activegeo.geometry import boxes as bx
from activegeo.models.checkpoint import checkpoint_dir, save_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.localizer import build_localizer
from activegeo.models.tokenizer import WordTokenizer
from activegeo.train.common import publish_checkpoint

TINY = {"d": 32, "ffn": 64, "num_queries": 4, "decoder_layers": 1, "cnn_widths": [8, 16, 32],
        "uav_px": 32, "sat_px": 48}


@pytest.fixture(scope="module")
def tiny_model(tiny_dataset):
    torch.manual_seed(0)
    train = GeoDataset(tiny_dataset, "train")
    tok = WordTokenizer.build(t.text for t in train.targets if t.text)
    sizes = {"uav_px": train.load_view(train.scenes[0], 1).shape[1],
             "sat_px": train.load_satellite(train.scenes[0]).shape[1]}
    loc = build_localizer(**{**TINY, **sizes, "vocab_size": tok.vocab_size}).eval()
    return loc, tok


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("name,k", [("fixed-k", "random"), ("oracle", 2), ("random", 2)])
def test_batched_and_one_at_a_time_agree(tiny_dataset, tiny_model, name, k, precision):
    loc, tok = tiny_model
    ds = GeoDataset(tiny_dataset, "test")
    policy, _ = make_policy(name, loc, tok, tiny_dataset, k=k)
    m_batch, r_batch = evaluate(loc, tok, ds, policy, "P+B+L", batch_size=64, max_episodes=40,
                                precision=precision)
    m_one, r_one = evaluate(loc, tok, ds, policy, "P+B+L", batch_size=1, max_episodes=40,
                            precision=precision)
    same = sum(a.views == b.views for a, b in zip(r_batch, r_one, strict=True))
    assert same / len(r_batch) >= 0.999
    for key in ("miou", "acc25", "acc50", "avg_views"):
        assert m_batch[key] == pytest.approx(m_one[key], abs=1e-3)


def test_fixed_k_takes_k_views_and_oracle_beats_passive(tiny_dataset, tiny_model):
    loc, tok = tiny_model
    ds = GeoDataset(tiny_dataset, "test")
    for k in (1, 3):
        policy, desc = make_policy("fixed-k", k=k)
        m, recs = evaluate(loc, tok, ds, policy, "P+B", max_episodes=30)
        assert desc["policy"] == f"fixed-{k}"
        assert all(r.num_views == k for r in recs)
        assert all(len(set(r.views)) == k for r in recs)
        assert (m["avg_flown_deg"] > 0) == (k > 1)
    passive, _ = evaluate(loc, tok, ds, make_policy("passive")[0], "P+B", max_episodes=30)
    oracle, recs = evaluate(loc, tok, ds, make_policy("oracle")[0], "P+B", max_episodes=30)
    assert oracle["miou"] >= passive["miou"]
    assert all(r.num_views <= 7 for r in recs)


def test_a_given_cache_is_filled_and_reused_even_when_empty(tiny_dataset, tiny_model):
    loc, tok = tiny_model
    ds = GeoDataset(tiny_dataset, "test")
    cache = FeatureCache(loc, ds, "cpu")
    policy, _ = make_policy("passive")
    evaluate(loc, tok, ds, policy, "P+B+L", cache=cache, max_episodes=10)
    assert len(cache) > 0  # the caller's (empty) cache was used, not a private one
    filled = len(cache)
    evaluate(loc, tok, ds, policy, "P+B+L", cache=cache, max_episodes=10)
    assert len(cache) == filled


def test_miou_by_step_and_subsample():
    class R:
        def __init__(self, ious):
            self.ious = ious

    assert miou_by_step([R([0.2, 0.4]), R([0.4])], max_steps=3) == [pytest.approx(0.3), 0.4, None]
    eps = list(range(100))
    sub = subsample(eps, 10, seed=1)
    assert len(sub) == 10 and sub == sorted(sub) and sub == subsample(eps, 10, seed=1)


def test_eval_cli_writes_metrics_and_episodes(tiny_dataset, tiny_model, tmp_path, capsys):
    loc, tok = tiny_model
    run = tmp_path / "loc"
    save_localizer(checkpoint_dir(run, 1), loc, tok)
    publish_checkpoint(run, 1, done=True)
    out = tmp_path / "eval"
    rc = main(["eval", "--localizer", str(run), "--data", str(tiny_dataset), "--split", "zeroshot",
               "--prompt", "P+B", "--policy", "fixed-k", "--k", "2", "--out", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("split", "prompt", "policy", "episodes", "miou", "acc25", "acc50", "avg_views"):
        assert key in m
    assert m["split"] == "zeroshot" and m["policy"] == "fixed-2" and m["avg_views"] == 2.0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == m["episodes"]
    # each line stands alone: target, ground-truth box and prompt parts recompute its IoU
    ds = GeoDataset(tiny_dataset, "zeroshot")
    for line, ep in zip(lines, ds.episodes, strict=True):
        row = json.loads(line)
        assert (row["episode"], row["scene"], row["target"]) == (ep.episode, ep.scene, ep.target)
        assert row["gt_box"] == ds.target(ep.scene, ep.target).sat_box.tolist()
        assert row["prompt"] == "P+B" and len(row["views"]) == 2
        iou = float(bx.iou(torch.tensor([row["final_box"]]), torch.tensor([row["gt_box"]]))[0])
        assert row["final_iou"] == pytest.approx(iou, abs=1e-6)
    assert "fixed-2 on zeroshot" in capsys.readouterr().out
    # text is not part of zero-shot episodes: a text-only prompt is a clear error
    rc = main(["eval", "--localizer", str(run), "--data", str(tiny_dataset), "--split", "zeroshot",
               "--prompt", "L", "--out", str(tmp_path / "bad")])
    assert rc == 2
    assert not (tmp_path / "bad" / "metrics.json").exists()


def test_best_order_is_chosen_on_train_episodes_run_like_the_evaluation(tiny_dataset, tiny_model):
    """The order's train curve starts at what the evaluation itself scores on those train
    episodes at one view, with the same pose prior (it once ran them without it)."""
    from activegeo.eval.policies import BEST_ORDER_TRAIN_EPISODES
    from activegeo.rollout.policies import PassivePolicy

    loc, tok = tiny_model
    train = GeoDataset(tiny_dataset, "train")
    eps = subsample(train.episodes, BEST_ORDER_TRAIN_EPISODES)
    first, passive = {}, {}
    for prior in (False, True):
        _, desc = make_policy("best-order", loc, tok, tiny_dataset, prompt="P+B", pose_prior=prior,
                              precision="fp32")
        first[prior] = desc["train_miou_by_views"][0]
        passive[prior] = evaluate(loc, tok, train, PassivePolicy(), "P+B", episodes=eps, pose_prior=prior,
                                  precision="fp32")[0]["miou"]
    # equal up to fp32 batch effects (other batch compositions), far apart across the prior
    tol = 1e-5
    assert first[True] == pytest.approx(passive[True], abs=tol)
    assert first[False] == pytest.approx(passive[False], abs=tol)
    assert abs(passive[True] - passive[False]) > 10 * tol

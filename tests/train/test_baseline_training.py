"""Passive baselines through the same trainer, checkpoints and evaluation as MoPT (issue 6)."""

import dataclasses
import json

import pytest

from activegeo.cli.main import main
from activegeo.cli.train import parse_model_settings
from activegeo.data.dataset import GeoDataset
from activegeo.eval.policies import make_policy
from activegeo.eval.run import evaluate
from activegeo.models.baselines import DetGeoStyle, ReCOTStyle
from activegeo.models.checkpoint import load_trained_localizer
from activegeo.models.registry import merge_settings
from activegeo.train.localizer import preset, train_localizer
from activegeo.utils.errors import UserError


def _train(data, out, arch, steps=30):
    base = preset("tiny", "single")
    cfg = dataclasses.replace(base, data=str(data), out=str(out), steps=steps, log_every=5, checkpoint_every=steps,
                              model=merge_settings(base.model, {"architecture": arch}))
    return train_localizer(cfg, progress=False)


@pytest.fixture(scope="module")
def detgeo_run(tiny_dataset, tmp_path_factory):
    return _train(tiny_dataset, tmp_path_factory.mktemp("runs") / "detgeo", "detgeo")


def test_model_flag_names_an_architecture_beside_settings():
    assert parse_model_settings(["detgeo", "d=32"]) == {"architecture": "detgeo", "d": 32}
    with pytest.raises(UserError, match="architecture"):
        parse_model_settings(["notamodel"])
    # the tiny schedule's MoPT-only sizes drop for a baseline, shared ones carry over
    merged = merge_settings({"d": 32, "num_queries": 4, "cnn_widths": [8, 16, 32]}, {"architecture": "detgeo"})
    assert merged == {"d": 32, "cnn_widths": [8, 16, 32], "architecture": "detgeo"}


def test_detgeo_trains_saves_and_loads_with_fitted_anchors(detgeo_run, tiny_dataset):
    rows = [json.loads(line) for line in (detgeo_run / "log.jsonl").read_text().splitlines()]
    assert {"losses/conf", "losses/xy", "losses/wh", "losses/loss"} <= set(rows[0])
    assert rows[-1]["losses/loss"] < rows[0]["losses/loss"]
    loc, _, cfg = load_trained_localizer(detgeo_run)
    assert isinstance(loc, DetGeoStyle) and cfg["model"]["architecture"] == "detgeo"
    # anchors were fitted to the training boxes, not the defaults
    train = GeoDataset(tiny_dataset, "train")
    side = train.load_satellite(train.scenes[0]).shape[1]
    widths = sorted((t.sat_box[2] - t.sat_box[0]) / side for t in train.targets)
    anchors = loc.config["anchors"]
    assert len(anchors) == 9
    assert min(a[0] for a in anchors) >= widths[0] - 1e-6 and max(a[0] for a in anchors) <= widths[-1] + 1e-6


def test_baseline_evaluates_passively_with_a_point_only(detgeo_run, tiny_dataset):
    loc, tok, _ = load_trained_localizer(detgeo_run)
    ds = GeoDataset(tiny_dataset, "test")
    policy, _ = make_policy("passive")
    metrics, records = evaluate(loc, tok, ds, policy, "P", max_episodes=20)
    assert metrics["episodes"] == 20 and metrics["avg_views"] == 1.0
    assert all(r.num_views == 1 and len(r.final_box) == 4 for r in records)
    with pytest.raises(UserError, match="point prompt only"):
        evaluate(loc, tok, ds, policy, "P+B", max_episodes=5)
    fixed, _ = make_policy("fixed-k", k=2)
    with pytest.raises(UserError, match="single-view baseline"):
        evaluate(loc, tok, ds, fixed, "P", max_episodes=5)


def test_multiview_stage_refuses_a_baseline_init(detgeo_run, tiny_dataset, tmp_path):
    cfg = dataclasses.replace(preset("tiny", "multiview"), data=str(tiny_dataset), out=str(tmp_path / "mv"), stage="multiview",
                               init=str(detgeo_run))
    with pytest.raises(UserError, match="single-view 'detgeo' baseline"):
        train_localizer(cfg, progress=False)


def test_cli_trains_recot_and_evaluates_it(tiny_dataset, tmp_path, capsys):
    run, out = tmp_path / "recot", tmp_path / "eval"
    assert main(["train", "localizer", "--data", str(tiny_dataset), "--out", str(run), "--preset", "tiny",
                 "--model", "recot", "--steps", "6", "--no-progress"]) == 0
    assert isinstance(load_trained_localizer(run)[0], ReCOTStyle)
    assert main(["eval", "--localizer", str(run), "--data", str(tiny_dataset), "--split", "test",
                 "--policy", "passive", "--prompt", "P", "--max-episodes", "10", "--out", str(out)]) == 0
    assert json.loads((out / "metrics.json").read_text())["episodes"] == 10
    assert main(["eval", "--localizer", str(run), "--data", str(tiny_dataset), "--split", "test",
                 "--policy", "passive", "--prompt", "P+L", "--out", str(tmp_path / "bad")]) == 2
    assert "point prompt only" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "metrics.json").exists()

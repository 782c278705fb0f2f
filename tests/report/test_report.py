"""``activegeo report`` on a hand-made run folder over the tiny dataset (no training)."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from activegeo.cli.main import main
from activegeo.data.dataset import Episode, GeoDataset
from activegeo.eval.metrics import degrees_flown, summarize, view_histograms
from activegeo.eval.run import miou_by_step
from activegeo.geometry.boxes import iou
from activegeo.report.figures import ACCURACY_SIZE, HISTOGRAM_SIZE, IOU_STEP_SIZE
from activegeo.report.gallery import GalleryItem, select, strip_size
from activegeo.report.html import write_report
from activegeo.utils.errors import UserError

EPISODES = 10
# name -> (split, prompt, policy, lam, max views, how fast the box converges)
FAKE_EVALS = {
    "passive-test": ("test", "P+B+L", "passive", None, 1, 0.0),
    "fixed2-test": ("test", "P+B+L", "fixed-2", None, 2, 0.3),
    "oracle-test": ("test", "P+B+L", "oracle", None, 4, 0.6),
    "grpo-lam0": ("test", "P+B+L", "runs/grpo-lam0", 0.0, 5, 0.5),
    "grpo-lam0.01": ("test", "P+B+L", "runs/grpo-lam0.01", 0.01, 3, 0.5),
    "grpo-lam0.1": ("test", "P+B+L", "runs/grpo-lam0.1", 0.1, 1, 0.5),
    "passive-zs": ("zeroshot", "P+B", "passive", None, 1, 0.0),
}


def _episode_row(ds: GeoDataset, ep, rng: np.random.Generator, max_views: int, speed: float) -> dict:
    """One episodes.jsonl row: random extra views; the box starts off the target by a random
    shift and moves towards it by ``speed`` of the remaining error per step."""
    gt = ds.target(ep.scene, ep.target).sat_box
    n = int(rng.integers(1, max_views + 1))
    others = [v for v in range(1, ds.num_views + 1) if v != ep.initial_view]
    views = [ep.initial_view] + [int(v) for v in rng.choice(others, n - 1, replace=False)]
    shift = rng.uniform(-12, 12, 2) if ep.episode % 3 else rng.uniform(14, 20, 2)  # every 3rd far off
    boxes = []
    for _ in views:
        boxes.append([float(v) for v in gt + np.tile(shift, 2)])
        shift = shift * (1 - speed)
    ious = [float(iou(np.asarray(b), gt)) for b in boxes]
    return {"episode": ep.episode, "scene": ep.scene, "views": views, "boxes": boxes, "ious": ious,
            "scores": [0.5] * n, "rhos": [0.1] * n, "stop_reason": "policy", "final_box": boxes[-1],
            "num_views": n, "final_iou": ious[-1], "actions": views[1:] + [0]}


def make_fake_run(data_root: Path, run_dir: Path) -> dict[str, dict]:
    """RUN_DIR/data (a copy of ``data_root``) + RUN_DIR/eval/<name>/ for every FAKE_EVALS entry,
    metrics computed by the real metric functions -> {name: metrics}."""
    shutil.copytree(data_root, run_dir / "data")
    rng = np.random.default_rng(0)
    out = {}
    for name, (split, prompt, policy, lam, max_views, speed) in FAKE_EVALS.items():
        ds = GeoDataset(run_dir / "data", split)
        rows = [_episode_row(ds, ep, rng, max_views, speed) for ep in ds.episodes[:EPISODES]]
        metrics = summarize([r["final_iou"] for r in rows], [r["num_views"] for r in rows])
        metrics.update(
            split=split, prompt=prompt, policy=policy,
            miou_by_step=miou_by_step([SimpleNamespace(ious=r["ious"]) for r in rows]),
            view_histograms={str(k): v for k, v in
                             view_histograms([r["views"] for r in rows], ds.num_views).items()},
            stop_reasons={"policy": len(rows)},
            avg_flown_deg=float(degrees_flown([r["views"] for r in rows], ds.grid.angle_between_deg()).mean()),
            config={"split": split, "prompt": prompt, "data": str(run_dir / "data"), "policy": policy})
        if lam is not None:
            metrics.update(lam=lam, learned=True, label=f"GRPO λ={lam:g}")
        folder = run_dir / "eval" / name
        folder.mkdir(parents=True)
        (folder / "metrics.json").write_text(json.dumps(metrics))
        (folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        out[name] = {**metrics, "rows": rows}
    return out


@pytest.fixture(scope="module")
def report(tiny_dataset, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    evals = make_fake_run(tiny_dataset, run_dir)
    index = write_report(run_dir, max_gallery=3)
    best = max((n for n, m in evals.items() if "lam" in m), key=lambda n: evals[n]["miou"])
    return SimpleNamespace(run_dir=run_dir, evals=evals, index=index, html=index.read_text(),
                           best_learned=best)


def _png_size(data: bytes) -> tuple[int, int]:
    with Image.open(io.BytesIO(data)) as im:
        im.load()
        return im.size


def test_every_png_is_embedded_byte_for_byte(report):
    assert report.index == report.run_dir / "report" / "index.html"
    embedded = dict(re.findall(r'src="data:image/png;base64,([^"]+)" alt="[^"]*" data-file="([^"]+)"',
                               report.html))
    files = {p.name: p for p in report.index.parent.glob("*.png")}
    embedded = {name: data for data, name in embedded.items()}
    assert set(embedded) == set(files)
    for name, data in embedded.items():
        assert base64.b64decode(data) == files[name].read_bytes(), name
    assert "http://" not in report.html and "https://" not in report.html  # renders offline


def test_table_has_one_row_per_evaluation_with_its_numbers(report):
    rows = dict(re.findall(r"<tr class='eval [a-z]+' data-eval='([^']+)'>(.*?)</tr>", report.html))
    assert set(rows) == set(FAKE_EVALS)
    for name, m in report.evals.items():
        cells = re.findall(r"<td[^>]*>(.*?)</td>", rows[name])
        assert cells[1].replace("<b>", "").replace("</b>", "") == f"{m['miou']:.3f} ± {m['miou_se']:.3f}"
        assert cells[2:7] == [f"{m['acc25']:.3f}", f"{m['acc50']:.3f}", f"{m['avg_views']:.2f}",
                              f"{m['avg_flown_deg']:.0f}", str(len(m["rows"]))]
    # grouped by split/prompt, test before zero-shot; baselines, then GRPO by lambda, then the oracle
    order = re.findall(r"data-eval='([^']+)'", report.html)
    assert order == ["passive-test", "fixed2-test", "grpo-lam0", "grpo-lam0.01", "grpo-lam0.1",
                     "oracle-test", "passive-zs"]
    assert report.html.index("test · P+B+L") < report.html.index("zeroshot · P+B")
    # the best non-oracle mIoU of each group is bold
    # (the zero-shot group has one method: nothing to single out)
    bold = {n for n, r in rows.items() if "<b>" in r}
    tests = [n for n, m in report.evals.items() if m["split"] == "test" and n != "oracle-test"]
    assert bold == {max(tests, key=lambda n: report.evals[n]["miou"])}


def test_figures_have_their_sizes(report):
    out = report.index.parent
    for name in ("accuracy-vs-views-test.png", "accuracy-vs-views-zeroshot.png"):
        assert _png_size((out / name).read_bytes()) == ACCURACY_SIZE
    for name in ("iou-per-step-test-PBL.png", "iou-per-step-zeroshot-PB.png"):
        assert _png_size((out / name).read_bytes()) == IOU_STEP_SIZE
    # view histograms for the learned and oracle policies only (those that took a 2nd view)
    hist = sorted(p.name for p in out.glob("views-*.png"))
    assert hist == ["views-grpo-lam0.png", "views-grpo-lam001.png", "views-oracle-test.png"]
    for name in hist:
        assert _png_size((out / name).read_bytes()) == HISTOGRAM_SIZE


def test_gallery_shows_the_best_learned_policy(report):
    out = report.index.parent
    m = report.evals[report.best_learned]
    rows = {r["episode"]: r for r in m["rows"]}
    ds = GeoDataset(report.run_dir / "data", "test")
    assert len({(e.scene, e.target) for e in ds.episodes[:EPISODES]}) == 1  # so no spreading
    gains = sorted((r["ious"][-1] - r["ious"][0], -e) for e, r in rows.items())
    improved = [-e for g, e in reversed(gains) if g > 0][:3]
    failed = sorted((r["ious"][-1], -len(r["views"]), e) for e, r in rows.items() if r["ious"][-1] < 0.25)[:3]
    assert f"Episodes of <b>{m['label']}</b>" in report.html
    assert sorted(p.name for p in out.glob("improved-*.png")) == sorted(f"improved-ep{e}.png" for e in improved)
    assert sorted(p.name for p in out.glob("failed-*.png")) == sorted(f"failed-ep{e}.png" for *_, e in failed)
    assert failed and improved
    for e in improved:
        size = _png_size((out / f"improved-ep{e}.png").read_bytes())
        assert size == strip_size(len(rows[e]["views"]))


def test_header_names_preset_and_episodes(report):
    assert "SynthGeo preset <b>tiny</b>" in report.html
    zeroshot = len(report.evals["passive-zs"]["rows"])
    assert zeroshot < EPISODES  # the tiny zero-shot split is smaller than the slice
    assert f"test: {EPISODES} episodes, zeroshot: {zeroshot} episodes" in report.html


def _small_run(report, tmp_path: Path, names: list[str]) -> Path:
    """A run folder with a copy of some of the fake evaluations and the same data."""
    run = tmp_path / "run"
    for name in names:
        shutil.copytree(report.run_dir / "eval" / name, run / "eval" / name)
    (run / "data").symlink_to(report.run_dir / "data")
    return run


def test_cli_writes_to_out_and_rejects_a_missing_eval_folder(report, tmp_path, capsys):
    run = _small_run(report, tmp_path, ["passive-zs", report.best_learned])
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "notes.png").write_bytes(b"not ours")
    assert main(["report", str(run), "--out", str(tmp_path / "r"), "--max-gallery", "1"]) == 0
    assert len(list((tmp_path / "r").glob("improved-*.png"))) == 1
    # a rerun without a gallery drops the old strips from the folder, never the user's files
    assert main(["report", str(run), "--out", str(tmp_path / "r"), "--max-gallery", "0"]) == 0
    assert (tmp_path / "r" / "index.html").is_file() and (tmp_path / "r" / "notes.png").is_file()
    assert not list((tmp_path / "r").glob("improved-*.png"))

    assert main(["report", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path / "nowhere" / "eval") in err[0]

    (tmp_path / "empty" / "eval").mkdir(parents=True)
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert "no <name>/metrics.json" in capsys.readouterr().err


def test_an_episode_not_in_the_dataset_names_the_line(report, tmp_path):
    run = _small_run(report, tmp_path, [report.best_learned])
    path = run / "eval" / report.best_learned / "episodes.jsonl"
    lines = path.read_text().splitlines()
    row = json.loads(lines[1])
    row["episode"] = 99999
    lines[1] = json.dumps(row)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(UserError, match=r"episodes\.jsonl:2: episode 99999"):
        write_report(run, max_gallery=1)


def test_baselines_only_give_no_histograms_and_no_gallery(report, tmp_path):
    run = _small_run(report, tmp_path, ["passive-zs", "fixed2-test"])
    html = write_report(run).read_text()
    assert "No learned or oracle policy took a second view." in html
    assert "no gallery" in html
    assert sorted(p.name for p in (run / "report").glob("*.png")) == [
        "accuracy-vs-views-test.png", "accuracy-vs-views-zeroshot.png", "iou-per-step-test-PBL.png", "iou-per-step-zeroshot-PB.png"]


def test_select_spreads_over_targets():
    def item(episode, target, ious):
        return GalleryItem({"ious": ious, "views": list(range(1, len(ious) + 1))},
                           Episode(episode, "s0", target, 1))

    items = [item(0, 0, [0.1, 0.9]), item(1, 0, [0.1, 0.8]), item(2, 1, [0.3, 0.4]),
             item(3, 1, [0.0, 0.1, 0.2]), item(4, 0, [0.2]), item(5, 0, [0.0, 0.1])]
    improved, failed = select(items, 3)
    assert [i.episode.episode for i in improved] == [0, 3, 1]  # target 1 before a 2nd of target 0
    assert [i.episode.episode for i in failed] == [5, 3, 4]  # lowest final IoU, longer first on ties


def test_label_offsets_stack_close_points_and_leave_lone_ones():
    from activegeo.report.figures import label_offsets

    # two points in one column (x 10 px apart) and one far to the right, heights 20 px
    anchors = np.array([[100.0, 105.0], [110.0, 100.0], [400.0, 100.0]])
    offsets = label_offsets(anchors, np.array([20.0, 20.0, 20.0]), pad_px=4.0)
    # the lower point's label starts 4 px above it (104 .. 124); the upper one starts at 124
    np.testing.assert_allclose(offsets, [124.0 - 105.0, 4.0, 4.0])

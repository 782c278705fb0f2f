"""``activegeo data import cvogl`` on fixtures in CVOGL's exact format, then the reader,
``data check``, training and passive evaluation on the result."""

import json
import os

import pytest
import torch
from cvogl_fixture import write_cvogl

from activegeo.cli.main import main
from activegeo.data.dataset import GeoDataset


def _import(src, out, *extra):
    return main(["data", "import", "cvogl", str(src), "--out", str(out), "--uav-px", "32", "--sat-px", "48", *extra])


@pytest.fixture(scope="module")
def cvogl(tmp_path_factory):
    root = tmp_path_factory.mktemp("cvogl")
    src = write_cvogl(root, per_split=10)  # DetGeo's anchors need >= 9 training boxes
    assert _import(src, root / "data") == 0
    return src, root / "data"


def test_import_writes_the_layout_and_data_check_passes(cvogl, capsys):
    src, out = cvogl
    rows = torch.load(src / "CVOGL_DroneAerial_test.pth", weights_only=True)
    ds = GeoDataset(out, "test")
    assert len(ds.episodes) == len(rows) == 10 and ds.num_views == 54
    e, t = ds.episodes[3], ds.target("te000003", 0)
    _, _, _, _, click, bbox, _, cls = rows[3]
    assert e.initial_view == 1 and e.point == pytest.approx([click[0] * 32 / 40, click[1] * 32 / 40])
    assert e.box is None and e.text is None and t.text == ""
    assert t.sat_box.tolist() == pytest.approx([v * 48 / 64 for v in bbox])
    assert ds.available_views("te000003").tolist() == [True] + [False] * 53
    assert ds.load_view("te000003", 1).shape == (32, 32, 3) and ds.load_satellite("te000003").shape == (48, 48, 3)
    # entries 2 and 3 share a satellite: written once, linked
    sat2, sat3 = ds.satellite_path("te000002"), ds.satellite_path("te000003")
    assert os.stat(sat2).st_ino == os.stat(sat3).st_ino
    capsys.readouterr()
    assert main(["data", "check", str(out)]) == 0
    assert capsys.readouterr().out.strip() == "ok: 67 files checked"  # manifest + 3 x (10 x 2 images + 2 jsonl)


def test_svi_panoramas_scale_the_click_per_axis_and_class_names_become_text(tmp_path):
    src = write_cvogl(tmp_path, "CVOGL_SVI", per_split=2, query_wh=(64, 32))
    assert _import(src, tmp_path / "svi", "--text-from-class") == 0
    rows = torch.load(src / "CVOGL_SVI_val.pth", weights_only=True)
    ds = GeoDataset(tmp_path / "svi", "val")
    e = ds.episodes[1]
    assert e.point == pytest.approx([rows[1][4][0] * 32 / 64, rows[1][4][1] * 32 / 32])
    assert e.text == rows[1][7] == ds.target(e.scene, 0).text


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def test_a_pickle_payload_never_runs(tmp_path, capsys):
    src = write_cvogl(tmp_path, per_split=2)
    marker = tmp_path / "pwned"
    torch.save([_Payload(marker)], src / "CVOGL_DroneAerial_val.pth")
    assert _import(src, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "CVOGL_DroneAerial_val.pth: refused to load: it needs posix.mkdir" in err
    assert not marker.exists() and not (tmp_path / "out").exists()
    torch.load(src / "CVOGL_DroneAerial_val.pth", weights_only=False)  # the payload is real:
    assert marker.is_dir()  # an unsafe loader would have run it


@pytest.mark.parametrize("damage,message", [
    (lambda src: torch.save([(0, "a.jpg", "b.jpg", 0, [1, 2])], src / "CVOGL_DroneAerial_test.pth"),
     "CVOGL_DroneAerial_test.pth: entry 0 is not an 8-tuple"),
    (lambda src: torch.save([(0, "../x.jpg", "b.jpg", 0, [1, 2], [0, 0, 5, 5], 0, "c")],
                            src / "CVOGL_DroneAerial_test.pth"), "query image path '../x.jpg' contains '..'"),
    (lambda src: (src / "query" / "train_004.jpg").unlink(), "train_004.jpg: image file is missing"),
    (lambda src: (src / "query" / "val_001.jpg").write_bytes(b"not a jpeg"), "val_001.jpg: corrupt"),
    (lambda src: (src / "CVOGL_DroneAerial_val.pth").write_bytes(b"garbage"), "not a readable torch .pth"),
])
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, damage, message):
    src = write_cvogl(tmp_path, per_split=6)
    damage(src)
    assert _import(src, tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["CVOGL_DroneAerial"]  # no output, no temp folder


def test_baselines_mopt_and_passive_evaluation_run_on_it(cvogl, tmp_path, capsys):
    _, data = cvogl
    for arch in ("detgeo", "mopt"):
        run = tmp_path / arch
        stage = ["--model", arch, "--steps", "4"] if arch != "mopt" else ["--steps", "4"]
        assert main(["train", "localizer", "--data", str(data), "--out", str(run), "--stage", "single",
                     "--preset", "tiny", "--no-progress", *stage]) == 0
        out = tmp_path / f"eval-{arch}"
        assert main(["eval", "--localizer", str(run), "--data", str(data), "--split", "test", "--prompt", "P",
                     "--policy", "passive", "--out", str(out)]) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["episodes"] == 10 and metrics["avg_views"] == 1.0
        row = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
        assert row["views"] == [1] and row["stop_reason"] == "no_views_left" and row["prompt"] == "P"
    # MoPT asked for P+B on point-only data uses the point alone
    assert main(["eval", "--localizer", str(tmp_path / "mopt"), "--data", str(data), "--prompt", "P+B",
                 "--out", str(tmp_path / "pb")]) == 0
    assert json.loads((tmp_path / "pb" / "episodes.jsonl").read_text().splitlines()[0])["prompt"] == "P"

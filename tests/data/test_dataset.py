"""GeoDataset: write -> read round trips and each kind of bad input rejected with its message."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fake_dataset import (
    NUM_VIEWS,
    SAT_PX,
    SCENES,
    UAV_PX,
    read_lines,
    read_manifest,
    target_line,
    write_dataset,
    write_lines,
    write_manifest,
)

from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset
from activegeo.utils.errors import UserError


def test_round_trip_png_with_manifest(tmp_path):
    images = write_dataset(tmp_path)
    ds = GeoDataset(tmp_path, "test")
    assert ds.scenes == list(SCENES)
    assert ds.num_views == NUM_VIEWS and ds.grid.azimuths_per_ring == 18
    assert [(t.scene, t.target) for t in ds.targets] == [(s, k) for s in SCENES for k in range(2)]
    t = ds.target("s00001", 1)
    np.testing.assert_array_equal(t.sat_box, [14.0, 4.0, 22.0, 12.0])
    assert t.sat_box.dtype == np.float64 and t.visibility.shape == (NUM_VIEWS,)
    assert t.views[0].tolist() == [0.5, 0.5, 0.25, 0.25] and t.views[1] is None
    assert t.points[0] == (8.0, 8.0) and t.points[1] is None
    assert (t.shape, t.colour, t.text) == ("tower", "red", "the red tower number 1")
    assert t.lookalike_sat_boxes.shape == (1, 4)
    e = ds.episodes[3]
    assert (e.episode, e.scene, e.target, e.initial_view, e.point) == (3, "s00001", 1, 1, (8.0, 8.0))
    np.testing.assert_array_equal(e.box, [6.0, 6.0, 10.0, 10.0])
    sat = ds.load_satellite("s00000")
    assert sat.dtype == np.uint8 and sat.shape == (SAT_PX, SAT_PX, 3)
    np.testing.assert_array_equal(sat, images[("s00000", 0)])
    np.testing.assert_array_equal(ds.load_view("s00001", 54), images[("s00001", 54)])
    assert ds.available_views("s00000").all()


def test_university1652_jpeg_folder_without_manifest(tmp_path):
    images = write_dataset(tmp_path, ext=".jpeg", manifest=False, unavailable={"s00001": [7, 30]})
    ds = GeoDataset(tmp_path, "test")
    assert ds.manifest is None and ds.scenes == list(SCENES) and ds.num_views == 54
    avail = ds.available_views("s00001")
    assert avail.sum() == 52 and not avail[6] and not avail[29]
    assert ds.available_views("s00000").all()
    view = ds.load_view("s00001", 8)
    assert view.shape == (UAV_PX, UAV_PX, 3) and view.dtype == np.uint8
    # JPEG is lossy: the decoded view is close to, not equal to, the written one
    diff = np.abs(view.astype(int) - images[("s00001", 8)].astype(int)).mean()
    assert diff < 8
    assert ds.view_path("s00001", 8).name == "image-08.jpeg"
    with pytest.raises(UserError, match="view 7 of scene 's00001' is unavailable"):
        ds.load_view("s00001", 7)


def test_declared_unavailable_view_is_masked_not_an_error(tmp_path):
    write_dataset(tmp_path, unavailable={"s00000": [3, 4]})
    ds = GeoDataset(tmp_path, "test")
    avail = ds.available_views("s00000")
    assert avail.tolist() == [v not in (3, 4) for v in range(1, 55)]
    with pytest.raises(UserError, match="unavailable"):
        ds.load_view("s00000", 3)


def test_declared_unavailable_view_masked_even_if_its_file_exists(tmp_path):
    write_dataset(tmp_path)
    m = read_manifest(tmp_path)
    m["splits"]["test"]["unavailable_views"] = {"s00001": [54]}
    write_manifest(tmp_path, m)
    assert not GeoDataset(tmp_path, "test").available_views("s00001")[53]


def test_view_listed_but_missing_is_an_error(tmp_path):
    write_dataset(tmp_path)
    (tmp_path / "test/drone/s00001/image-05.png").unlink()
    with pytest.raises(UserError, match=r"drone/s00001: view file listed but missing: image-05$"):
        GeoDataset(tmp_path, "test")


def test_missing_satellite_is_an_error(tmp_path):
    write_dataset(tmp_path, manifest=False)
    (tmp_path / "test/satellite/s00000/s00000.png").unlink()
    with pytest.raises(UserError, match="satellite image of scene 's00000' is missing"):
        GeoDataset(tmp_path, "test")


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_or_truncated_image_named_on_load(tmp_path, damage):
    write_dataset(tmp_path)
    path = tmp_path / "test/drone/s00000/image-02.png"
    data = path.read_bytes()
    path.write_bytes(b"not an image at all" if damage == "garbage" else data[: len(data) // 2])
    ds = GeoDataset(tmp_path, "test")  # cheap validation does not decode
    with pytest.raises(UserError, match=r"image-02\.png: corrupt or truncated image") as info:
        ds.load_view("s00000", 2)
    assert "\n" not in str(info.value)


def test_wrong_image_size_is_an_error(tmp_path):
    write_dataset(tmp_path)
    from PIL import Image

    Image.new("RGB", (20, 16)).save(tmp_path / "test/drone/s00000/image-09.png")
    with pytest.raises(UserError, match="image-09.png: image is 20x16 px, expected 16x16"):
        GeoDataset(tmp_path, "test").load_view("s00000", 9)


def _edit_target(key, value, line=2):
    def edit(rows):
        rows[line - 1][key] = value
    return edit


BAD_ANNOTATIONS = [
    (_edit_target("sat_box", [20.0, 20.0, 40.0, 40.0]), "annotations.jsonl:2: sat_box .* not a box inside the 32x32"),
    (_edit_target("sat_box", [12.0, 4.0, 4.0, 12.0]), "annotations.jsonl:2: sat_box"),
    (_edit_target("sat_box", [1, 2, 3]), r"annotations.jsonl:2: 'sat_box' must be \[x0, y0, x1, y1\]"),
    (_edit_target("views", [[0.9, 0.5, 0.5, 0.2]] * 54), "annotations.jsonl:2: box of view 1 .* inside the image"),
    (_edit_target("views", [None] * 53), "annotations.jsonl:2: 'views' must be a list of 54"),
    (_edit_target("visibility", [0.5] * 53 + [1.5]), "annotations.jsonl:2: visibility of view 54 outside 0..1"),
    (_edit_target("points", [[99.0, 1.0]] * 54), r"annotations.jsonl:2: point of view 1 .* outside the 16x16 view"),
    (_edit_target("visibility", [float("nan")] * 54), "annotations.jsonl:2: visibility of view 1 outside 0..1"),
    (_edit_target("sat_box", [True, 4, 12, 12]), r"annotations.jsonl:2: 'sat_box' must be \[x0, y0, x1, y1\]"),
    (_edit_target("target", "one"), "annotations.jsonl:2: 'target' must be a non-negative integer"),
    (_edit_target("scene", "s99999"), "annotations.jsonl:2: unknown scene 's99999'"),
    (_edit_target("scene", "../s00000"), "annotations.jsonl:2: scene: path '../s00000' contains '..'"),
    (_edit_target("scene", "/etc"), "annotations.jsonl:2: scene: absolute path '/etc'"),
    (_edit_target("lookalike_sat_boxes", [[0, 0, 99, 99]]), "annotations.jsonl:2: a lookalike_sat_boxes box"),
    (lambda rows: rows[1].pop("points"), "annotations.jsonl:2: missing key 'points'"),
    (lambda rows: rows.append(dict(rows[0])), "annotations.jsonl: duplicate target"),
]


@pytest.mark.parametrize(("edit", "message"), BAD_ANNOTATIONS)
def test_bad_annotation_line_rejected_with_file_and_line(tmp_path, edit, message):
    write_dataset(tmp_path)
    path = tmp_path / "test/annotations.jsonl"
    rows = read_lines(path)
    edit(rows)
    write_lines(path, rows)
    with pytest.raises(UserError, match=message) as info:
        GeoDataset(tmp_path, "test")
    assert str(path) in str(info.value)


BAD_EPISODES = [
    (_edit_target("target", 7, line=3), "episodes.jsonl:3: unknown target 7 of scene 's00001'"),
    (_edit_target("initial_view", 55, line=3), "episodes.jsonl:3: 'initial_view' must be a view id in 1..54"),
    (_edit_target("box", [6, 6, 30, 10], line=3), "episodes.jsonl:3: box .* inside the 16x16 view"),
    (_edit_target("point", [-1, 3], line=3), r"episodes.jsonl:3: point \[-1.0, 3.0\] is outside the 16x16 view"),
    (_edit_target("text", 5, line=3), "episodes.jsonl:3: 'text' must be a string"),
]


@pytest.mark.parametrize(("edit", "message"), BAD_EPISODES)
def test_bad_episode_line_rejected_with_file_and_line(tmp_path, edit, message):
    write_dataset(tmp_path)
    path = tmp_path / "test/episodes.jsonl"
    rows = read_lines(path)
    edit(rows)
    write_lines(path, rows)
    with pytest.raises(UserError, match=message):
        GeoDataset(tmp_path, "test")


def test_episode_starting_in_unavailable_view_rejected(tmp_path):
    write_dataset(tmp_path, unavailable={"s00000": [1]})
    with pytest.raises(UserError, match="episodes.jsonl:1: initial_view 1 is unavailable"):
        GeoDataset(tmp_path, "test")


def test_malformed_json_line_names_its_line(tmp_path):
    write_dataset(tmp_path)
    path = tmp_path / "test/annotations.jsonl"
    lines = path.read_text().splitlines()
    lines[2] = lines[2][:40]  # cut mid-object
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(UserError, match=r"annotations.jsonl:3: malformed JSON line"):
        GeoDataset(tmp_path, "test")


def test_line_numbers_count_blank_lines(tmp_path):
    write_dataset(tmp_path)
    path = tmp_path / "test/annotations.jsonl"
    rows = read_lines(path)
    rows[1]["sat_box"] = [0, 0, 99, 99]
    write_lines(path, [rows[0], "", rows[1]])
    with pytest.raises(UserError, match="annotations.jsonl:3: sat_box"):
        GeoDataset(tmp_path, "test")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m["splits"]["test"]["scenes"].append("../up"), "scenes: path '../up' contains '..'"),
        (lambda m: m["splits"]["test"]["scenes"].append("/abs"), "scenes: absolute path '/abs'"),
        (lambda m: m["checksums"].update({"../outside.png": "0"}), "checksums: path '../outside.png' contains '..'"),
        (lambda m: m["checksums"].update({"/etc/passwd": "0"}), "checksums: absolute path '/etc/passwd'"),
        (lambda m: m.update(format_version=2), "unsupported format_version 2"),
        (lambda m: m["splits"]["test"]["scenes"].append("s00000"), "splits.test.scenes lists a scene twice"),
        (lambda m: m["viewpoints"].pop("azimuths_per_ring"), "'viewpoints' needs elevations_deg"),
        (lambda m: m["splits"]["test"]["unavailable_views"].update({"s00000": [0]}), r"view ids must be in 1..54"),
        (lambda m: m.update(num_views=50), "viewpoints give 54 views, num_views is 50"),
    ],
)
def test_bad_manifest_rejected(tmp_path, edit, message):
    write_dataset(tmp_path)
    m = read_manifest(tmp_path)
    edit(m)
    write_manifest(tmp_path, m)
    with pytest.raises(UserError, match=message) as info:
        GeoDataset(tmp_path, "test")
    assert "manifest.json" in str(info.value)


def test_unknown_split_and_scene(tmp_path):
    write_dataset(tmp_path)
    with pytest.raises(UserError, match=r"no split 'train' in the manifest \(have: test\)"):
        GeoDataset(tmp_path, "train")
    ds = GeoDataset(tmp_path, "test")
    with pytest.raises(UserError, match="no scene 'nope' in split 'test'"):
        ds.load_satellite("nope")
    with pytest.raises(UserError, match="no target 5 in scene 's00000'"):
        ds.target("s00000", 5)


def test_validate_false_skips_range_checks(tmp_path):
    write_dataset(tmp_path)
    path = tmp_path / "test/annotations.jsonl"
    rows = read_lines(path)
    rows[0]["visibility"] = [2.0] * 54
    write_lines(path, rows)
    with pytest.raises(UserError):
        GeoDataset(tmp_path, "test")
    assert GeoDataset(tmp_path, "test", validate=False).targets[0].visibility[0] == 2.0


def test_target_view_dataset_samples_and_batches(tmp_path):
    write_dataset(tmp_path, unavailable={"s00000": [3, 4]})
    ds = GeoDataset(tmp_path, "test")
    tv = TargetViewDataset(ds, min_visibility=0.15)
    # 27 odd (visible) view ids per target, view 3 of s00000 unavailable for its 2 targets
    assert len(tv) == 4 * 27 - 2
    assert ("s00000", 0, 3) not in tv.samples and ("s00001", 0, 3) in tv.samples
    assert all(v % 2 == 1 for _, _, v in tv.samples)
    assert len(TargetViewDataset(ds, min_visibility=0.9)) == 0
    items = [tv[i] for i in range(4)]
    assert items[0]["view"].shape == (3, UAV_PX, UAV_PX) and items[0]["view"].dtype == torch.float32
    assert items[0]["satellite"].shape == (3, SAT_PX, SAT_PX)
    expected = torch.from_numpy(ds.load_view("s00000", 5).copy()).permute(2, 0, 1).float() / 255
    torch.testing.assert_close(items[1]["view"], expected)
    x0, y0, x1, y1 = target_line("s00000", 0)["sat_box"]
    torch.testing.assert_close(items[0]["target"], torch.tensor(
        [(x0 + x1) / 2 / SAT_PX, (y0 + y1) / 2 / SAT_PX, (x1 - x0) / SAT_PX, (y1 - y0) / SAT_PX]))
    assert list(items[0]["prompt"]["point"]) == [8.0, 8.0] and len(items[0]["prompt"]["box"]) == 4
    assert [it["scene"] for it in items] == ["s00000"] * 4 and [it["view_id"] for it in items] == [1, 5, 7, 9]

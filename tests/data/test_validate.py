"""check_dataset: every problem of a dataset, one line each, file (and line) first."""

from __future__ import annotations

from fake_dataset import (
    NUM_VIEWS,
    SCENES,
    read_lines,
    read_manifest,
    write_dataset,
    write_lines,
    write_manifest,
)

from activegeo.data.validate import check_dataset, run_checks

# manifest + 2 jsonl + per scene 1 satellite and 54 views
FILES = 1 + 2 + len(SCENES) * (1 + NUM_VIEWS)


def test_sound_dataset_has_no_problems(tmp_path):
    write_dataset(tmp_path)
    result = run_checks(tmp_path)
    assert result.problems == []
    assert result.files_checked == FILES


def test_university1652_folder_without_manifest_checks(tmp_path):
    write_dataset(tmp_path, ext=".jpg", manifest=False, unavailable={"s00000": [2]})
    result = run_checks(tmp_path)
    assert result.problems == [] and result.files_checked == FILES - 1 - 1


def test_every_problem_reported_one_line_each(tmp_path):
    write_dataset(tmp_path)
    split = tmp_path / "test"
    # 1. truncated image: the reader is cheap and does not see it, the check does
    view = split / "drone/s00000/image-10.png"
    view.write_bytes(view.read_bytes()[:30])
    # 2. a view file listed but missing
    (split / "drone/s00001/image-33.png").unlink()
    # 3. a box outside its image, line 4
    rows = read_lines(split / "annotations.jsonl")
    rows[3]["sat_box"] = [0, 0, 64, 8]
    write_lines(split / "annotations.jsonl", rows)
    problems = check_dataset(tmp_path)
    expected = [
        f"{split / 'drone/s00001'}: view file listed but missing: image-33",
        f"{split / 'annotations.jsonl'}:4: sat_box [0.0, 0.0, 64.0, 8.0] is not a box inside the 32x32 satellite image",
        f"{view}: corrupt or truncated image (unknown format)",
        f"{split / 'annotations.jsonl'}: checksum does not match the manifest",
        f"{view}: checksum does not match the manifest",
        f"{split / 'drone/s00001/image-33.png'}: file listed in the manifest checksums is missing",
    ]
    assert len(problems) == len(expected)
    for problem, start in zip(problems, expected, strict=True):
        assert problem.startswith(start)
        assert "\n" not in problem


def test_malformed_json_and_bad_manifest_paths(tmp_path):
    write_dataset(tmp_path)
    (tmp_path / "test/episodes.jsonl").write_text('{"episode": 0,\n')
    problems = check_dataset(tmp_path)
    assert problems[0].startswith(f"{tmp_path / 'test/episodes.jsonl'}:1: malformed JSON line")
    m = read_manifest(tmp_path)
    m["checksums"]["../../etc/passwd"] = "0" * 64
    write_manifest(tmp_path, m)
    assert check_dataset(tmp_path) == [
        f"{tmp_path / 'manifest.json'}: checksums: path '../../etc/passwd' contains '..'"
    ]


def test_symlinked_scene_folder_leaving_root_is_reported(tmp_path):
    outside = tmp_path / "outside"
    write_dataset(outside, manifest=False)
    root = tmp_path / "root"
    write_dataset(root, manifest=False)
    link = root / "test/drone/s00001"
    for f in link.iterdir():
        f.unlink()
    link.rmdir()
    link.symlink_to(outside / "test/drone/s00001")
    assert check_dataset(root) == [f"{link}: folder leaves the dataset root (symlink?)"]


def test_missing_folder(tmp_path):
    assert check_dataset(tmp_path / "nope") == [f"{tmp_path / 'nope'}: dataset folder does not exist"]


def test_tiny_dataset_has_no_problems(tiny_dataset):
    result = run_checks(tiny_dataset)
    assert result.problems == []
    assert result.files_checked > 4 * (1 + NUM_VIEWS)

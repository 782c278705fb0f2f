"""``activegeo data ...``: exit codes, one-line errors, the contact sheet PNG."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

# the hand-written dataset writer lives beside the reader tests
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from fake_dataset import SCENES, target_line, write_dataset  # noqa: E402

from activegeo.cli.data import format_stats_table  # noqa: E402
from activegeo.cli.main import main  # noqa: E402
from activegeo.data.show import COLOURS, PAD, TITLE, sheet_layout  # noqa: E402

SRC = str(Path(__file__).resolve().parents[2] / "src")


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": SRC}
    return subprocess.run([sys.executable, "-m", "activegeo.cli.main", *args],
                          capture_output=True, text=True, env=env, timeout=120)


def test_check_ok(tmp_path, capsys):
    write_dataset(tmp_path)
    assert main(["data", "check", str(tmp_path)]) == 0
    assert capsys.readouterr().out == "ok: 113 files checked\n"


def test_check_reports_problems_and_exits_2(tmp_path, capsys):
    write_dataset(tmp_path, manifest=False)
    (tmp_path / "test/drone/s00000/image-03.png").write_bytes(b"\x89PNG garbage")
    assert main(["data", "check", str(tmp_path)]) == 2
    out = capsys.readouterr().out.splitlines()
    assert out == [f"{tmp_path / 'test/drone/s00000/image-03.png'}: corrupt or truncated image (unknown format)"]


def test_user_error_is_one_stderr_line_exit_2_no_traceback(tmp_path):
    write_dataset(tmp_path)
    proc = _run("data", "show", str(tmp_path), "--scene", "../etc", "--out", str(tmp_path / "x.png"))
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [f"activegeo: error: {tmp_path / 'test'}: no scene '../etc' in split 'test'"]
    assert "Traceback" not in proc.stderr and not (tmp_path / "x.png").exists()


def test_bad_annotation_line_via_cli(tmp_path, capsys):
    write_dataset(tmp_path)
    path = tmp_path / "test/annotations.jsonl"
    lines = path.read_text().splitlines()
    lines[1] = "{not json"
    path.write_text("\n".join(lines) + "\n")
    out_png = tmp_path / "sheet.png"
    assert main(["data", "show", str(tmp_path), "--scene", "s00000", "--out", str(out_png)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"activegeo: error: {path}:2: malformed JSON line")
    assert not out_png.exists()


def test_show_writes_contact_sheet_of_expected_size(tmp_path, capsys):
    write_dataset(tmp_path, unavailable={"s00001": [5]})
    out_png = tmp_path / "sheets" / "s00001.png"
    assert main(["data", "show", str(tmp_path), "--scene", "s00001", "--out", str(out_png)]) == 0
    assert capsys.readouterr().out.strip() == str(out_png)
    # 16 px views x6 = 96 px tiles, 32 px satellite x12 = 384 px, 18 x 3 grid, 2 targets
    lay = sheet_layout(16, 32, 54, 18, 2)
    assert (lay["tile"], lay["sat"], lay["cols"], lay["rows"]) == (96, 384, 18, 3)
    assert lay["size"] == (4 + 384 + 4 + 18 * 100, 16 + 388 + 2 * 11 + 4)
    sheet = np.asarray(Image.open(out_png).convert("RGB"))
    assert (sheet.shape[1], sheet.shape[0]) == lay["size"]
    # target 0's sat_box left edge is drawn in the first colour, target 1's in the second
    for k, colour in enumerate(COLOURS[:2]):
        x0, y0, x1, y1 = (int(c * 12) for c in target_line(SCENES[1], k)["sat_box"])
        assert tuple(sheet[TITLE + (y0 + y1) // 2, PAD + x0]) == colour
    # view 5 (row 0, column 4) is unavailable: a grey tile
    x = PAD + 384 + PAD + 4 * 100
    assert tuple(sheet[TITLE + 50, x + 50]) == (80, 80, 80)
    assert not [p for p in out_png.parent.iterdir() if p.name != "s00001.png"]  # no temp left


def test_stats_table_format():
    table = format_stats_table({"train": {"episodes": 12, "occluded_share": 0.3333},
                                "test": {"episodes": 4, "occluded_share": None}})
    assert table.splitlines() == [
        "                train  test",
        "episodes           12     4",
        "occluded_share  0.333     -",
    ]


def test_build_rejects_bad_flags(tmp_path, capsys):
    assert main(["data", "build", "--preset", "huge", "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.startswith("activegeo: error: unknown preset 'huge' (have: tiny")
    assert main(["data", "build", "--preset", "tiny", "--out", str(tmp_path / "x"), "--workers", "0"]) == 2
    assert capsys.readouterr().err == "activegeo: error: --workers must be at least 1, got 0\n"
    assert not (tmp_path / "x").exists()


def test_stats_json_on_tiny(tiny_dataset, capsys):
    assert main(["data", "stats", str(tiny_dataset), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert {"episodes", "occluded_share", "sat_box_median_px"} <= set(stats["test"])

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import activegeo
from activegeo.data.build import RECORD_DIR, build_dataset
from activegeo.data.pixel_store import STORE_DIR
from activegeo.synth.presets import get_preset
from activegeo.utils.io import read_json, read_jsonl, sha256_file


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and RECORD_DIR not in p.parts and STORE_DIR not in p.parts}


def test_layout_manifest_and_episode_rules(tiny_dataset):
    preset = get_preset("tiny")
    manifest = read_json(tiny_dataset / "manifest.json")
    files = set(_files(tiny_dataset)) - {"manifest.json"}
    assert set(manifest["checksums"]) == files
    for rel, digest in list(manifest["checksums"].items())[:20]:
        assert sha256_file(tiny_dataset / rel) == digest
    assert manifest["generator"]["preset"] == "tiny" and manifest["num_views"] == 54
    for split, n in preset.scenes.items():
        scenes = manifest["splits"][split]["scenes"]
        assert len(scenes) == n
        assert (tiny_dataset / split / "drone" / scenes[0] / "image-54.png").is_file()
        anns = {(a["scene"], a["target"]): a for a in read_jsonl(tiny_dataset / split / "annotations.jsonl")}
        eps = read_jsonl(tiny_dataset / split / "episodes.jsonl")
        assert [e["episode"] for e in eps] == list(range(len(eps)))
        per_target: dict = {}
        for e in eps:
            a = anns[(e["scene"], e["target"])]
            v = e["initial_view"]
            assert a["visibility"][v - 1] >= 0.15
            x0, y0, x1, y1 = e["box"]
            assert x0 <= e["point"][0] <= x1 and y0 <= e["point"][1] <= y1
            assert ("text" in e) == (split != "zeroshot")
            per_target[(e["scene"], e["target"])] = per_target.get((e["scene"], e["target"]), 0) + 1
        if split == "test":
            expected = sum(int((np.asarray(a["visibility"]) >= 0.15).sum()) for a in anns.values())
            assert len(eps) == expected
        else:
            limit = 1 if split == "zeroshot" else preset.episodes_per_target
            assert max(per_target.values()) <= limit
        if split == "zeroshot":
            assert all(a["text"] == "" for a in anns.values())
            assert len(anns) == 2 * n


def test_killed_build_resumes_to_identical_files(tiny_dataset, tmp_path):
    """SIGKILL a 2-worker build mid-way, resume it, and compare with the 1-worker build."""
    root = tmp_path / "tiny"
    env = {**os.environ, "PYTHONPATH": str(Path(activegeo.__file__).parents[1])}
    code = ("from activegeo.data.build import build_dataset; "
            f"build_dataset('tiny', {str(root)!r}, workers=2, progress=False)")
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(root.glob(f"{RECORD_DIR}/*/*.json"))) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (root / "manifest.json").exists()
    done = len(list(root.glob(f"{RECORD_DIR}/*/*.json")))
    assert 3 <= done < sum(get_preset("tiny").scenes.values())

    build_dataset("tiny", root, workers=2, progress=False)
    assert _files(root) == _files(tiny_dataset)

    # a damaged finished scene is rebuilt, not trusted
    view = next(root.glob("train/drone/*/image-07.png"))
    view.write_bytes(b"broken")
    build_dataset("tiny", root, workers=1, progress=False)
    assert _files(root) == _files(tiny_dataset)

"""Write small datasets by hand (random images, hand-written lines) for reader/check tests.

Not a test module: imported by tests/data and tests/cli.  Two scenes, two targets each;
target k of a scene is visible (visibility 0.8, centred box, point at the centre) in the
odd view ids and hidden (0.0, null) in the even ones.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from activegeo.utils.io import sha256_file

SCENES = ("s00000", "s00001")
UAV_PX, SAT_PX, NUM_VIEWS = 16, 32, 54


def _save(path: Path, rng: np.random.Generator, side: int) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    # smooth random colours, so that JPEG round trips stay close to the original
    corners = Image.fromarray(rng.integers(0, 256, (2, 2, 3), dtype=np.uint8))
    image = corners.resize((side, side), Image.BILINEAR)
    image.save(path)
    return np.asarray(image)


def target_line(scene: str, k: int) -> dict:
    m = NUM_VIEWS
    visible = [v % 2 == 1 for v in range(1, m + 1)]
    return {
        "scene": scene, "target": k, "sat_box": [4.0 + 10 * k, 4.0, 12.0 + 10 * k, 12.0],
        "text": f"the red tower number {k}",
        "views": [[0.5, 0.5, 0.25, 0.25] if vis else None for vis in visible],
        "visibility": [0.8 if vis else 0.0 for vis in visible],
        "points": [[8.0, 8.0] if vis else None for vis in visible],
        "shape": "tower", "colour": "red", "lookalike_sat_boxes": [[20.0, 20.0, 26.0, 26.0]],
    }


def write_dataset(root: Path, *, ext: str = ".png", manifest: bool = True, split: str = "test",
                  unavailable: dict[str, list[int]] | None = None, seed: int = 0) -> dict:
    """Write the dataset; returns {(scene, view_id or 0 for satellite): image array}.

    Files of ``unavailable`` views are not written; with ``manifest`` they are declared.
    """
    rng = np.random.default_rng(seed)
    unavailable = unavailable or {}
    images = {}
    split_dir = root / split
    for scene in SCENES:
        images[(scene, 0)] = _save(split_dir / "satellite" / scene / f"{scene}{ext}", rng, SAT_PX)
        for v in range(1, NUM_VIEWS + 1):
            if v not in unavailable.get(scene, []):
                path = split_dir / "drone" / scene / f"image-{v:02d}{ext}"
                images[(scene, v)] = _save(path, rng, UAV_PX)
    targets = [target_line(s, k) for s in SCENES for k in range(2)]
    episodes = [{"episode": i, "scene": t["scene"], "target": t["target"], "initial_view": 1,
                 "point": [8.0, 8.0], "box": [6.0, 6.0, 10.0, 10.0], "text": t["text"]}
                for i, t in enumerate(targets)]
    write_lines(split_dir / "annotations.jsonl", targets)
    write_lines(split_dir / "episodes.jsonl", episodes)
    if manifest:
        files = sorted(p for p in root.rglob("*") if p.is_file())
        write_manifest(root, {
            "format": "activegeo-dataset", "format_version": 1, "generator": None,
            "num_views": NUM_VIEWS,
            "viewpoints": {"elevations_deg": [45, 30, 15], "azimuths_per_ring": 18,
                           "distance_m": 110.0, "fov_deg": 50.0},
            "splits": {split: {"scenes": list(SCENES), "unavailable_views": unavailable,
                               "image_px": {"uav": UAV_PX, "satellite": SAT_PX}}},
            "checksums": {p.relative_to(root).as_posix(): sha256_file(p) for p in files},
        })
    return images


def write_lines(path: Path, rows: list) -> None:
    """Rows are dicts (written as JSON) or raw strings (written as they are)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))


def read_lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def write_manifest(root: Path, manifest: dict) -> None:
    (root / "manifest.json").write_text(json.dumps(manifest))


def read_manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())

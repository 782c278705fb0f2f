"""Build a SynthGeo dataset on disk in the layout of docs/interfaces.md.

Scenes render in parallel (a multiprocessing pool).  Each scene writes its images
atomically and then, last, a record ``<root>/.build/<split>/<scene>.json`` holding its
files' checksums, annotation lines and episode candidates.  A scene counts as done only
when that record exists and every file still matches it, so an interrupted build (even by
SIGKILL) resumes with the finished scenes and redoes the rest.  The split files and the
manifest are written after all scenes, the manifest last.  Every byte depends only on the
preset and the seed, never on the worker count.  Each image's pixels also go to the
dataset's decoded-pixel store (:mod:`activegeo.data.pixel_store`), so that no reader has to
decode it.
"""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing as mp
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from activegeo.data.pixel_store import STORE_DIR, PixelStore
from activegeo.geometry.boxes import cxcywh_to_xyxy, denormalize
from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.synth.presets import SPLITS, DatasetPreset, get_preset
from activegeo.synth.render import render_scene
from activegeo.synth.scene import generate_scene
from activegeo.utils.io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_jsonl,
    sha256_file,
)
from activegeo.utils.seeding import derive_seed

FORMAT_VERSION = 1
RECORD_DIR = ".build"
SCENE_PREFIX = {"train": "tr", "val": "va", "test": "te", "zeroshot": "zs"}


def _png(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def _config(preset: DatasetPreset) -> dict:
    cfg = asdict(preset)
    cfg.pop("name")
    return cfg


def _prompt(ann: dict, view: int, uav_px: int, with_text: bool) -> dict:
    """Prompt fields of an episode starting at ``view`` (1-based), in UAV pixels."""
    box = denormalize(cxcywh_to_xyxy(np.asarray(ann["views"][view - 1], float)), uav_px, uav_px)
    out = {"initial_view": view, "point": ann["points"][view - 1],
           "box": [round(float(c), 3) for c in box]}
    if with_text:
        out["text"] = ann["text"]
    return out


def select_episodes(annotations: list[dict], split: str, preset: DatasetPreset,
                    rng: np.random.Generator) -> list[dict]:
    """Episode lines (without ``episode`` numbers) of one scene.

    test: every (target, view) with initial visibility >= the preset's minimum;
    zeroshot: one random qualifying view per target, no text;
    train / val: up to ``episodes_per_target`` random qualifying views per target.
    """
    rows = []
    for ann in annotations:
        vis = np.asarray(ann["visibility"])
        ok = (np.flatnonzero(vis >= preset.min_initial_visibility) + 1).tolist()
        if split == "test":
            views = ok
        else:
            k = 1 if split == "zeroshot" else preset.episodes_per_target
            views = sorted(rng.choice(ok, size=min(k, len(ok)), replace=False).tolist()) if ok else []
        for v in views:
            rows.append({"scene": ann["scene"], "target": ann["target"],
                         **_prompt(ann, v, preset.uav_px, split != "zeroshot")})
    return rows


def _record_ok(root: Path, record_path: Path, key: str) -> dict | None:
    """The scene's record if it is for ``key`` and every file matches its checksum."""
    if not record_path.is_file():
        return None
    try:
        record = json.loads(record_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    if record.get("key") != key:
        return None
    for rel, digest in record["files"].items():
        path = root / rel
        if not path.is_file() or sha256_file(path) != digest:
            return None
    return record


def _build_scene(job: tuple) -> dict:
    root, split, name, scene_seed, preset = job
    root = Path(root)
    key = hashlib.sha256(json.dumps([scene_seed, _config(preset)], sort_keys=True).encode()).hexdigest()
    record_path = root / RECORD_DIR / split / f"{name}.json"
    if (record := _record_ok(root, record_path, key)) is not None:
        return record
    scene = generate_scene(scene_seed, preset.generator_for(split))
    rendered = render_scene(scene, preset.uav_px, preset.sat_px)
    images = {f"{split}/satellite/{name}/{name}.png": rendered.satellite}
    for v, img in enumerate(rendered.views, start=1):
        images[f"{split}/drone/{name}/image-{v:02d}.png"] = img
    pixels = PixelStore(root / STORE_DIR)
    checksums = {}
    for rel, img in images.items():
        data = _png(img)
        atomic_write_bytes(root / rel, data)
        checksums[rel] = hashlib.sha256(data).hexdigest()
        pixels.put(checksums[rel], np.asarray(img.convert("RGB")))  # what decoding the PNG gives
    annotations = []
    for t in rendered.targets:
        ann = {"scene": name, **t}
        if split == "zeroshot":
            ann["text"] = ""
        annotations.append(ann)
    rng = np.random.default_rng(derive_seed(scene_seed, "episodes"))
    record = {"key": key, "scene": name, "files": checksums, "annotations": annotations,
              "episodes": select_episodes(annotations, split, preset, rng)}
    atomic_write_json(record_path, record)  # last: the scene is done only now
    return record


def _manifest(preset: DatasetPreset, seed: int, scenes: dict, checksums: dict) -> dict:
    grid = ViewpointGrid()
    image_px = {"uav": preset.uav_px, "satellite": preset.sat_px}
    return {
        "format": "activegeo-dataset", "format_version": FORMAT_VERSION,
        "generator": {"name": "synthgeo", "preset": preset.name, "seed": seed,
                      "config": _config(preset)},
        "num_views": grid.num_views,
        "viewpoints": {"elevations_deg": list(grid.elevations_deg),
                       "azimuths_per_ring": grid.azimuths_per_ring,
                       "distance_m": grid.distance_m, "fov_deg": grid.fov_deg},
        "splits": {s: {"scenes": names, "unavailable_views": {}, "image_px": image_px}
                   for s, names in scenes.items()},
        "checksums": dict(sorted(checksums.items())),
    }


def build_dataset(preset: str | DatasetPreset, out: Path, workers: int = 2, seed: int = 0,
                  progress: bool = True) -> Path:
    """Render every split of ``preset`` into ``out`` (resuming finished scenes); returns ``out``.

    ``workers`` <= 1 renders in this process.  Same preset and seed -> identical bytes.
    """
    preset = get_preset(preset) if isinstance(preset, str) else preset
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "manifest.json").unlink(missing_ok=True)  # a stale manifest would claim completeness
    (out / STORE_DIR).mkdir(exist_ok=True)  # the decoded pixels, for every later reader
    for tmp in out.rglob(".*.tmp"):  # left by a killed build (atomic writes never finished)
        tmp.unlink()
    jobs, scenes = [], {}
    for split in SPLITS:
        names = [f"{SCENE_PREFIX[split]}{i:05d}" for i in range(preset.scenes.get(split, 0))]
        scenes[split] = names
        jobs += [(str(out), split, n, derive_seed(seed, split, i), preset)
                 for i, n in enumerate(names)]
    bar = tqdm(total=len(jobs), desc=f"building {preset.name}", unit="scene", disable=not progress)
    records = []
    if workers <= 1:
        for job in jobs:
            records.append(_build_scene(job))
            bar.update()
    else:
        with mp.get_context("fork").Pool(workers) as pool:
            for rec in pool.imap(_build_scene, jobs, chunksize=2):
                records.append(rec)
                bar.update()
    bar.close()

    checksums: dict[str, str] = {}
    by_split = {s: [] for s in SPLITS}
    for (_, split, *_rest), rec in zip(jobs, records, strict=True):
        by_split[split].append(rec)
        checksums.update(rec["files"])
    for split, recs in by_split.items():
        episodes = [{"episode": i, **e} for i, e in
                    enumerate(e for r in recs for e in r["episodes"])]
        for fname, rows in (("annotations.jsonl", [a for r in recs for a in r["annotations"]]),
                            ("episodes.jsonl", episodes)):
            path = out / split / fname
            atomic_write_jsonl(path, rows)
            checksums[f"{split}/{fname}"] = sha256_file(path)
    atomic_write_json(out / "manifest.json", _manifest(preset, seed, scenes, checksums))
    return out


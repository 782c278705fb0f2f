"""Import CVOGL (DetGeo, TGRS 2023) into the SPEC §3 layout: ``activegeo data import cvogl``.

Source (``CVOGL_DroneAerial`` or ``CVOGL_SVI``, as DetGeo's ``dataset/data_loader.py``
reads it)::

    <src>/query/<query_name>             drone (or street-view) query images
    <src>/satellite/<satellite_name>     satellite images (1024 px)
    <src>/<src name>_{train,val,test}.pth
        a list of 8-tuples (_, query_name, satellite_name, _, click_xy, bbox_xyxy, _, class_name):
        click (x, y) in query pixels, bbox xyxy in satellite pixels

The ``.pth`` lists load with ``torch.load(weights_only=True)`` only: anything but plain
containers, numbers, strings and tensors is refused, so a pickle payload never runs.

Output: one scene per entry, ``<split>/drone/<scene>/image-01.png`` the query (view 1, the
only available viewpoint: 2..M are declared unavailable) and the satellite; the target's
``sat_box`` is the bbox, the episode's point prompt the click, its text the class name
when ``text_from_class``.  Images are resized to squares of ``uav_px`` / ``sat_px`` with the
click and box scaled alike (the SVI panoramas are 512 x 256); a box reaching past the
satellite border is clipped to it, as DetGeo's evaluation does.  Everything is checked
before a file is written, then written to a temp folder renamed to ``out`` at the end.
"""

from __future__ import annotations

import math
import os
import pickle
import re
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from activegeo.data.layout import (
    DEFAULT_NUM_VIEWS,
    FORMAT,
    FORMAT_VERSION,
    RootGuard,
    decode_image,
)
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json, atomic_write_jsonl, sha256_file

SPLITS = ("train", "val", "test")
SCENE_PREFIX = {"train": "tr", "val": "va", "test": "te"}
INITIAL_VIEW = 1


@dataclass(frozen=True)
class Entry:
    """One CVOGL sample: image names relative to ``query/`` and ``satellite/``."""

    query: str
    satellite: str
    click: tuple[float, float]
    """(x, y) query pixels."""
    bbox: tuple[float, float, float, float]
    """xyxy satellite pixels."""
    class_name: str


def load_list(path: Path) -> list:
    """``torch.load(path, weights_only=True)``; anything it refuses -> one UserError line."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if found := re.search(r"GLOBAL ([\w.]+)", str(exc)):
            raise UserError(f"refused to load: it needs {found.group(1)}, and only plain lists, numbers, "
                            "strings and tensors are read (torch.load weights_only=True)", path) from None
        raise UserError("not a readable torch .pth file (weights_only loading failed)", path) from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as exc:
        raise UserError(f"not a readable torch .pth file ({exc.__class__.__name__})", path) from None


def _numbers(value, n: int) -> tuple[float, ...] | None:
    if isinstance(value, torch.Tensor):
        value = value.tolist()
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, list | tuple) or len(value) != n:
        return None
    if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        return None
    return tuple(float(v) for v in value)


def parse_entries(raw, path: Path) -> list[Entry]:
    """A loaded list -> entries; the first malformed one raises UserError naming its index."""
    if not isinstance(raw, list | tuple):
        raise UserError(f"expected a list of 8-tuples, got {type(raw).__name__}", path)
    entries = []
    guards = {folder: RootGuard(path.parent / folder) for folder in ("query", "satellite")}
    for i, row in enumerate(raw):
        if not isinstance(row, list | tuple) or len(row) != 8:
            raise UserError(f"entry {i} is not an 8-tuple (_, query, satellite, _, click_xy, bbox, _, class)", path)
        _, query, sat, _, click, bbox, _, cls = row
        click, bbox = _numbers(click, 2), _numbers(bbox, 4)
        if not (isinstance(query, str) and isinstance(sat, str) and isinstance(cls, str)):
            raise UserError(f"entry {i}: query, satellite and class names must be strings", path)
        for folder, name in (("query", query), ("satellite", sat)):
            if problem := guards[folder].problem(name):
                raise UserError(f"entry {i}: {folder} image {problem}", path)
        if click is None or bbox is None:
            raise UserError(f"entry {i}: click_xy must be 2 and bbox 4 finite numbers", path)
        if not (bbox[0] < bbox[2] and bbox[1] < bbox[3]):
            raise UserError(f"entry {i}: bbox {list(bbox)} is not an xyxy box with x0 < x1 and y0 < y1", path)
        entries.append(Entry(query, sat, click, bbox, cls))
    if not entries:
        raise UserError("the list is empty", path)
    return entries


def find_lists(src: Path) -> dict[str, Path]:
    """Split -> its ``*_<split>.pth`` in ``src`` (at least one split; never two files for one)."""
    if not src.is_dir():
        raise UserError("CVOGL folder does not exist", src)
    for sub in ("query", "satellite"):
        if not (src / sub).is_dir():
            raise UserError(f"not a CVOGL folder: '{sub}/' is missing", src)
    found = {}
    for split in SPLITS:
        matches = sorted(src.glob(f"*_{split}.pth"))
        if len(matches) > 1:
            raise UserError(f"two lists for split '{split}': {', '.join(m.name for m in matches)}", src)
        if matches:
            found[split] = matches[0]
    if not found:
        raise UserError("no *_train.pth, *_val.pth or *_test.pth list", src)
    return found


def _square(path: Path, px: int) -> tuple[Image.Image, tuple[int, int]]:
    """Decode ``path`` (UserError if missing or corrupt) -> (px x px RGB image, source (W, H))."""
    arr = decode_image(path)
    image = Image.fromarray(arr)
    size = image.size
    return (image if size == (px, px) else image.resize((px, px), Image.BILINEAR)), size


def _annotation(scene: str, entry: Entry, sat_box: list[float], click: list[float], text: str) -> dict:
    m = DEFAULT_NUM_VIEWS
    return {"scene": scene, "target": 0, "sat_box": sat_box, "text": text,
            "views": [None] * m,  # CVOGL has no box of the target in the query
            "visibility": [1.0] + [0.0] * (m - 1), "points": [click] + [None] * (m - 1),
            "source": {"query": entry.query, "satellite": entry.satellite, "class": entry.class_name}}


class _Writer:
    """Writes scenes into ``root``; a satellite used by several entries is written once and
    hard-linked (copied where links fail)."""

    def __init__(self, root: Path, src: Path, uav_px: int, sat_px: int):
        self.root, self.src, self.uav_px, self.sat_px = root, src, uav_px, sat_px
        self.checksums: dict[str, str] = {}
        self._sat_written: dict[str, tuple[Path, tuple[int, int]]] = {}
        self.clipped = 0

    def _save(self, image: Image.Image, rel: str) -> Path:
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        image.save(path, format="PNG")
        self.checksums[rel] = sha256_file(path)
        return path

    def _satellite(self, entry: Entry, rel: str) -> tuple[int, int]:
        if entry.satellite in self._sat_written:
            first, size = self._sat_written[entry.satellite]
            path = self.root / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(first, path)
            except OSError:
                shutil.copyfile(first, path)
            self.checksums[rel] = self.checksums[str(first.relative_to(self.root))]
            return size
        image, size = _square(self.src / "satellite" / entry.satellite, self.sat_px)
        self._sat_written[entry.satellite] = (self._save(image, rel), size)
        return size

    def scene(self, split: str, scene: str, entry: Entry, with_text: bool, lst: Path, index: int):
        """Write one entry -> (annotation line, episode line without its number)."""
        query, (qw, qh) = _square(self.src / "query" / entry.query, self.uav_px)
        x, y = entry.click
        if not (0 <= x <= qw and 0 <= y <= qh):
            raise UserError(f"entry {index}: click {[x, y]} lies outside the {qw}x{qh} query {entry.query}", lst)
        sw, sh = self._satellite(entry, f"{split}/satellite/{scene}/{scene}.png")
        box = np.array(entry.bbox) * np.array([self.sat_px / sw, self.sat_px / sh] * 2)
        clipped = np.clip(box, 0, self.sat_px)
        if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
            raise UserError(f"entry {index}: bbox {list(entry.bbox)} lies outside the {sw}x{sh} satellite "
                            f"{entry.satellite}", lst)
        self.clipped += int(not np.array_equal(box, clipped))
        self._save(query, f"{split}/drone/{scene}/image-{INITIAL_VIEW:02d}.png")
        sat_box = [round(float(v), 3) for v in clipped]
        click = [round(x * self.uav_px / qw, 3), round(y * self.uav_px / qh, 3)]
        text = entry.class_name if with_text else ""
        episode = {"scene": scene, "target": 0, "initial_view": INITIAL_VIEW, "point": click}
        if with_text:
            episode["text"] = text
        return _annotation(scene, entry, sat_box, click, text), episode


def import_cvogl(src: str | Path, out: str | Path, uav_px: int = 256, sat_px: int = 1024,
                 text_from_class: bool = False, progress: bool = True) -> dict[str, int]:
    """Write the CVOGL folder ``src`` to ``out`` (must not exist) -> episodes per split.

    UserError, with nothing left at ``out``, for a list that is not plain data, a malformed
    entry, a missing or corrupt image, or a click or box outside its image."""
    src, out = Path(src), Path(out)
    if uav_px < 8 or sat_px < 8:
        raise UserError(f"image sizes must be at least 8 px (got uav {uav_px}, satellite {sat_px})")
    if out.exists():
        raise UserError("output folder already exists; pick a new --out", out)
    paths = find_lists(src)
    lists = {split: parse_entries(load_list(path), path) for split, path in paths.items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    # disable=None: no bar where stderr is not a terminal (a log, a test)
    bar = tqdm(total=sum(map(len, lists.values())), desc="importing CVOGL", unit="entry",
               disable=None if progress else True)
    try:
        writer = _Writer(tmp, src, uav_px, sat_px)
        splits = {}
        for split, entries in lists.items():
            annotations, episodes, scenes = [], [], []
            for i, entry in enumerate(entries):
                scene = f"{SCENE_PREFIX[split]}{i:06d}"
                ann, ep = writer.scene(split, scene, entry, text_from_class, paths[split], i)
                annotations.append(ann)
                episodes.append({"episode": i, **ep})
                scenes.append(scene)
                bar.update()
            for name, rows in (("annotations.jsonl", annotations), ("episodes.jsonl", episodes)):
                atomic_write_jsonl(tmp / split / name, rows)
                writer.checksums[f"{split}/{name}"] = sha256_file(tmp / split / name)
            unavailable = list(range(INITIAL_VIEW + 1, DEFAULT_NUM_VIEWS + 1))
            splits[split] = {"scenes": scenes, "unavailable_views": {s: unavailable for s in scenes},
                             "image_px": {"uav": uav_px, "satellite": sat_px}}
        atomic_write_json(tmp / "manifest.json", {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "generator": {"name": "cvogl", "source": str(src.resolve()), "uav_px": uav_px, "sat_px": sat_px,
                          "text_from_class": text_from_class, "clipped_boxes": writer.clipped},
            "num_views": DEFAULT_NUM_VIEWS, "splits": splits, "checksums": dict(sorted(writer.checksums.items())),
        })
        os.rename(tmp, out)
    finally:
        bar.close()
        if tmp.exists():
            shutil.rmtree(tmp)
    return {split: len(entries) for split, entries in lists.items()}


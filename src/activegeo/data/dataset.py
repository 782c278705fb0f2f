"""The dataset reader (SPEC §3, docs/interfaces.md), shared by SynthGeo and real data.

``GeoDataset(root, split)`` parses ``manifest.json`` (optional for real University-1652
folders), ``<split>/annotations.jsonl`` and ``<split>/episodes.jsonl``, checks them cheaply
(schema, ranges, boxes inside images, references, files present, paths inside the root) and
loads images lazily as ``np.uint8 (H, W, 3)`` RGB.

Box formats: ``sat_box`` / lookalikes xyxy satellite pixels; per-view ``views`` normalized
cxcywh in the UAV view; episode ``point`` (x, y) and ``box`` xyxy in UAV pixels of the
initial view.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from activegeo.geometry.boxes import cxcywh_to_xyxy, is_inside
from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_json, read_jsonl

FORMAT = "activegeo-dataset"
FORMAT_VERSION = 1
DEFAULT_NUM_VIEWS = 54
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
_VIEW_NAME = re.compile(r"image-(\d+)")


@dataclass
class Target:
    """One annotated target of a scene (one ``annotations.jsonl`` line)."""

    scene: str
    target: int
    sat_box: np.ndarray
    """np.float64 (4,) xyxy satellite pixels."""
    text: str
    views: list[np.ndarray | None]
    """M entries, index ``view_id - 1``: np.float64 (4,) normalized cxcywh or None (not visible)."""
    visibility: np.ndarray
    """np.float64 (M,) visible pixel fraction in 0..1."""
    points: list[tuple[float, float] | None]
    """M entries: (x, y) UAV pixels on a visible target pixel, or None."""
    shape: str | None = None
    colour: str | None = None
    lookalike_sat_boxes: np.ndarray | None = None
    """np.float64 (K, 4) xyxy satellite pixels of same shape+colour objects, or None."""


@dataclass
class Episode:
    """One episode (one ``episodes.jsonl`` line); prompt fields in UAV pixels of ``initial_view``."""

    episode: int
    scene: str
    target: int
    initial_view: int
    point: tuple[float, float] | None = None
    box: np.ndarray | None = None
    """np.float64 (4,) xyxy UAV pixels, or None."""
    text: str | None = None


# --------------------------------------------------------------------------- parsing helpers
class _LineError(Exception):
    """A problem in one value of a line; turned into a UserError naming file and line."""


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x) -> bool:
    return (isinstance(x, (int, float)) and not isinstance(x, bool)) and math.isfinite(x)


def _get(row: dict, key: str, check: Callable[[object], bool], what: str, required=True):
    if key not in row or (not required and row[key] is None):
        if required:
            raise _LineError(f"missing key '{key}'")
        return None
    value = row[key]
    if not check(value):
        raise _LineError(f"'{key}' must be {what}, got {value!r:.60}")
    return value


def _numbers(n: int) -> Callable[[object], bool]:
    return lambda v: isinstance(v, list) and len(v) == n and all(_is_num(x) for x in v)


def _list_of(m: int, item: Callable[[object], bool]) -> Callable[[object], bool]:
    return lambda v: isinstance(v, list) and len(v) == m and all(x is None or item(x) for x in v)


def check_name(name: str) -> str | None:
    """Why ``name`` is not a safe single path component (scene name), or None if it is."""
    if not name:
        return "empty name"
    if os.path.isabs(name) or name.startswith(("/", "\\")):
        return f"absolute path '{name}'"
    if ".." in Path(name).parts or name in (".", ".."):
        return f"path '{name}' contains '..'"
    if "/" in name or "\\" in name:
        return f"name '{name}' contains a path separator"
    return None


def check_relative_path(root: Path, rel: str) -> str | None:
    """Why ``rel`` (a manifest path) may leave ``root``, or None if it stays inside."""
    if not rel or os.path.isabs(rel) or rel.startswith(("/", "\\")):
        return f"absolute path '{rel}'"
    if ".." in re.split(r"[\\/]", rel):
        return f"path '{rel}' contains '..'"
    try:
        (root / rel).resolve().relative_to(root.resolve())
    except ValueError:
        return f"path '{rel}' leaves the dataset root"
    return None


def find_image(folder: Path, stem: str) -> Path | None:
    """``folder/stem`` with one of the accepted extensions, or None."""
    for ext in IMAGE_EXTENSIONS:
        for candidate in (folder / (stem + ext), folder / (stem + ext.upper())):
            if candidate.is_file():
                return candidate
    return None


def list_views(folder: Path) -> dict[int, Path]:
    """View id -> file for University-1652-style ``image-NN.{png,jpg,jpeg}`` files in ``folder``."""
    found: dict[int, Path] = {}
    for name in os.listdir(folder):
        stem, ext = os.path.splitext(name)
        match = _VIEW_NAME.fullmatch(stem)
        if match and ext.lower() in IMAGE_EXTENSIONS:
            view_id = int(match.group(1))
            if view_id in found:
                raise UserError(f"two files for view {view_id}: {found[view_id].name}, {name}", folder)
            found[view_id] = folder / name
    return found


def image_size(path: Path) -> tuple[int, int]:
    """(W, H) from the image header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        raise UserError("corrupt or unreadable image", path) from None


def decode_image(path: Path, expected_wh: tuple[int, int] | None = None) -> np.ndarray:
    """Decode an image file fully -> np.uint8 (H, W, 3) RGB; UserError if corrupt or truncated."""
    if not path.is_file():
        raise UserError("image file is missing", path)
    try:
        with Image.open(path) as im:
            im.load()  # raises on truncated data (PIL decodes lazily)
            arr = np.array(im.convert("RGB"), dtype=np.uint8)  # writable copy
    except UnidentifiedImageError:
        raise UserError("corrupt or truncated image (unknown format)", path) from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise UserError(f"corrupt or truncated image ({exc})", path) from None
    if expected_wh is not None and (arr.shape[1], arr.shape[0]) != tuple(expected_wh):
        raise UserError(
            f"image is {arr.shape[1]}x{arr.shape[0]} px, expected {expected_wh[0]}x{expected_wh[1]}",
            path,
        )
    return arr


# --------------------------------------------------------------------------- manifest
def read_manifest(root: Path) -> dict | None:
    """Parse and check ``manifest.json``; None when absent (plain University-1652 folder)."""
    path = root / "manifest.json"
    if not path.exists():
        return None
    m = read_json(path)
    if not isinstance(m, dict):
        raise UserError("manifest is not a JSON object", path)
    if m.get("format") != FORMAT:
        raise UserError(f"'format' must be '{FORMAT}', got {m.get('format')!r}", path)
    if m.get("format_version") != FORMAT_VERSION:
        raise UserError(f"unsupported format_version {m.get('format_version')!r}", path)
    num_views = m.get("num_views")
    if not _is_int(num_views) or num_views < 1:
        raise UserError(f"'num_views' must be a positive integer, got {num_views!r}", path)
    vp = m.get("viewpoints")
    if vp is not None:
        try:
            grid = ViewpointGrid(
                tuple(float(e) for e in vp["elevations_deg"]), int(vp["azimuths_per_ring"]),
                float(vp.get("distance_m", 110.0)), float(vp.get("fov_deg", 50.0)),
            )
        except (KeyError, TypeError, ValueError):
            raise UserError("'viewpoints' needs elevations_deg and azimuths_per_ring", path) from None
        if grid.num_views != num_views:
            raise UserError(f"viewpoints give {grid.num_views} views, num_views is {num_views}", path)
    splits = m.get("splits")
    if not isinstance(splits, dict):
        raise UserError("'splits' must be an object", path)
    for name, sp in splits.items():
        if check_name(name) or not isinstance(sp, dict):
            raise UserError(f"bad split entry '{name}'", path)
        scenes = sp.get("scenes")
        if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
            raise UserError(f"splits.{name}.scenes must be a list of names", path)
        for s in scenes:
            if problem := check_name(s):
                raise UserError(f"splits.{name}.scenes: {problem}", path)
        px = sp.get("image_px")
        if not (isinstance(px, dict) and all(_is_int(px.get(k)) and px[k] > 0 for k in ("uav", "satellite"))):
            raise UserError(f"splits.{name}.image_px must give positive 'uav' and 'satellite'", path)
        unavailable = sp.get("unavailable_views", {})
        if not isinstance(unavailable, dict):
            raise UserError(f"splits.{name}.unavailable_views must be an object", path)
        for s, ids in unavailable.items():
            if s not in scenes:
                raise UserError(f"splits.{name}.unavailable_views: unknown scene '{s}'", path)
            if not (isinstance(ids, list) and all(_is_int(v) and 1 <= v <= num_views for v in ids)):
                raise UserError(f"splits.{name}.unavailable_views.{s}: view ids must be in 1..{num_views}", path)
    checksums = m.get("checksums", {})
    if not isinstance(checksums, dict) or not all(isinstance(v, str) for v in checksums.values()):
        raise UserError("'checksums' must map paths to sha256 strings", path)
    for rel in checksums:
        if problem := check_relative_path(root, rel):
            raise UserError(f"checksums: {problem}", path)
    return m


# --------------------------------------------------------------------------- the reader
class GeoDataset:
    """One split of a dataset on disk (SPEC §3).

    Attributes: ``root``, ``split``, ``scenes`` (list[str]), ``targets`` (list[Target]),
    ``episodes`` (list[Episode]), ``num_views`` (M), ``manifest`` (dict or None), ``grid``
    (ViewpointGrid: from the manifest, else the default 3 x 18 when M = 54, else None).

    With a manifest, every listed scene must have its satellite image and every view not in
    ``unavailable_views`` must exist.  Without one (a real University-1652 folder), the scenes
    are those of ``annotations.jsonl``, M is the length of its ``views`` lists (54 if empty) and
    a view file that does not exist is unavailable (masked).  Any problem raises UserError
    naming the file (and line); ``validate=False`` skips the range and reference checks.
    """

    def __init__(self, root: str | Path, split: str, validate: bool = True, *, _problems=None):
        self.root = Path(root)
        self.split = split
        self._validate = validate
        self._problems = _problems
        if not self.root.is_dir():
            raise UserError("dataset folder does not exist", self.root)
        if problem := check_name(split):
            raise UserError(f"split: {problem}", self.root)
        self.manifest = read_manifest(self.root)
        self.split_dir = self.root / split
        if self.manifest is not None and split not in self.manifest["splits"]:
            have = ", ".join(self.manifest["splits"]) or "none"
            raise UserError(f"no split '{split}' in the manifest (have: {have})", self.root / "manifest.json")
        if not (self.split_dir / "annotations.jsonl").is_file():
            raise UserError(f"no split '{split}' (annotations.jsonl missing)", self.split_dir)

        rows = read_jsonl(self.split_dir / "annotations.jsonl")
        if self.manifest is not None:
            self.num_views = self.manifest["num_views"]
            self.scenes = list(self.manifest["splits"][split]["scenes"])
        else:
            views0 = rows[0].get("views") if rows else None
            self.num_views = len(views0) if isinstance(views0, list) and views0 else DEFAULT_NUM_VIEWS
            # unsafe names are reported with their line when the lines are parsed
            names = dict.fromkeys(r["scene"] for r in rows if isinstance(r.get("scene"), str))
            self.scenes = [s for s in names if check_name(s) is None]
        self.grid = self._grid()
        self._scene_set = set(self.scenes)
        self._index_files()
        self._rejected: set = set()  # (scene, target) of rejected lines, when collecting
        self.targets = self._parse_lines(rows, self.split_dir / "annotations.jsonl", self._parse_target)
        self._targets = {}
        for t in self.targets:
            self._targets[(t.scene, t.target)] = t
        self._check_duplicates(self.targets, lambda t: (t.scene, t.target), "annotations.jsonl", "target")
        self.episodes = self._read_episodes()

    # -- construction -----------------------------------------------------------------
    def _fail(self, exc: UserError) -> None:
        """Raise ``exc``, or record it when collecting every problem (``check_dataset``)."""
        if self._problems is None:
            raise exc
        self._problems.append(str(exc))

    def _problem(self, message: str, path: Path, line: int | None = None) -> None:
        self._fail(UserError(message, path, line))

    def _grid(self) -> ViewpointGrid | None:
        vp = (self.manifest or {}).get("viewpoints")
        if vp is not None:
            return ViewpointGrid(
                tuple(float(e) for e in vp["elevations_deg"]), int(vp["azimuths_per_ring"]),
                float(vp.get("distance_m", 110.0)), float(vp.get("fov_deg", 50.0)),
            )
        return ViewpointGrid() if self.num_views == DEFAULT_NUM_VIEWS else None

    def _index_files(self) -> None:
        """Find every scene's satellite and view files; build availability masks and sizes."""
        m = self.num_views
        self._sat_path: dict[str, Path | None] = {}
        self._view_paths: dict[str, dict[int, Path]] = {}
        self._available: dict[str, np.ndarray] = {}
        self._sat_wh: dict[str, tuple[int, int] | None] = {}
        self._uav_wh: dict[str, tuple[int, int] | None] = {}
        sp = self.manifest["splits"][self.split] if self.manifest else None
        unavailable = sp.get("unavailable_views", {}) if sp else {}
        for scene in self.scenes:
            sat_dir = self.split_dir / "satellite" / scene
            drone_dir = self.split_dir / "drone" / scene
            for folder in (sat_dir, drone_dir):
                if folder.exists() and check_relative_path(self.root, str(folder.relative_to(self.root))):
                    self._problem("folder leaves the dataset root (symlink?)", folder)
            sat = find_image(sat_dir, scene)
            self._sat_path[scene] = sat
            if sat is None:
                self._problem(f"satellite image of scene '{scene}' is missing", sat_dir / f"{scene}.png")
            views = {}
            if not drone_dir.is_dir():
                self._problem(f"view folder of scene '{scene}' is missing", drone_dir)
            else:
                try:
                    views = list_views(drone_dir)
                except UserError as exc:
                    self._fail(exc)
            avail = np.zeros(m, dtype=np.bool_)
            for v in views:
                if 1 <= v <= m:
                    avail[v - 1] = True
            if sp is not None:
                declared = np.ones(m, dtype=np.bool_)
                declared[[v - 1 for v in unavailable.get(scene, [])]] = False
                missing = np.flatnonzero(declared & ~avail) + 1
                if drone_dir.is_dir() and missing.size:
                    names = ", ".join(f"image-{v:02d}" for v in missing[:5])
                    more = f" (+{missing.size - 5} more)" if missing.size > 5 else ""
                    self._problem(f"view file listed but missing: {names}{more}", drone_dir)
                avail &= declared
                self._sat_wh[scene] = (sp["image_px"]["satellite"],) * 2
                self._uav_wh[scene] = (sp["image_px"]["uav"],) * 2
            else:
                first = next((views[v] for v in sorted(views) if 1 <= v <= m), None)
                self._sat_wh[scene] = self._header_size(sat)
                self._uav_wh[scene] = self._header_size(first)
            self._view_paths[scene] = views
            self._available[scene] = avail

    def _header_size(self, path: Path | None) -> tuple[int, int] | None:
        if path is None:
            return None
        try:
            return image_size(path)
        except UserError as exc:
            self._fail(exc)
            return None

    def _parse_lines(self, rows: list[dict], path: Path, parse) -> list:
        out = []
        lines = _line_numbers(path)
        for i, row in enumerate(rows):
            try:
                out.append(parse(row))
            except _LineError as exc:
                self._problem(str(exc), path, lines[i])
                self._rejected.add((row.get("scene"), row.get("target")))
        return out

    def _check_duplicates(self, items, key, filename: str, what: str) -> None:
        seen = set()
        for item in items:
            k = key(item)
            if k in seen:
                self._problem(f"duplicate {what} {k}", self.split_dir / filename)
            seen.add(k)

    def _scene_of(self, row: dict) -> str:
        scene = _get(row, "scene", lambda v: isinstance(v, str), "a string")
        if problem := check_name(scene):
            raise _LineError(f"scene: {problem}")
        if scene not in self._scene_set:
            raise _LineError(f"unknown scene '{scene}'")
        return scene

    def _parse_target(self, row: dict) -> Target:
        m = self.num_views
        scene = self._scene_of(row)
        target = _get(row, "target", lambda v: _is_int(v) and v >= 0, "a non-negative integer")
        sat_box = np.asarray(_get(row, "sat_box", _numbers(4), "[x0, y0, x1, y1]"), np.float64)
        text = _get(row, "text", lambda v: isinstance(v, str), "a string", required=False) or ""
        views = _get(row, "views", _list_of(m, _numbers(4)), f"a list of {m} [cx, cy, w, h] or null")
        vis = _get(row, "visibility", _list_of(m, _is_num), f"a list of {m} numbers")
        points = _get(row, "points", _list_of(m, _numbers(2)), f"a list of {m} [x, y] or null")
        if any(v is None for v in vis):
            raise _LineError("'visibility' entries may not be null")
        shape = _get(row, "shape", lambda v: isinstance(v, str), "a string", required=False)
        colour = _get(row, "colour", lambda v: isinstance(v, str), "a string", required=False)
        looks = _get(row, "lookalike_sat_boxes", lambda v: isinstance(v, list) and all(_numbers(4)(b) for b in v),
                     "a list of [x0, y0, x1, y1]", required=False)
        vis = np.asarray(vis, np.float64)
        looks = np.asarray(looks, np.float64).reshape(-1, 4) if looks is not None else None
        view_boxes = [None if b is None else np.asarray(b, np.float64) for b in views]
        if self._validate:
            self._check_target(scene, sat_box, view_boxes, vis, points, looks)
        return Target(scene, target, sat_box, text, view_boxes, vis,
                      [None if p is None else (float(p[0]), float(p[1])) for p in points],
                      shape, colour, looks)

    def _check_target(self, scene, sat_box, view_boxes, vis, points, looks) -> None:
        sat_wh = self._sat_wh.get(scene)
        if sat_wh is not None:
            if not is_inside(sat_box, *sat_wh):
                raise _LineError(f"sat_box {sat_box.tolist()} is not a box inside the {sat_wh[0]}x{sat_wh[1]} satellite image")
            if looks is not None and looks.size and not is_inside(looks, *sat_wh).all():
                raise _LineError("a lookalike_sat_boxes box is not inside the satellite image")
        if ((vis < 0) | (vis > 1)).any():
            raise _LineError(f"visibility of view {int(np.argmax((vis < 0) | (vis > 1))) + 1} outside 0..1")
        for v, b in enumerate(view_boxes, start=1):
            if b is not None and not (b[2] >= 0 and b[3] >= 0 and is_inside(cxcywh_to_xyxy(b), 1.0, 1.0)):
                raise _LineError(f"box of view {v} {b.tolist()} is not a normalized cxcywh box inside the image")
        uav_wh = self._uav_wh.get(scene)
        if uav_wh is not None:
            for v, p in enumerate(points, start=1):
                if p is not None and not (0 <= p[0] <= uav_wh[0] and 0 <= p[1] <= uav_wh[1]):
                    raise _LineError(f"point of view {v} {p} is outside the {uav_wh[0]}x{uav_wh[1]} view")

    def _read_episodes(self) -> list[Episode]:
        path = self.split_dir / "episodes.jsonl"
        if not path.is_file():
            if self.manifest is not None:
                self._problem("file is missing", path)
            return []
        episodes = self._parse_lines(read_jsonl(path), path, self._parse_episode)
        self._check_duplicates(episodes, lambda e: e.episode, "episodes.jsonl", "episode")
        return episodes

    def _parse_episode(self, row: dict) -> Episode:
        m = self.num_views
        episode = _get(row, "episode", lambda v: _is_int(v) and v >= 0, "a non-negative integer")
        scene = self._scene_of(row)
        target = _get(row, "target", _is_int, "an integer")
        view = _get(row, "initial_view", lambda v: _is_int(v) and 1 <= v <= m, f"a view id in 1..{m}")
        point = _get(row, "point", _numbers(2), "[x, y]", required=False)
        box = _get(row, "box", _numbers(4), "[x0, y0, x1, y1]", required=False)
        text = _get(row, "text", lambda v: isinstance(v, str), "a string", required=False)
        box = np.asarray(box, np.float64) if box is not None else None
        if self._validate:
            # a target whose own line was rejected is reported there, not again here
            if (scene, target) not in self._targets and (scene, target) not in self._rejected:
                raise _LineError(f"unknown target {target} of scene '{scene}'")
            if not self._available[scene][view - 1]:
                raise _LineError(f"initial_view {view} is unavailable in scene '{scene}'")
            uav_wh = self._uav_wh.get(scene)
            if uav_wh is not None:
                if point is not None and not (0 <= point[0] <= uav_wh[0] and 0 <= point[1] <= uav_wh[1]):
                    raise _LineError(f"point {point} is outside the {uav_wh[0]}x{uav_wh[1]} view")
                if box is not None and not is_inside(box, *uav_wh):
                    raise _LineError(f"box {box.tolist()} is not a box inside the {uav_wh[0]}x{uav_wh[1]} view")
        return Episode(episode, scene, target, view,
                       None if point is None else (float(point[0]), float(point[1])), box, text)

    # -- public API ---------------------------------------------------------------------
    def _known(self, scene: str) -> None:
        if scene not in self._scene_set:
            raise UserError(f"no scene '{scene}' in split '{self.split}'", self.split_dir)

    def target(self, scene: str, target_id: int) -> Target:
        self._known(scene)
        try:
            return self._targets[(scene, target_id)]
        except KeyError:
            raise UserError(f"no target {target_id} in scene '{scene}'", self.split_dir) from None

    def targets_of(self, scene: str) -> list[Target]:
        """The targets of ``scene`` in file order."""
        self._known(scene)
        return [t for t in self.targets if t.scene == scene]

    def satellite_path(self, scene: str) -> Path:
        self._known(scene)
        path = self._sat_path.get(scene)
        if path is None:
            raise UserError(f"satellite image of scene '{scene}' is missing",
                            self.split_dir / "satellite" / scene / f"{scene}.png")
        return path

    def view_path(self, scene: str, view_id: int) -> Path:
        """File of an available view; UserError for an unknown scene or unavailable view."""
        self._known(scene)
        if not (_is_int(view_id) and 1 <= view_id <= self.num_views):
            raise UserError(f"view id {view_id} outside 1..{self.num_views}", self.split_dir / "drone" / scene)
        if not self._available[scene][view_id - 1]:
            raise UserError(f"view {view_id} of scene '{scene}' is unavailable", self.split_dir / "drone" / scene)
        return self._view_paths[scene][view_id]

    def load_satellite(self, scene: str) -> np.ndarray:
        """-> np.uint8 (S, S, 3) RGB."""
        return decode_image(self.satellite_path(scene), self._sat_wh.get(scene))

    def load_view(self, scene: str, view_id: int) -> np.ndarray:
        """-> np.uint8 (U, U, 3) RGB of an available view."""
        return decode_image(self.view_path(scene, view_id), self._uav_wh.get(scene))

    def available_views(self, scene: str) -> np.ndarray:
        """-> np.bool_ (M,), index ``view_id - 1``; False = declared unavailable or no file."""
        self._known(scene)
        return self._available[scene].copy()

    def uav_size(self, scene: str) -> tuple[int, int] | None:
        """(W, H) of the scene's UAV views (None if it has none)."""
        self._known(scene)
        return self._uav_wh.get(scene)

    def __repr__(self) -> str:
        return (f"GeoDataset({str(self.root)!r}, {self.split!r}: {len(self.scenes)} scenes, "
                f"{len(self.targets)} targets, {len(self.episodes)} episodes, M={self.num_views})")


def _line_numbers(path: Path) -> list[int]:
    """1-based line number of each non-blank line (the rows ``read_jsonl`` returns)."""
    with open(path, encoding="utf-8") as f:
        return [i for i, line in enumerate(f, start=1) if line.strip()]


# --------------------------------------------------------------------------- torch views
def to_tensor(image: np.ndarray) -> torch.Tensor:
    """np.uint8 (H, W, 3) -> float32 (3, H, W) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


class TargetViewDataset(torch.utils.data.Dataset):
    """Stage-0 training samples: every (scene, target, view id) with the view available and
    visibility >= ``min_visibility``.  Items are dicts (``torch.utils.data.default_collate``
    batches them):

    * ``view`` float32 (3, U, U), ``satellite`` float32 (3, S, S), both in [0, 1];
    * ``sat_box`` float32 (4,) xyxy satellite pixels;
    * ``view_box`` float32 (4,) normalized cxcywh of the target in the view;
    * ``point`` float32 (2,) UAV pixels on a visible target pixel (the box centre if absent);
    * ``visibility`` float, ``scene`` str, ``target`` int, ``view_id`` int, ``text`` str.
    """

    def __init__(self, ds: GeoDataset, min_visibility: float = 0.15):
        self.ds = ds
        self.samples: list[tuple[str, int, int]] = []
        for t in ds.targets:
            ok = ds.available_views(t.scene) & (t.visibility >= min_visibility)
            ok &= np.array([b is not None for b in t.views])
            self.samples.extend((t.scene, t.target, int(v) + 1) for v in np.flatnonzero(ok))

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        scene, target_id, view_id = self.samples[i]
        t = self.ds.target(scene, target_id)
        view = self.ds.load_view(scene, view_id)
        box = t.views[view_id - 1]
        point = t.points[view_id - 1]
        if point is None:
            point = (box[0] * view.shape[1], box[1] * view.shape[0])
        return {
            "view": to_tensor(view),
            "satellite": to_tensor(self.ds.load_satellite(scene)),
            "sat_box": torch.as_tensor(t.sat_box, dtype=torch.float32),
            "view_box": torch.as_tensor(box, dtype=torch.float32),
            "point": torch.tensor(point, dtype=torch.float32),
            "visibility": float(t.visibility[view_id - 1]),
            "scene": scene,
            "target": target_id,
            "view_id": view_id,
            "text": t.text,
        }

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


NORMALIZED_TOL = 1e-4
"""Slack for normalized boxes read from disk: writers round them (SynthGeo to 5 decimals)."""


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


_NUMBER_TYPES = frozenset((int, float))  # exact types: bool is not a number; finiteness is checked later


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
    return lambda v: type(v) is list and len(v) == n and all(type(x) in _NUMBER_TYPES for x in v)


def _list_of_optional(m: int, n: int) -> Callable[[object], bool]:
    """A list of ``m`` entries, each null or a list of ``n`` numbers."""

    def check(v) -> bool:
        if type(v) is not list or len(v) != m:
            return False
        items = [x for x in v if x is not None]
        return all(type(x) is list and len(x) == n for x in items) and all(
            type(c) in _NUMBER_TYPES for x in items for c in x)

    return check


def _optional_array(items: list, n: int) -> tuple[np.ndarray, np.ndarray]:
    """List of null / n-number lists -> (len, n) float64 (NaN where null) and the present mask."""
    present = np.array([x is not None for x in items], dtype=np.bool_)
    arr = np.full((len(items), n), np.nan)
    if present.any():
        arr[present] = [x for x in items if x is not None]
    return arr, present


def _size(wh) -> str:
    return f"{int(wh[0])}x{int(wh[1])}"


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


def list_views(folder: Path) -> dict[int, str]:
    """View id -> file name for University-1652-style ``image-NN.{png,jpg,jpeg}`` in ``folder``."""
    found: dict[int, str] = {}
    for name in os.listdir(folder):
        stem, ext = os.path.splitext(name)
        if ext.lower() in IMAGE_EXTENSIONS and (match := _VIEW_NAME.fullmatch(stem)):
            view_id = int(match.group(1))
            if view_id in found:
                raise UserError(f"two files for view {view_id}: {found[view_id]}, {name}", folder)
            found[view_id] = name
    return found


def image_size(path: Path) -> tuple[int, int]:
    """(W, H) from the image header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return im.size
    except Image.DecompressionBombError as exc:  # a header claiming billions of pixels
        raise UserError(f"image refused ({exc})", path) from None
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        raise UserError("corrupt or unreadable image", path) from None


def decode_image(path: Path, expected_wh: tuple[int, int] | None = None) -> np.ndarray:
    """Decode an image file fully -> np.uint8 (H, W, 3) RGB; UserError if corrupt or truncated."""
    if not path.is_file():
        raise UserError("image file is missing", path)
    try:
        with Image.open(path) as im:
            # the header's size, before decoding: a wrong (or absurd) size never gets decoded
            if expected_wh is not None and tuple(im.size) != tuple(expected_wh):
                raise UserError(f"image is {im.size[0]}x{im.size[1]} px, expected "
                                f"{expected_wh[0]}x{expected_wh[1]}", path)
            im.load()  # raises on truncated data (PIL decodes lazily)
            arr = np.array(im.convert("RGB"), dtype=np.uint8)  # writable copy
    except UnidentifiedImageError:
        raise UserError("corrupt or truncated image (unknown format)", path) from None
    except Image.DecompressionBombError as exc:
        raise UserError(f"image refused ({exc})", path) from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise UserError(f"corrupt or truncated image ({exc})", path) from None
    return arr


# --------------------------------------------------------------------------- manifest
def grid_from_manifest(vp: dict) -> ViewpointGrid:
    """The ViewpointGrid of a manifest's ``viewpoints`` entry."""
    return ViewpointGrid(
        tuple(float(e) for e in vp["elevations_deg"]), int(vp["azimuths_per_ring"]),
        float(vp.get("distance_m", 110.0)), float(vp.get("fov_deg", 50.0)),
    )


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
            grid = grid_from_manifest(vp)
        except (KeyError, TypeError, ValueError, AttributeError):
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
        if len(set(scenes)) != len(scenes):
            raise UserError(f"splits.{name}.scenes lists a scene twice", path)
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
    ``_problems`` (for ``check_dataset``): a list that collects the problems instead, each
    bad line left out.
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
        self.targets = self._read_targets(rows)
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
            return grid_from_manifest(vp)
        return ViewpointGrid() if self.num_views == DEFAULT_NUM_VIEWS else None

    def _index_files(self) -> None:
        """Find every scene's satellite and view files; build availability masks and sizes."""
        m = self.num_views
        self._sat_path: dict[str, Path | None] = {}
        self._view_paths: dict[str, dict[int, str]] = {}
        self._available: dict[str, np.ndarray] = {}
        self._sat_wh: dict[str, tuple[int, int] | None] = {}
        self._uav_wh: dict[str, tuple[int, int] | None] = {}
        sp = self.manifest["splits"][self.split] if self.manifest else None
        root_real = os.path.realpath(self.root) + os.sep
        unavailable = sp.get("unavailable_views", {}) if sp else {}
        for scene in self.scenes:
            sat_dir = self.split_dir / "satellite" / scene
            drone_dir = self.split_dir / "drone" / scene
            for folder in (sat_dir, drone_dir):
                if not os.path.realpath(folder).startswith(root_real):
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
                first = next((drone_dir / views[v] for v in sorted(views) if 1 <= v <= m), None)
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

    def _parse_lines(self, rows: list[dict], path: Path, parse) -> tuple[list, list[int]]:
        """Parse each row; a bad one is reported with its line and left out.

        Returns the parsed items and their 1-based line numbers."""
        out, out_lines = [], []
        lines = _line_numbers(path)
        for i, row in enumerate(rows):
            try:
                out.append(parse(row))
                out_lines.append(lines[i])
            except _LineError as exc:
                self._reject(row, str(exc), path, lines[i])
        return out, out_lines

    def _reject(self, row: dict, message: str, path: Path, line: int) -> None:
        self._problem(message, path, line)
        self._rejected.add((row.get("scene"), row.get("target")))

    def _report_lines(self, problems: dict[int, str], items: list, lines: list[int], path: Path) -> list:
        """Report flagged items (index -> first problem) in line order; return the others."""
        for i in sorted(problems):
            item = items[i]
            self._reject({"scene": item.scene, "target": item.target}, problems[i], path, lines[i])
        return [x for i, x in enumerate(items) if i not in problems]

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

    def _read_targets(self, rows: list[dict]) -> list[Target]:
        path = self.split_dir / "annotations.jsonl"
        parsed, lines = self._parse_lines(rows, path, self._parse_target)
        targets = [p[0] for p in parsed]
        if self._validate and parsed:
            targets = self._report_lines(self._check_targets(parsed), targets, lines, path)
        return targets

    def _parse_target(self, row: dict) -> tuple[Target, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Types and lengths of one line -> (Target, views (M, 4) NaN-filled, present (M,),
        points (M, 2) NaN-filled, present (M,))."""
        m = self.num_views
        scene = self._scene_of(row)
        target = _get(row, "target", lambda v: _is_int(v) and v >= 0, "a non-negative integer")
        sat_box = np.array(_get(row, "sat_box", _numbers(4), "[x0, y0, x1, y1]"), np.float64)
        text = _get(row, "text", lambda v: isinstance(v, str), "a string", required=False) or ""
        views = _get(row, "views", _list_of_optional(m, 4), f"a list of {m} [cx, cy, w, h] or null")
        vis = _get(row, "visibility", _numbers(m), f"a list of {m} numbers")
        points = _get(row, "points", _list_of_optional(m, 2), f"a list of {m} [x, y] or null")
        shape = _get(row, "shape", lambda v: isinstance(v, str), "a string", required=False)
        colour = _get(row, "colour", lambda v: isinstance(v, str), "a string", required=False)
        looks = _get(row, "lookalike_sat_boxes", lambda v: type(v) is list and all(_numbers(4)(b) for b in v),
                     "a list of [x0, y0, x1, y1]", required=False)
        looks = np.array(looks, np.float64).reshape(-1, 4) if looks is not None else None
        view_arr, view_ok = _optional_array(views, 4)
        point_arr, point_ok = _optional_array(points, 2)
        t = Target(scene, target, sat_box, text,
                   [view_arr[i] if ok else None for i, ok in enumerate(view_ok)],
                   np.array(vis, np.float64),
                   [(float(p[0]), float(p[1])) if p is not None else None for p in points],
                   shape, colour, looks)
        return t, view_arr, view_ok, point_arr, point_ok

    def _check_targets(self, parsed: list) -> dict[int, str]:
        """Ranges of all annotation lines at once -> {index: its first problem}."""
        targets = [p[0] for p in parsed]
        nan2 = (np.nan, np.nan)
        sat_wh = np.array([self._sat_wh.get(t.scene) or nan2 for t in targets], np.float64)
        uav_wh = np.array([self._uav_wh.get(t.scene) or nan2 for t in targets], np.float64)
        sat_known, uav_known = np.isfinite(sat_wh[:, 0]), np.isfinite(uav_wh[:, 0])
        sat = np.stack([t.sat_box for t in targets])
        vis = np.stack([t.visibility for t in targets])
        views, view_ok = np.stack([p[1] for p in parsed]), np.stack([p[2] for p in parsed])
        points, point_ok = np.stack([p[3] for p in parsed]), np.stack([p[4] for p in parsed])
        problems: dict[int, str] = {}

        def flag(bad: np.ndarray, message: Callable[[int], str]) -> None:
            for i in np.flatnonzero(bad):
                problems.setdefault(int(i), message(int(i)))

        inside = is_inside(sat, sat_wh[:, 0], sat_wh[:, 1])
        flag(~np.isfinite(sat).all(1) | (sat_known & ~inside),
             lambda i: f"sat_box {sat[i].tolist()} is not a box inside the {_size(sat_wh[i])} satellite image")
        owner = np.concatenate([np.full(len(t.lookalike_sat_boxes), i) for i, t in enumerate(targets)
                                if t.lookalike_sat_boxes is not None] or [np.zeros(0, int)])
        if owner.size:
            looks = np.concatenate([t.lookalike_sat_boxes for t in targets if t.lookalike_sat_boxes is not None])
            ok = np.isfinite(looks).all(1) & (~sat_known[owner] | is_inside(looks, *sat_wh[owner].T))
            bad = np.zeros(len(targets), np.bool_)
            bad[owner[~ok]] = True
            flag(bad, lambda i: "a lookalike_sat_boxes box is not inside the satellite image")
        bad_vis = ~np.isfinite(vis) | (vis < 0) | (vis > 1)
        flag(bad_vis.any(1), lambda i: f"visibility of view {int(np.argmax(bad_vis[i])) + 1} outside 0..1")
        box_ok = (np.isfinite(views).all(-1) & (views[..., 2] >= 0) & (views[..., 3] >= 0)
                  # 1e-4: boxes are stored rounded (5 decimals), so a box touching the border
                  # may overshoot it by a rounding step
                  & is_inside(cxcywh_to_xyxy(views), 1.0, 1.0, tol=NORMALIZED_TOL))
        bad_box = view_ok & ~box_ok
        flag(bad_box.any(1), lambda i: (f"box of view {int(np.argmax(bad_box[i])) + 1} "
                                        f"{views[i, np.argmax(bad_box[i])].tolist()} is not a normalized "
                                        "cxcywh box inside the image"))
        x, y = points[..., 0], points[..., 1]
        w, h = uav_wh[:, None, 0], uav_wh[:, None, 1]
        pt_in = (x >= 0) & (x <= w) & (y >= 0) & (y <= h)
        bad_pt = point_ok & (~np.isfinite(points).all(-1) | (uav_known[:, None] & ~pt_in))
        flag(bad_pt.any(1), lambda i: (f"point of view {int(np.argmax(bad_pt[i])) + 1} "
                                       f"{points[i, np.argmax(bad_pt[i])].tolist()} is outside the "
                                       f"{_size(uav_wh[i])} view"))
        return problems

    def _read_episodes(self) -> list[Episode]:
        path = self.split_dir / "episodes.jsonl"
        if not path.is_file():
            if self.manifest is not None:
                self._problem("file is missing", path)
            return []
        episodes, lines = self._parse_lines(read_jsonl(path), path, self._parse_episode)
        if self._validate and episodes:
            episodes = self._report_lines(self._check_episodes(episodes), episodes, lines, path)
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
        return Episode(episode, scene, target, view,
                       None if point is None else (float(point[0]), float(point[1])),
                       None if box is None else np.array(box, np.float64), text)

    def _check_episodes(self, episodes: list[Episode]) -> dict[int, str]:
        """References and prompt ranges of all episode lines -> {index: its first problem}."""
        problems: dict[int, str] = {}
        for i, e in enumerate(episodes):
            key = (e.scene, e.target)
            # a target whose own line was rejected is reported there, not again here
            if key not in self._targets and key not in self._rejected:
                problems[i] = f"unknown target {e.target} of scene '{e.scene}'"
            elif not self._available[e.scene][e.initial_view - 1]:
                problems[i] = f"initial_view {e.initial_view} is unavailable in scene '{e.scene}'"
        nan2 = (np.nan, np.nan)
        uav_wh = np.array([self._uav_wh.get(e.scene) or nan2 for e in episodes], np.float64)
        known = np.isfinite(uav_wh[:, 0])
        point = np.array([e.point if e.point is not None else nan2 for e in episodes], np.float64)
        has_point = np.array([e.point is not None for e in episodes])
        box = np.array([e.box if e.box is not None else (np.nan,) * 4 for e in episodes], np.float64)
        has_box = np.array([e.box is not None for e in episodes])
        pt_in = ((point[:, 0] >= 0) & (point[:, 0] <= uav_wh[:, 0])
                 & (point[:, 1] >= 0) & (point[:, 1] <= uav_wh[:, 1]))
        bad_point = has_point & (~np.isfinite(point).all(1) | (known & ~pt_in))
        bad_box = has_box & (~np.isfinite(box).all(1) | (known & ~is_inside(box, uav_wh[:, 0], uav_wh[:, 1])))
        for i in np.flatnonzero(bad_point):
            problems.setdefault(int(i), f"point {list(episodes[i].point)} is outside the {_size(uav_wh[i])} view")
        for i in np.flatnonzero(bad_box):
            problems.setdefault(int(i), f"box {box[i].tolist()} is not a box inside the {_size(uav_wh[i])} view")
        return problems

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
        return self.split_dir / "drone" / scene / self._view_paths[scene][view_id]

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
    """Stage-0 training samples: every (scene, target, view id) with the view available,
    visibility >= ``min_visibility`` and a box or a point of the target in the view.  Items are dicts (``torch.utils.data.default_collate``
    batches them):

    * ``view`` float32 (3, U, U), ``satellite`` float32 (3, S, S), both in [0, 1];
    * ``sat_box`` float32 (4,) xyxy satellite pixels;
    * ``view_box`` float32 (4,) normalized cxcywh of the target in the view (NaN if unknown);
    * ``point`` float32 (2,) UAV pixels on a visible target pixel (the box centre if absent);
    * ``visibility`` float, ``scene`` str, ``target`` int, ``view_id`` int, ``text`` str.
    """

    def __init__(self, ds: GeoDataset, min_visibility: float = 0.15, cache_bytes: int = 3 << 30):
        self.ds = ds
        # decoded uint8 images are kept up to ``cache_bytes``: each satellite serves ~140
        # samples of its scene in ``demo`` and each view several, and PNG decoding was a
        # third of a stage-0 training step (the demo's ~110k views and 2k satellites need
        # ~1.4 GB)
        self._images: dict[tuple[str, int], np.ndarray] = {}
        self.cache_bytes = cache_bytes
        self._cached_bytes = 0
        self.samples: list[tuple[str, int, int]] = []
        for t in ds.targets:
            ok = ds.available_views(t.scene) & (t.visibility >= min_visibility)
            ok &= np.array([b is not None or p is not None for b, p in zip(t.views, t.points, strict=True)])
            self.samples.extend((t.scene, t.target, int(v) + 1) for v in np.flatnonzero(ok))

    def __len__(self) -> int:
        return len(self.samples)

    def _cached(self, scene: str, view_id: int) -> np.ndarray:
        """Image ``view_id`` of ``scene`` (0 = the satellite), decoded once while the budget lasts."""
        image = self._images.get((scene, view_id))
        if image is None:
            image = self.ds.load_satellite(scene) if view_id == 0 else self.ds.load_view(scene, view_id)
            if self._cached_bytes + image.nbytes <= self.cache_bytes:
                self._images[(scene, view_id)] = image
                self._cached_bytes += image.nbytes
        return image

    def satellite(self, scene: str) -> np.ndarray:
        """(S, S, 3) uint8 satellite of ``scene`` (cached)."""
        return self._cached(scene, 0)

    def view(self, scene: str, view_id: int) -> np.ndarray:
        """(U, U, 3) uint8 drone view ``view_id`` (1-based) of ``scene`` (cached)."""
        return self._cached(scene, view_id)

    def __getitem__(self, i: int) -> dict:
        scene, target_id, view_id = self.samples[i]
        t = self.ds.target(scene, target_id)
        view = self.view(scene, view_id)
        box = t.views[view_id - 1]
        point = t.points[view_id - 1]
        if point is None:
            point = (box[0] * view.shape[1], box[1] * view.shape[0])
        return {
            "view": to_tensor(view),
            "satellite": to_tensor(self.satellite(scene)),
            "sat_box": torch.as_tensor(t.sat_box, dtype=torch.float32),
            "view_box": torch.as_tensor(box if box is not None else [np.nan] * 4, dtype=torch.float32),
            "point": torch.tensor(point, dtype=torch.float32),
            "visibility": float(t.visibility[view_id - 1]),
            "scene": scene,
            "target": target_id,
            "view_id": view_id,
            "text": t.text,
        }

"""The dataset reader (SPEC §3, docs/interfaces.md), shared by SynthGeo and real data.

``GeoDataset(root, split)`` parses ``manifest.json`` (optional for real University-1652
folders), ``<split>/annotations.jsonl`` and ``<split>/episodes.jsonl``, checks them cheaply
(schema, ranges, boxes inside images, references, files present, paths inside the root) and
loads images lazily as read-only ``np.uint8 (H, W, 3)`` RGB, each decoded once per process
(:mod:`activegeo.data.image_cache`).  The layout is :mod:`activegeo.data.layout`,
the line and manifest schema :mod:`activegeo.data.schema`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from activegeo.data.image_cache import DECODED
from activegeo.data.layout import (
    DEFAULT_NUM_VIEWS,
    check_name,
    find_image,
    image_size,
    list_views,
)
from activegeo.data.pixel_store import PixelStore
from activegeo.data.schema import (
    Episode,
    LineError,
    Target,
    _get,
    _is_int,
    _list_of_optional,
    _numbers,
    _optional_array,
    _size,
    check_targets,
    grid_from_manifest,
    read_manifest,
)
from activegeo.geometry.boxes import is_inside
from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_jsonl

__all__ = ["Episode", "GeoDataset", "Target"]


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
        self._pixels = PixelStore.of_dataset(self.root)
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
            except LineError as exc:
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
            raise LineError(f"scene: {problem}")
        if scene not in self._scene_set:
            raise LineError(f"unknown scene '{scene}'")
        return scene

    def _read_targets(self, rows: list[dict]) -> list[Target]:
        path = self.split_dir / "annotations.jsonl"
        parsed, lines = self._parse_lines(rows, path, self._parse_target)
        targets = [p[0] for p in parsed]
        if self._validate and parsed:
            targets = self._report_lines(check_targets(parsed, self._sat_wh, self._uav_wh), targets, lines, path)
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
        """-> read-only np.uint8 (S, S, 3) RGB."""
        return DECODED.load(self.satellite_path(scene), self._sat_wh.get(scene), self._pixels)

    def load_view(self, scene: str, view_id: int) -> np.ndarray:
        """-> read-only np.uint8 (U, U, 3) RGB of an available view."""
        return DECODED.load(self.view_path(scene, view_id), self._uav_wh.get(scene), self._pixels)

    def available_views(self, scene: str) -> np.ndarray:
        """-> np.bool_ (M,), index ``view_id - 1``; False = declared unavailable or no file."""
        self._known(scene)
        return self._available[scene].copy()

    def uav_size(self, scene: str) -> tuple[int, int] | None:
        """(W, H) of the scene's UAV views (None if it has none)."""
        self._known(scene)
        return self._uav_wh.get(scene)

    def satellite_size(self, scene: str) -> tuple[int, int] | None:
        """(W, H) of the scene's satellite image (None if unknown)."""
        self._known(scene)
        return self._sat_wh.get(scene)

    def __repr__(self) -> str:
        return (f"GeoDataset({str(self.root)!r}, {self.split!r}: {len(self.scenes)} scenes, "
                f"{len(self.targets)} targets, {len(self.episodes)} episodes, M={self.num_views})")


def _line_numbers(path: Path) -> list[int]:
    """1-based line number of each non-blank line (the rows ``read_jsonl`` returns)."""
    with open(path, encoding="utf-8") as f:
        return [i for i, line in enumerate(f, start=1) if line.strip()]

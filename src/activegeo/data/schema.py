"""The schema of a dataset's files (SPEC §3, docs/interfaces.md): the manifest, and the types
of an ``annotations.jsonl`` / ``episodes.jsonl`` line.

Box formats: ``sat_box`` / lookalikes xyxy satellite pixels; per-view ``views`` normalized
cxcywh in the UAV view; episode ``point`` (x, y) and ``box`` xyxy in UAV pixels of the
initial view.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from activegeo.data.layout import FORMAT, FORMAT_VERSION, MANIFEST, RootGuard, check_name
from activegeo.geometry.boxes import cxcywh_to_xyxy, is_inside
from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_json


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
class LineError(Exception):
    """A problem in one value of a line; turned into a UserError naming file and line."""


NORMALIZED_TOL = 1e-4
"""Slack for normalized boxes read from disk: writers round them (SynthGeo to 5 decimals)."""


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


_NUMBER_TYPES = frozenset((int, float))  # exact types: bool is not a number; finiteness is checked later


def _get(row: dict, key: str, check: Callable[[object], bool], what: str, required=True):
    if key not in row or (not required and row[key] is None):
        if required:
            raise LineError(f"missing key '{key}'")
        return None
    value = row[key]
    if not check(value):
        raise LineError(f"'{key}' must be {what}, got {value!r:.60}")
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


# --------------------------------------------------------------------------- manifest
def grid_from_manifest(vp: dict) -> ViewpointGrid:
    """The ViewpointGrid of a manifest's ``viewpoints`` entry."""
    return ViewpointGrid(
        tuple(float(e) for e in vp["elevations_deg"]), int(vp["azimuths_per_ring"]),
        float(vp.get("distance_m", 110.0)), float(vp.get("fov_deg", 50.0)),
    )


def read_manifest(root: Path) -> dict | None:
    """Parse and check ``manifest.json``; None when absent (plain University-1652 folder)."""
    path = root / MANIFEST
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
    guard = RootGuard(root)
    for rel in checksums:
        if problem := guard.problem(rel):
            raise UserError(f"checksums: {problem}", path)
    return m


def check_targets(parsed: list, sat_wh_of: dict, uav_wh_of: dict) -> dict[int, str]:
    """Ranges of all annotation lines at once -> {index: its first problem}.

    ``parsed``: (Target, views, present, points, present) per line; ``*_wh_of``: scene ->
    (W, H) of its satellite / UAV images (None when unknown)."""
    targets = [p[0] for p in parsed]
    nan2 = (np.nan, np.nan)
    sat_wh = np.array([sat_wh_of.get(t.scene) or nan2 for t in targets], np.float64)
    uav_wh = np.array([uav_wh_of.get(t.scene) or nan2 for t in targets], np.float64)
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

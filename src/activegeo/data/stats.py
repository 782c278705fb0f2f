"""Benchmark statistics of a dataset on disk (SPEC §4, ``activegeo data stats``).

Per split, over its episodes (initial visibility taken from the target's annotation):

* ``occluded_share``: share with initial visibility < 0.5 ("occluded" episodes);
* ``recoverable_share``: among occluded, share where some other view has visibility >= 0.8;
* ``fixed_view_success``: among occluded, share where the single fixed view id that does
  best on the train split reaches visibility >= 0.8;
* ``fixed_relative_success``: the same for the best fixed move relative to the initial
  view: (absolute ring or ring offset, azimuth offset);
* ``cheat_nearest_centre_miou`` / ``cheat_random_miou``: mIoU of picking, among the
  target and its look-alikes (same shape and colour), the box nearest the satellite
  centre / a random one (seeded);
* ``sat_box_median_px``: median over targets of the satellite box side ((w + h) / 2).

Every success is a threshold on visibility, never an arg-max over views, so the many
views where visibility saturates at 1.0 cannot change a figure through tie breaking.
The train choice of view / move breaks count ties by the lowest index (reported).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from activegeo.geometry.boxes import iou
from activegeo.utils.io import read_json, read_jsonl

OCCLUDED_BELOW = 0.5
RECOVERED_AT = 0.8


def move_table(rings: int, azimuths: int) -> tuple[np.ndarray, list[str]]:
    """All fixed moves relative to an initial view: ``dest`` (n_moves, M) destination view
    id per initial view id - 1 (0 = off the grid), and a name per move."""
    m = rings * azimuths
    ring0, k0 = np.divmod(np.arange(m), azimuths)
    dest, names = [], []
    for dk in range(azimuths):
        k = (k0 + dk) % azimuths
        for r in range(rings):  # absolute ring
            dest.append(r * azimuths + k + 1)
            names.append(f"ring {r + 1}, azimuth index +{dk}")
        for dr in range(-(rings - 1), rings):  # ring offset
            if dr == 0 and dk == 0:
                continue
            r = ring0 + dr
            dest.append(np.where((r >= 0) & (r < rings), r * azimuths + k + 1, 0))
            names.append(f"ring {dr:+d}, azimuth index +{dk}")
    return np.stack([np.broadcast_to(d, (m,)) for d in dest]), names


def _load(root: Path, split: str, num_views: int):
    """(visibility (E, M), initial view id (E,), sat box (E, 4), candidate boxes per
    episode, target box sides) of a split."""
    anns = read_jsonl(root / split / "annotations.jsonl")
    episodes = read_jsonl(root / split / "episodes.jsonl")
    by_key = {(a["scene"], a["target"]): a for a in anns}
    chosen = [by_key[(e["scene"], e["target"])] for e in episodes]
    vis = np.array([a["visibility"] for a in chosen], float).reshape(len(chosen), num_views)
    init = np.array([e["initial_view"] for e in episodes], int)
    sat = np.array([a["sat_box"] for a in chosen], float).reshape(-1, 4)
    cands = [np.array([a["sat_box"], *a.get("lookalike_sat_boxes", [])], float) for a in chosen]
    boxes = np.array([a["sat_box"] for a in anns], float).reshape(-1, 4)
    sides = ((boxes[:, 2] - boxes[:, 0]) + (boxes[:, 3] - boxes[:, 1])) / 2
    return vis, init, sat, cands, sides


def _share(mask: np.ndarray) -> float | None:
    return float(mask.mean()) if mask.size else None


def compute_stats(root: Path, seed: int = 0) -> dict:
    """``{split: {key: value}}`` for every split of the manifest (None where undefined)."""
    root = Path(root)
    manifest = read_json(root / "manifest.json")
    vp = manifest["viewpoints"]
    rings, azimuths = len(vp["elevations_deg"]), int(vp["azimuths_per_ring"])
    dest, move_names = move_table(rings, azimuths)
    data = {s: _load(root, s, int(manifest["num_views"])) for s in manifest["splits"]}

    fixed_view = fixed_move = None
    if "train" in data and len(data["train"][1]):
        vis, init, *_ = data["train"]
        occ = vis[np.arange(len(init)), init - 1] < OCCLUDED_BELOW
        good = vis[occ] >= RECOVERED_AT                              # (E_occ, M)
        fixed_view = int(np.argmax(good.sum(axis=0))) + 1
        fixed_move = int(np.argmax(_move_success(vis[occ], init[occ], dest).sum(axis=1)))

    rng = np.random.default_rng(seed)
    out = {}
    for split, (vis, init, sat, cands, sides) in data.items():
        n = len(init)
        first = vis[np.arange(n), init - 1] if n else np.zeros(0)
        occ = first < OCCLUDED_BELOW
        others = vis[occ] >= RECOVERED_AT
        others[np.arange(int(occ.sum())), init[occ] - 1] = False
        px = manifest["splits"][split]["image_px"]["satellite"]
        near, rand = [], []
        for gt, c in zip(sat, cands, strict=True):
            centres = (c[:, :2] + c[:, 2:]) / 2
            near.append(iou(c[np.argmin(np.linalg.norm(centres - px / 2, axis=1))], gt))
            rand.append(iou(c[rng.integers(len(c))], gt))
        out[split] = {
            "episodes": n,
            "occluded_share": _share(occ),
            "recoverable_share": _share(others.any(axis=1)),
            "fixed_view_success": (_share(vis[occ, fixed_view - 1] >= RECOVERED_AT)
                                   if fixed_view else None),
            "fixed_relative_success": (
                _share(_move_success(vis[occ], init[occ], dest[fixed_move:fixed_move + 1])[0])
                if fixed_move is not None else None),
            "cheat_nearest_centre_miou": float(np.mean(near)) if n else None,
            "cheat_random_miou": float(np.mean(rand)) if n else None,
            "sat_box_median_px": float(np.median(sides)) if len(sides) else None,
            "fixed_view_id": fixed_view,
            "fixed_move": move_names[fixed_move] if fixed_move is not None else None,
        }
    return out


def _move_success(vis: np.ndarray, init: np.ndarray, dest: np.ndarray) -> np.ndarray:
    """(n_moves, E) bool: the move's destination has visibility >= 0.8 (off-grid: False)."""
    to = dest[:, init - 1]                                            # (n_moves, E)
    padded = np.concatenate([np.zeros((len(vis), 1)), vis], axis=1)   # id 0 = off the grid
    return padded[np.arange(len(vis))[None, :], to] >= RECOVERED_AT

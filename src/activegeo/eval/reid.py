"""Re-identification accuracy: does a model find the prompted target again in another view?

A probe pair is (target, view a, view b) of one scene with the target's visibility >=
``min_visibility`` in both.  Its answer is the target's cell in view b (the cell holding
its visible point; stride-8 grid) and on the satellite (the cell holding its box centre).
Scores are top-1 and within-one-cell (Chebyshev distance <= 1) accuracies against chance
(1 / cells, resp. the mean share of cells within one of the answer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from activegeo.models.reid import point_cell
from activegeo.utils.seeding import derive_seed


@dataclass
class ReidPair:
    scene: str
    target: int
    view_a: int
    view_b: int
    cell_a: int
    cell_b: int
    cell_sat: int
    azimuth_gap_deg: float


def probe_pairs(ds, n: int, seed: int = 0, min_visibility: float = 0.5) -> list[ReidPair]:
    """``n`` seeded pairs (fewer if the split has fewer); cells on ``ds``'s image sizes."""
    g = np.random.default_rng(derive_seed(seed, "reid-pairs"))
    grid = ds.grid
    candidates = []
    for t in ds.targets:
        ok = (ds.available_views(t.scene) & (t.visibility >= min_visibility)
              & np.array([p is not None for p in t.points]))
        views = np.flatnonzero(ok) + 1
        if len(views) >= 2:
            candidates.append((t, views))
    if not candidates:
        return []
    uav_px = ds.uav_size(candidates[0][0].scene)[0]
    sat_px = ds.satellite_size(candidates[0][0].scene)[0]
    gv = (-(-uav_px // 8),) * 2
    gs = (-(-sat_px // 8),) * 2
    pairs = []
    for _ in range(n):
        t, views = candidates[int(g.integers(len(candidates)))]
        a, b = (int(v) for v in g.choice(views, size=2, replace=False))
        box = t.sat_box
        gap = abs(grid.azimuth_deg(a) - grid.azimuth_deg(b)) % 360.0 if grid else float("nan")
        pairs.append(ReidPair(t.scene, t.target, a, b, point_cell(t.points[a - 1], uav_px, gv),
                              point_cell(t.points[b - 1], uav_px, gv),
                              point_cell(((box[0] + box[2]) / 2, (box[1] + box[3]) / 2), sat_px, gs),
                              min(gap, 360.0 - gap)))
    return pairs


def near(pred: np.ndarray, truth: np.ndarray, side: int) -> np.ndarray:
    """Row-major cells on a ``side`` x ``side`` grid: True where Chebyshev distance <= 1."""
    return (np.abs(pred // side - truth // side) <= 1) & (np.abs(pred % side - truth % side) <= 1)


def chance_near(side: int) -> float:
    """Mean share of a ``side`` x ``side`` grid's cells within one cell of a uniform answer."""
    counts = [min(r + 1, side - 1) - max(r - 1, 0) + 1 for r in range(side)]
    return float(np.mean(counts) ** 2 / side**2)


def on_box(pred: np.ndarray, boxes: np.ndarray, px: int, side: int, margin_cells: float = 0.5) -> np.ndarray:
    """Row-major cells (B,) of a ``side`` x ``side`` grid over a ``px``-side image, boxes (B, 4)
    xyxy pixels (NaN = none) -> (B,) bool: the cell's centre lies inside its box grown by
    ``margin_cells`` cells on every side (the cell overlaps the object, not only its point)."""
    cell = px / side
    cx, cy = (pred % side + 0.5) * cell, (pred // side + 0.5) * cell
    m = margin_cells * cell
    b = np.asarray(boxes, float).reshape(-1, 4)
    return (cx >= b[:, 0] - m) & (cx <= b[:, 2] + m) & (cy >= b[:, 1] - m) & (cy <= b[:, 3] + m)


def score(pred: np.ndarray, truth: np.ndarray, side: int) -> dict:
    """{top1, within1, chance_top1, chance_within1} of predicted vs true cells."""
    return {"top1": float(np.mean(pred == truth)), "within1": float(np.mean(near(pred, truth, side))),
            "chance_top1": 1.0 / side**2, "chance_within1": chance_near(side)}


@torch.no_grad()
def nearest_neighbour_cells(embed, images_a: torch.Tensor, cells_a: torch.Tensor,
                            images_b: torch.Tensor) -> np.ndarray:
    """``embed`` maps images (B, 3, H, W) to (B, N, e) features; for each row, the cell of
    image b whose feature has the highest cosine with image a's feature at ``cells_a``."""
    fa = torch.nn.functional.normalize(embed(images_a).float(), dim=-1)
    fb = torch.nn.functional.normalize(embed(images_b).float(), dim=-1)
    query = fa[torch.arange(len(cells_a)), cells_a]  # (B, e)
    return torch.einsum("be,bne->bn", query, fb).argmax(dim=1).cpu().numpy()

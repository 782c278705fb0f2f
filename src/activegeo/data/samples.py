"""Single-view training samples: the one place a (scene, target, view) becomes the tensors
and the prompt a localizer trains on."""

from __future__ import annotations

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.geometry.boxes import cxcywh_to_xyxy, denormalize, normalize, xyxy_to_cxcywh


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """np.uint8 (H, W, 3), read-only or not -> float32 (3, H, W) in [0, 1]."""
    return torch.from_numpy(np.array(image)).permute(2, 0, 1).float().div_(255.0)


def prompt_item(target, view_id: int, view_px: int) -> dict:
    """The prompt a user would give in view ``view_id``: point and box (None where the
    annotation has no box, e.g. CVOGL) in UAV pixels, text (the box centre stands in for a
    missing point)."""
    box = target.views[view_id - 1]
    point = target.points[view_id - 1]
    box_px = None if box is None else cxcywh_to_xyxy(denormalize(np.asarray(box, float), view_px, view_px))
    if point is None:
        point = ((box_px[0] + box_px[2]) / 2, (box_px[1] + box_px[3]) / 2)
    return {"point": point, "box": None if box_px is None else box_px.tolist(), "text": target.text}


def satellite_target(target, sat_w: int, sat_h: int) -> torch.Tensor:
    """float32 (4,) normalized cxcywh of ``target``'s satellite box."""
    return torch.as_tensor(xyxy_to_cxcywh(normalize(target.sat_box, sat_w, sat_h)), dtype=torch.float32)


class TargetViewDataset(torch.utils.data.Dataset):
    """Stage-0 training samples: every (scene, target, view id) with the view available,
    visibility >= ``min_visibility`` and a box or a point of the target in the view (``samples``).  ``self[i]`` is the sample the trainer
    batches (:func:`activegeo.train.batches.single_view_batch`):

    * ``view`` float32 (3, U, U), ``satellite`` float32 (3, S, S), both in [0, 1];
    * ``target`` float32 (4,) normalized cxcywh of the target on the satellite;
    * ``prompt``: :func:`prompt_item` of the view (``point``, ``box`` in UAV pixels, ``text``);
    * ``scene`` str, ``target_id`` int, ``view_id`` int.
    """

    def __init__(self, ds: GeoDataset, min_visibility: float = 0.15):
        self.ds = ds
        self.samples: list[tuple[str, int, int]] = []
        for t in ds.targets:
            ok = ds.available_views(t.scene) & (t.visibility >= min_visibility)
            ok &= np.array([b is not None or p is not None for b, p in zip(t.views, t.points, strict=True)])
            self.samples.extend((t.scene, t.target, int(v) + 1) for v in np.flatnonzero(ok))

    def __len__(self) -> int:
        return len(self.samples)

    def satellite(self, scene: str) -> np.ndarray:
        """(S, S, 3) read-only uint8 satellite of ``scene`` (decoded once per process)."""
        return self.ds.load_satellite(scene)

    def view(self, scene: str, view_id: int) -> np.ndarray:
        """(U, U, 3) read-only uint8 drone view ``view_id`` (1-based) of ``scene``."""
        return self.ds.load_view(scene, view_id)

    def __getitem__(self, i: int) -> dict:
        scene, target_id, view_id = self.samples[i]
        t = self.ds.target(scene, target_id)
        view, sat = self.view(scene, view_id), self.satellite(scene)
        sat_h, sat_w = sat.shape[:2]
        return {"view": to_tensor(view), "satellite": to_tensor(sat), "target": satellite_target(t, sat_w, sat_h),
                "prompt": prompt_item(t, view_id, view.shape[1]), "scene": scene, "target_id": target_id,
                "view_id": view_id}

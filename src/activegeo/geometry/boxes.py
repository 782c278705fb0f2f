"""The one box convention of ActiveGeo.

Formats (last dimension is always 4, any leading batch shape ``...``):

* ``xyxy``   – (x0, y0, x1, y1), corners, x to the right, y down.
* ``cxcywh`` – (cx, cy, w, h), centre and size.

Boxes are either in **pixels** of an image of size (W, H) or **normalized** to [0, 1] by
dividing x by W and y by H.  Satellite ground truth on disk is xyxy pixels; UAV-view boxes
on disk are normalized cxcywh (GeoText-1652 style); the localizer predicts normalized
cxcywh on the satellite image.  Every function accepts ``torch.Tensor`` or ``numpy.ndarray``
and returns the same kind.
"""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = torch.Tensor | np.ndarray


def _stack(parts, like):
    if isinstance(like, torch.Tensor):
        return torch.stack(parts, dim=-1)
    return np.stack(parts, axis=-1)


def _clamp_min(x, lo):
    if isinstance(x, torch.Tensor):
        return x.clamp(min=lo)
    return np.maximum(x, lo)


def _minimum(a, b):
    return torch.minimum(a, b) if isinstance(a, torch.Tensor) else np.minimum(a, b)


def _maximum(a, b):
    return torch.maximum(a, b) if isinstance(a, torch.Tensor) else np.maximum(a, b)


def xyxy_to_cxcywh(boxes: ArrayLike) -> ArrayLike:
    """(..., 4) xyxy -> (..., 4) cxcywh."""
    x0, y0, x1, y1 = (boxes[..., i] for i in range(4))
    return _stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], boxes)


def cxcywh_to_xyxy(boxes: ArrayLike) -> ArrayLike:
    """(..., 4) cxcywh -> (..., 4) xyxy."""
    cx, cy, w, h = (boxes[..., i] for i in range(4))
    return _stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], boxes)


def normalize(boxes: ArrayLike, width: float, height: float) -> ArrayLike:
    """Pixel boxes (either format) -> normalized by image size (W, H)."""
    scale = [1.0 / width, 1.0 / height, 1.0 / width, 1.0 / height]
    if isinstance(boxes, torch.Tensor):
        return boxes * torch.tensor(scale, dtype=boxes.dtype, device=boxes.device)
    return boxes * np.asarray(scale, dtype=np.float64 if boxes.dtype.kind != "f" else boxes.dtype)


def denormalize(boxes: ArrayLike, width: float, height: float) -> ArrayLike:
    """Normalized boxes (either format) -> pixels of an image of size (W, H)."""
    scale = [width, height, width, height]
    if isinstance(boxes, torch.Tensor):
        return boxes * torch.tensor(scale, dtype=boxes.dtype, device=boxes.device)
    return boxes * np.asarray(scale, dtype=np.float64 if boxes.dtype.kind != "f" else boxes.dtype)


def box_area(boxes: ArrayLike) -> ArrayLike:
    """(..., 4) xyxy -> (...) area; degenerate boxes have area 0."""
    w = _clamp_min(boxes[..., 2] - boxes[..., 0], 0)
    h = _clamp_min(boxes[..., 3] - boxes[..., 1], 0)
    return w * h


def _inter_union(a: ArrayLike, b: ArrayLike):
    lt_x, lt_y = _maximum(a[..., 0], b[..., 0]), _maximum(a[..., 1], b[..., 1])
    rb_x, rb_y = _minimum(a[..., 2], b[..., 2]), _minimum(a[..., 3], b[..., 3])
    inter = _clamp_min(rb_x - lt_x, 0) * _clamp_min(rb_y - lt_y, 0)
    union = box_area(a) + box_area(b) - inter
    return inter, union


def iou(a: ArrayLike, b: ArrayLike, eps: float = 1e-9) -> ArrayLike:
    """Element-wise IoU of xyxy boxes; ``a`` and ``b`` broadcast, (..., 4) -> (...).

    Two empty boxes have IoU 0 (not NaN).
    """
    inter, union = _inter_union(a, b)
    return inter / (union + eps)


def same_object_mean(history: ArrayLike, latest: ArrayLike, overlap: float, valid: ArrayLike | None = None) -> ArrayLike:
    """The mean of ``latest`` (..., 4) and the boxes of ``history`` (..., T, 4) that overlap it
    by IoU >= ``overlap`` (xyxy, any one unit) -> (..., 4).  ``valid`` (..., T) bool marks the
    history's real boxes (None = all).  Decodes of one object from several views average out
    their noise; a box on another object (IoU below ``overlap``) stays out of the mean."""
    join = iou(history, latest[..., None, :]) >= overlap
    if valid is not None:
        join = join & valid
    weight = join.to(history.dtype) if isinstance(history, torch.Tensor) else join.astype(history.dtype)
    total = (history * weight[..., None]).sum(-2) + latest
    return total / (weight.sum(-1) + 1)[..., None]


def giou(a: ArrayLike, b: ArrayLike, eps: float = 1e-9) -> ArrayLike:
    """Element-wise generalized IoU of xyxy boxes, (..., 4) -> (...), in [-1, 1]."""
    inter, union = _inter_union(a, b)
    hull_w = _clamp_min(_maximum(a[..., 2], b[..., 2]) - _minimum(a[..., 0], b[..., 0]), 0)
    hull_h = _clamp_min(_maximum(a[..., 3], b[..., 3]) - _minimum(a[..., 1], b[..., 1]), 0)
    hull = hull_w * hull_h
    return inter / (union + eps) - (hull - union) / (hull + eps)


def pairwise_iou(a: ArrayLike, b: ArrayLike) -> ArrayLike:
    """(N, 4) x (K, 4) xyxy -> (N, K) IoU matrix."""
    return iou(a[:, None, :], b[None, :, :])


def pairwise_giou(a: ArrayLike, b: ArrayLike) -> ArrayLike:
    """(N, 4) x (K, 4) xyxy -> (N, K) GIoU matrix."""
    return giou(a[:, None, :], b[None, :, :])


def centre_distance(a: ArrayLike, b: ArrayLike) -> ArrayLike:
    """Euclidean distance between the centres of xyxy boxes, (..., 4) -> (...)."""
    dx = (a[..., 0] + a[..., 2] - b[..., 0] - b[..., 2]) / 2
    dy = (a[..., 1] + a[..., 3] - b[..., 1] - b[..., 3]) / 2
    return (dx * dx + dy * dy) ** 0.5


def clip_xyxy(boxes: ArrayLike, width: float, height: float) -> ArrayLike:
    """Clip xyxy pixel boxes to the image [0, W] x [0, H]."""
    if isinstance(boxes, torch.Tensor):
        hi = torch.tensor([width, height, width, height], dtype=boxes.dtype, device=boxes.device)
        return torch.minimum(boxes.clamp(min=0), hi)
    return np.clip(boxes, 0, [width, height, width, height])


def is_inside(boxes: ArrayLike, width: float, height: float, tol: float = 1e-6):
    """Bool (...): xyxy box is well-formed (x0 <= x1, y0 <= y1) and inside [0, W] x [0, H]."""
    x0, y0, x1, y1 = (boxes[..., i] for i in range(4))
    ok = (x0 >= -tol) & (y0 >= -tol) & (x1 <= width + tol) & (y1 <= height + tol)
    return ok & (x0 <= x1) & (y0 <= y1)

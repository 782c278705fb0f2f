"""Dihedral augmentation of satellite batches (stage 0 only, SPEC §5).

Convention (the one of ``rotate_text``): ``k`` quarter turns clockwise as seen on screen,
then, if ``flip``, a left-right mirror.  In normalized image coordinates one quarter turn
maps (x, y) -> (1 - y, x): north (up) goes to east (right).  World-frame words
of a text prompt are turned with the image by ``activegeo.synth.prompts.rotate_text``.
"""

from __future__ import annotations

import torch


def dihedral_boxes(boxes: torch.Tensor, k: int, flip: bool) -> torch.Tensor:
    """(..., 4) normalized cxcywh boxes under ``k`` clockwise quarter turns then an optional mirror."""
    cx, cy, w, h = boxes.unbind(-1)
    for _ in range(k % 4):
        cx, cy, w, h = 1 - cy, cx, h, w
    if flip:
        cx = 1 - cx
    return torch.stack([cx, cy, w, h], dim=-1)


def dihedral_images(images: torch.Tensor, k: int, flip: bool) -> torch.Tensor:
    """(B, C, H, W) -> the same transform as :func:`dihedral_boxes` (square images)."""
    out = torch.rot90(images, k % 4, dims=(-1, -2))  # (W, H) order = clockwise on screen
    return out.flip(-1) if flip else out


def _rotate_text(text: str, k: int, flip: bool) -> str:
    from activegeo.synth.prompts import rotate_text  # lazy: synth is a sibling layer's module

    return rotate_text(text, k, flip)


def augment_batch(images: torch.Tensor, boxes: torch.Tensor, generator: torch.Generator,
                  texts: list[str] | None = None):
    """Draw one of the 8 dihedral transforms per sample and apply it.

    images (B, C, S, S), boxes (B, 4) normalized cxcywh, texts (B,) or None ->
    (images, boxes, texts or None, k (B,) long, flip (B,) bool).
    """
    b = images.shape[0]
    ks = torch.randint(0, 4, (b,), generator=generator)
    flips = torch.randint(0, 2, (b,), generator=generator).bool()
    out_img, out_box = images.clone(), boxes.clone()
    for k in range(4):
        for f in (False, True):
            sel = ((ks == k) & (flips == f)).nonzero()[:, 0].to(images.device)
            if len(sel):
                out_img[sel] = dihedral_images(images[sel], k, f)
                out_box[sel] = dihedral_boxes(boxes[sel], k, f)
    out_text = None
    if texts is not None:
        out_text = [_rotate_text(t, int(k), bool(f)) if t else t for t, k, f in zip(texts, ks, flips, strict=True)]
    return out_img, out_box, out_text, ks, flips

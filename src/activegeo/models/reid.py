"""The view-robust encoder (ours, SPEC §5): SynthGeo's stand-in for a frozen DINOv2.

:class:`ReidBody` is a small CNN trained once by :func:`cell_infonce` on exact
correspondences (the target's cell in two drone views and on the satellite) and then
frozen.  :class:`DualEncoder` feeds the localizer with both a trainable CNN (what the
satellite loss teaches) and the frozen body's embeddings through a trainable projection,
so the base keeps its strength while every view carries features that re-identify an
object across viewpoints.

Shapes: images ``(B, 3, H, W)`` in [0, 1]; embeddings ``(B, h*w, e)`` row-major over the
stride-8 grid, L2-normalized, no positional encoding (it would make two views of one
object differ by where the object sits).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from activegeo.models.backbones import SmallCNN, _flatten_with_pos, conv_stack


class ReidBody(nn.Module):
    """Three stride-2 conv stages, ``extra_blocks`` residual blocks, a 1x1 head to ``e``.

    ``(B, 3, H, W)`` -> L2-normalized ``(B, ceil(H/8) * ceil(W/8), e)``.
    """

    stride = 8

    def __init__(self, e: int = 64, widths: tuple[int, int, int] = (48, 96, 128), extra_blocks: int = 2):
        super().__init__()
        self.body = conv_stack(widths, extra_blocks)
        self.head = nn.Conv2d(widths[2], e, 1)
        self.dim = e

    def feature_map(self, images: torch.Tensor) -> torch.Tensor:
        """-> L2-normalized ``(B, e, h, w)``."""
        return F.normalize(self.head(self.body(images * 2 - 1)).float(), dim=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.feature_map(images).flatten(2).transpose(1, 2)


def point_cell(xy, px: int, grid: tuple[int, int]) -> int:
    """Row-major index of the stride-8 cell holding pixel ``xy`` (x, y) of a ``px``-side image."""
    gh, gw = grid
    col = min(gw - 1, max(0, int(float(xy[0]) * gw / px)))
    row = min(gh - 1, max(0, int(float(xy[1]) * gh / px)))
    return row * gw + col


def cell_infonce(anchors: torch.Tensor, candidates: torch.Tensor, positive: torch.Tensor,
                 tau: float = 0.1) -> torch.Tensor:
    """InfoNCE over cells: anchors (K, e) and candidates (C, e), both L2-normalized, positive
    (K,) long index into candidates -> scalar mean cross-entropy of ``anchors @ candidates.T / tau``.

    The candidates are every cell of every image of the other side of the batch, so the
    look-alikes in the anchor's own scene are the hardest negatives."""
    with torch.autocast(anchors.device.type, enabled=False):  # a loss: fp32 under any autocast
        logits = anchors.float() @ candidates.float().T / tau
        return F.cross_entropy(logits, positive)


class DualEncoder(nn.Module):
    """A trainable :class:`SmallCNN` plus the frozen :class:`ReidBody`: ``(B, 3, H, W)`` ->
    ``(B, N, d + e)``: the d model channels (cnn tokens + a trainable projection of the
    embeddings + sine pos), then the e unit re-id embeddings themselves (for the
    localizer's explicit re-identification).

    ``reid`` is marked ``always_frozen``: no stage trains it, and it runs without autograd.
    """

    stride = 8

    def __init__(self, d: int, widths: tuple[int, int, int], extra_blocks: int,
                 reid_e: int, reid_widths: tuple[int, int, int], reid_extra_blocks: int):
        super().__init__()
        self.cnn = SmallCNN(d, widths, extra_blocks)
        self.reid = ReidBody(reid_e, reid_widths, reid_extra_blocks)
        self.reid.requires_grad_(False)
        self.reid.always_frozen = True
        self.reid_proj = nn.Linear(reid_e, d)
        self.dim = d

    def grid(self, px: int) -> tuple[int, int]:
        return self.cnn.grid(px)

    def reid_embeddings(self, images: torch.Tensor) -> torch.Tensor:
        """The frozen body's (B, N, e) L2-normalized embeddings (no positional encoding)."""
        self.reid.eval()  # GroupNorm only, but keep it explicit
        with torch.no_grad():
            return self.reid(images)

    def forward(self, images: torch.Tensor, reid_emb: torch.Tensor | None = None) -> torch.Tensor:
        """``reid_emb``: the frozen body's embeddings of ``images`` computed earlier (B, N, e),
        e.g. by :class:`~activegeo.train.sat_embeddings.SatelliteEmbeddingCache`."""
        fmap = self.cnn.proj(self.cnn.body(images * 2 - 1))  # (B, d, h, w)
        b, d, h, w = fmap.shape
        emb = self.reid_embeddings(images) if reid_emb is None else reid_emb  # (B, h*w, e) float32
        fused = fmap + self.reid_proj(emb.to(fmap.dtype)).transpose(1, 2).reshape(b, d, h, w)
        tokens = _flatten_with_pos(fused)
        return torch.cat([tokens, emb.to(tokens.dtype)], dim=-1)

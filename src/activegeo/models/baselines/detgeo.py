"""DetGeo-style: the click as a 4th query channel, cosine matching, anchor head."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from activegeo.models.backbones import SmallCNN
from activegeo.models.baselines.common import (
    AnchorBaseline,
    AnchorHead,
    ClickFusedCNN,
    detgeo_click_map,
    tokens_to_map,
)
from activegeo.models.blocks import select_rows


class DetGeoStyle(AnchorBaseline):
    """DetGeo-style; Q = the GAP query descriptor (B, 1, d)."""

    name = "detgeo"

    def __init__(self, *, uav_px: int, sat_px: int, d: int, cnn_widths, cnn_extra_blocks: int, anchors):
        super().__init__(d, uav_px)
        self.query_encoder = ClickFusedCNN(d, cnn_widths, cnn_extra_blocks)
        self.sat_encoder = SmallCNN(d, tuple(cnn_widths), cnn_extra_blocks)
        self.sat_grid = self.sat_encoder.grid(sat_px)
        self.head = AnchorHead(d, anchors)

    def _click_map(self, points: torch.Tensor) -> torch.Tensor:
        return detgeo_click_map(points, self.uav_px, self.uav_px)

    def _pool(self, tokens: torch.Tensor, click: torch.Tensor) -> torch.Tensor:
        """Query tokens (B, N, d) -> Q (B, 1, d): global average pooling."""
        return tokens.mean(1, keepdim=True)

    def init_query(self, prompt_tokens, prompt_pad, view_tokens) -> torch.Tensor:
        click = self._click_map(prompt_tokens[:, 0])
        tokens = self.query_encoder(self._view_images(view_tokens), click)
        return self._pool(tokens, click)

    def decode(self, q, prompt_pad, sat_tokens, sat_index=None) -> dict:
        """Cosine similarity of Q's mean with every satellite cell, min-max normalized per
        sample, re-weights the satellite features; anchor head on the satellite grid."""
        sat_tokens = select_rows(sat_tokens, sat_index)
        desc = F.normalize(q.mean(1), dim=-1)
        sim = (F.normalize(sat_tokens, dim=-1) @ desc[..., None])[..., 0]  # (B, Ns), broadcasts
        lo, hi = sim.amin(1, keepdim=True), sim.amax(1, keepdim=True)
        sim = (sim - lo) / (hi - lo).clamp(min=1e-6)
        return self.head(tokens_to_map(sat_tokens * sim[..., None], self.sat_grid))

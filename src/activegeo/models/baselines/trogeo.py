"""TROGeo-style: one click-fused encoder for both views, cross-view block, uncertainty refinement."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from activegeo.models.baselines.common import (
    AnchorBaseline,
    AnchorHead,
    ClickFusedCNN,
    gaussian_click_map,
    tokens_to_map,
)
from activegeo.models.blocks import CrossBlock, select_rows


class _UncertaintyRefine(nn.Module):
    """x (B, d, h, w) -> norm(x + proj(x * sigmoid(conf(x)))): a per-cell confidence map
    re-weights the features, with a residual."""

    def __init__(self, d: int):
        super().__init__()
        self.conf = nn.Conv2d(d, 1, 3, padding=1)
        self.proj = nn.Conv2d(d, d, 1)
        self.norm = nn.GroupNorm(4, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.proj(x * torch.sigmoid(self.conf(x))))


class TROGeoStyle(AnchorBaseline):
    """TROGeo-style; Q = the click-fused query tokens (B, N, d) of the shared encoder.
    ``sat_encoder`` is that shared encoder (registered once, so no weight is stored twice)."""

    name = "trogeo"

    def __init__(self, *, uav_px: int, sat_px: int, d: int, cnn_widths, cnn_extra_blocks: int, anchors,
                 heads: int, ffn: int, refine_steps: int, click_sigma: float):
        super().__init__(d, uav_px)
        self.sat_encoder = ClickFusedCNN(d, cnn_widths, cnn_extra_blocks)
        self.sat_grid = self.sat_encoder.cnn.grid(sat_px)
        self.click_sigma = click_sigma
        self.query_to_sat = CrossBlock(d, heads, ffn)
        self.sat_to_query = CrossBlock(d, heads, ffn)
        self.refine = nn.ModuleList(_UncertaintyRefine(d) for _ in range(refine_steps))
        self.upsample_conv = nn.Sequential(nn.Conv2d(d, d, 3, padding=1, bias=False),
                                           nn.GroupNorm(4, d), nn.GELU())
        self.head = AnchorHead(d, anchors)

    def init_query(self, prompt_tokens, prompt_pad, view_tokens) -> torch.Tensor:
        click = gaussian_click_map(prompt_tokens[:, 0], self.uav_px, self.uav_px, self.click_sigma)
        return self.sat_encoder(self._view_images(view_tokens), click)

    def decode(self, q, prompt_pad, sat_tokens, sat_index=None) -> dict:
        """Query tokens read the satellite, then satellite tokens read those; refinement; anchor
        head on the 2x grid (``anchor_raw`` is (B, 2gh, 2gw, A, 5)); ``sat_attn`` is max-pooled
        back to the token grid."""
        sat_tokens = select_rows(sat_tokens, sat_index)
        q = self.query_to_sat(q, sat_tokens)
        sat = self.sat_to_query(sat_tokens.expand(q.shape[0], -1, -1), q)
        fmap = tokens_to_map(sat, self.sat_grid)
        for step in self.refine:
            fmap = step(fmap)
        fmap = F.interpolate(fmap, scale_factor=2, mode="bilinear", align_corners=False)
        return self.head(self.upsample_conv(fmap), pool=2)

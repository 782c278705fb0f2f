"""OCGNet-style: DetGeo-style with a Gaussian click map in the encoder and the pooling."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from activegeo.models.baselines.common import gaussian_click_map
from activegeo.models.baselines.detgeo import DetGeoStyle


class OCGNetStyle(DetGeoStyle):
    """OCGNet-style: DetGeo-style with a Gaussian click map; Q (B, 2, d) = [GAP, click-map-
    weighted average of the query tokens].  Matching uses Q's mean, i.e. (GAP + weighted
    average) / 2 (cosine similarity ignores the 1/2)."""

    name = "ocgnet"

    def __init__(self, *, click_sigma: float, **kw):
        super().__init__(**kw)
        self.click_sigma = click_sigma

    def _click_map(self, points: torch.Tensor) -> torch.Tensor:
        return gaussian_click_map(points, self.uav_px, self.uav_px, self.click_sigma)

    def _pool(self, tokens: torch.Tensor, click: torch.Tensor) -> torch.Tensor:
        grid = self.query_encoder.cnn.grid(self.uav_px)
        weights = F.adaptive_avg_pool2d(click, grid).flatten(1)  # the map averaged over each token's cell
        weights = weights / weights.sum(1, keepdim=True).clamp(min=1e-12)
        focused = (tokens * weights[..., None]).sum(1)
        return torch.stack([tokens.mean(1), focused], dim=1)

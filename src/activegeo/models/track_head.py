"""The track head (ours): which cell of a later view holds the target's point.

The view tracks (:class:`~activegeo.geometry.pose_prior.ViewTracks`) mix the ground tracks of
a later view's cells by its band-restricted re-id match, ``softmax(logits + band_scale *
band)``.  That match's top cell is the target point's cell in about two thirds of the later
views that show the target, and most of its misses are the target's other cells.  The head
reads the view's grid of three maps (the match alone, the band, the band-restricted match) and
adds a learned correction to the band-restricted match; trained by
:mod:`activegeo.train.track_head` on a frozen localizer, it is saved inside that localizer
(:meth:`~activegeo.models.localizer.Localizer.enable_track_head`) and the view tracks use it
wherever the localizer has one.
"""

from __future__ import annotations

import torch
from torch import nn


class TrackHead(nn.Module):
    """(R, N) re-id logits of a view's N = gh * gw cells (row-major) and (R, N) the prompt's
    band log-weights there -> (R, N) log-probabilities that each cell holds the target's
    point: ``log_softmax(match + net(maps))``, ``match = log_softmax(logits + band_scale *
    band)``.  Four 3x3 convolutions (~20k weights at ``hidden`` = 32); the last one starts at
    zero, so an untrained head is the band-restricted match."""

    def __init__(self, grid: tuple[int, int], band_scale: float, hidden: int = 32):
        super().__init__()
        self.grid, self.band_scale, self.hidden = tuple(grid), float(band_scale), hidden
        self.net = nn.Sequential(nn.Conv2d(3, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, 1, 3, padding=1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def _scaled(self, logits: torch.Tensor, band: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(R, N) float32 logits and the band at this head's scale (zeros without a band)."""
        logits = logits.float()
        return logits, torch.zeros_like(logits) if band is None else self.band_scale * band.float()

    def match(self, logits: torch.Tensor, band: torch.Tensor | None = None) -> torch.Tensor:
        """The band-restricted match the head corrects: (R, N) log-probabilities."""
        logits, scaled = self._scaled(logits, band)
        return torch.log_softmax(logits + scaled, -1)

    def forward(self, logits: torch.Tensor, band: torch.Tensor | None = None) -> torch.Tensor:
        logits, scaled = self._scaled(logits, band)
        match = torch.log_softmax(logits + scaled, -1)
        # log-probabilities are in the tens of nats: a tenth keeps the inputs near unit size
        maps = torch.stack([torch.log_softmax(logits, -1), scaled, match], 1) / 10
        return torch.log_softmax(match + self.net(maps.view(len(maps), 3, *self.grid)).flatten(1), -1)

    def settings(self) -> dict:
        """The numbers that rebuild this head (a localizer config's ``track_head``)."""
        return {"band_scale": self.band_scale, "hidden": self.hidden}

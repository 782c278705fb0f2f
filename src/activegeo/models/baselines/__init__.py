"""Passive single-view CVOGL baselines (the paper's Table 1(a)): point prompt only.

Four "-style" reimplementations on our :class:`~activegeo.models.backbones.SmallCNN`, so a
comparison with the localizer is about the method, not the backbone:

* :class:`DetGeoStyle` – the click as a 4th query-image channel, map ``(1 - d / diag)^2``
  (``d`` = a pixel's distance to the click, ``diag`` = the image diagonal), 1x1 conv 4 -> 3,
  query CNN; the GAP query vector's cosine similarity with every satellite cell (min-max
  normalized per sample) re-weights the satellite features; a YOLO anchor head on the
  satellite grid, trained with softmax CE over all anchors x cells + 5 x MSE box terms.
* :class:`OCGNetStyle` – DetGeo-style with a Gaussian click map ``exp(-d^2 / (2 sigma^2))``
  (``d`` normalized by the image side), used as the 4th channel *and* for pooling: the
  query descriptor is GAP + the click-map-weighted average of the query features.
* :class:`ReCOTStyle` – K learnable tokens read the query view tokens and a Fourier prompt
  token (cross-attention), then one shared cross-attention block over the satellite tokens
  is applied m times; a box (sigmoid cxcywh) is read from the pooled tokens after every
  step, all steps supervised with L1 x 5 + GIoU x 2.
* :class:`TROGeoStyle` – one click-fused encoder (1x1 conv 4 -> 3 + SmallCNN) for both views
  (the satellite gets an all-zero click channel), a bidirectional cross-view block, 3
  uncertainty-refinement steps on the satellite map and the DetGeo-style anchor head on a
  2x bilinearly upsampled satellite grid.

Differences from the originals: the small CNN replaces their backbones (DarkNet / ResNet /
Swin), TROGeo has no SAM stage (a Gaussian click map stands in for SAM's object mask and its
uncertainty maps are learned only through the detection loss), OCGNet's location-enhancement
and attention modules reduce to the click-weighted pooling above, and no model uses NMS.

Protocol (that of :class:`~activegeo.models.localizer.Localizer`, so the trainer and the
episode engine run them unchanged).  B batch, U / S the UAV / satellite side in pixels.
Images are float32 (B, 3, H, W) in [0, 1]; boxes are normalized cxcywh on the satellite.
The click is fused into the query image *before* the CNN, so ``encode_views`` returns raw
pixel tokens (B, U*U, 3) (row-major, channels last: what the feature cache stores) and the
query view is really encoded in ``init_query``.  ``encode_prompt`` gives the click point
(B, 1, 2) normalized xy.  Q per model: DetGeo (B, 1, d) GAP descriptor, OCGNet (B, 2, d)
[GAP, click-weighted average], ReCOT (B, K, d) tokens, TROGeo (B, N, d) query tokens.
``decode`` returns ``pred_logits`` (B, K), ``pred_boxes`` (B, K, 4) and ``sat_attn``
(B, Ns); anchor models add ``anchor_raw`` (B, gh, gw, A, 5) raw (tx, ty, tw, th, conf) with
prediction index ``k = (row * gw + col) * A + anchor``, ReCOT adds ``step_boxes`` (B, m, 4).
A satellite batch of 1 broadcasts over Q's batch.
"""

from __future__ import annotations

import math

from torch import nn

from activegeo.models.baselines.common import (
    SingleViewBaseline,
    _default_anchors,
    anchor_loss,
    anchor_targets,
    decode_anchors,
    detgeo_click_map,
    gaussian_click_map,
    kmeans_anchors,
)
from activegeo.models.baselines.detgeo import DetGeoStyle
from activegeo.models.baselines.ocgnet import OCGNetStyle
from activegeo.models.baselines.recot import ReCOTStyle
from activegeo.models.baselines.trogeo import TROGeoStyle
from activegeo.utils.errors import UserError

__all__ = ["BASELINES", "DEFAULTS", "DetGeoStyle", "OCGNetStyle", "ReCOTStyle", "SingleViewBaseline",
           "TROGeoStyle", "anchor_loss", "anchor_targets", "build_baseline", "decode_anchors", "detgeo_click_map", "gaussian_click_map",
           "kmeans_anchors", "needs_anchors"]

# --- registry -----------------------------------------------------------------------------
BASELINES = {"detgeo": DetGeoStyle, "ocgnet": OCGNetStyle, "recot": ReCOTStyle, "trogeo": TROGeoStyle}

_COMMON = {"uav_px": 64, "sat_px": 128, "d": 64, "cnn_widths": [16, 32, 48], "cnn_extra_blocks": 1}
_ATTENTION = {"heads": 4, "ffn": 128}
DEFAULTS: dict[str, dict] = {
    "detgeo": {**_COMMON, "anchors": _default_anchors()},
    "ocgnet": {**_COMMON, "anchors": _default_anchors(), "click_sigma": 0.1},
    "recot": {**_COMMON, **_ATTENTION, "num_tokens": 8, "recurrent_steps": 6, "fourier_freqs": 8},
    "trogeo": {**_COMMON, **_ATTENTION, "anchors": _default_anchors(), "refine_steps": 3, "click_sigma": 0.1},
}
# passed by the trainer / checkpoint loader to every model; meaningless here, so dropped
_IGNORED = frozenset({"vocab_size", "reuse_init_for_mv", "freeze_pretrained"})


def build_baseline(architecture: str, **numbers) -> nn.Module:
    """Build one of :data:`BASELINES` from plain numbers merged over ``DEFAULTS[architecture]``;
    the resolved numbers plus ``"architecture"`` are kept as ``model.config``, so
    ``build_baseline(**model.config)`` rebuilds it.  Unknown settings raise TypeError."""
    if architecture not in BASELINES:
        raise UserError(f"unknown baseline architecture {architecture!r} (choose from {sorted(BASELINES)})")
    given = {k: v for k, v in numbers.items() if k not in _IGNORED}
    unknown = set(given) - set(DEFAULTS[architecture])
    if unknown:
        raise TypeError(f"unknown {architecture} settings: {sorted(unknown)}")
    cfg = {**DEFAULTS[architecture], **given}
    cfg["cnn_widths"] = list(cfg["cnn_widths"])
    if "anchors" in cfg:
        cfg["anchors"] = [[float(w), float(h)] for w, h in cfg["anchors"]]
        if not cfg["anchors"] or not all(0 < v < math.inf for pair in cfg["anchors"] for v in pair):
            raise UserError(f"{architecture} anchors must be [w, h] pairs of positive numbers")
    model = BASELINES[architecture](**cfg)
    model.config = {"architecture": architecture, **cfg}
    return model


def needs_anchors(settings: dict) -> bool:
    """Whether the builder settings name an anchor-head baseline (the trainer fits its anchors)."""
    return "anchors" in DEFAULTS.get(settings.get("architecture", ""), {})

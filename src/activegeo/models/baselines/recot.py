"""ReCOT-style: learnable tokens, recurrent cross-attention over the satellite."""

from __future__ import annotations

import math

import torch
from torch import nn

from activegeo.geometry.boxes import cxcywh_to_xyxy, giou
from activegeo.models.backbones import SmallCNN
from activegeo.models.baselines.common import RECOT_WEIGHTS, SingleViewBaseline
from activegeo.models.blocks import CrossBlock, select_rows
from activegeo.models.prompt_encoder import fourier_features


class ReCOTStyle(SingleViewBaseline):
    """ReCOT-style; Q = K prompt-conditioned tokens (B, K, d) that have read the query view."""

    name = "recot"

    def __init__(self, *, uav_px: int, sat_px: int, d: int, cnn_widths, cnn_extra_blocks: int,
                 num_tokens: int, heads: int, ffn: int, recurrent_steps: int, fourier_freqs: int):
        super().__init__(d, uav_px)
        self.query_encoder = SmallCNN(d, tuple(cnn_widths), cnn_extra_blocks)
        self.sat_encoder = SmallCNN(d, tuple(cnn_widths), cnn_extra_blocks)
        self.sat_grid = self.sat_encoder.grid(sat_px)
        self.recurrent_steps, self.fourier_freqs = recurrent_steps, fourier_freqs
        self.prompt_proj = nn.Linear(4 * fourier_freqs, d)
        self.tokens = nn.Parameter(torch.randn(num_tokens, d) * 0.1)
        self.read = CrossBlock(d, heads, ffn)
        self.step_block = CrossBlock(d, heads, ffn)  # one block, unrolled recurrent_steps times
        self.box_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 4))
        with torch.no_grad():  # start as centred boxes of ~8% of the side, like the localizer
            self.box_head[-1].bias.copy_(torch.tensor([0.0, 0.0, -2.4, -2.4]))

    def init_query(self, prompt_tokens, prompt_pad, view_tokens) -> torch.Tensor:
        """The prompt token is added to the learnable tokens (so what they read is click-specific)
        and is also one of the keys next to the view tokens."""
        p = self.prompt_proj(fourier_features(prompt_tokens, self.fourier_freqs))  # (B, 1, d)
        view = self.query_encoder(self._view_images(view_tokens))
        return self.read(self.tokens[None] + p, torch.cat([view, p], dim=1))

    def decode(self, q, prompt_pad, sat_tokens, sat_index=None) -> dict:
        """m recurrent steps over the satellite; ``step_boxes`` (B, m, 4), ``pred_boxes`` the
        last (B, 1, 4), ``pred_logits`` zeros (B, 1), ``sat_attn`` (B, Ns) = scaled dot products
        of the last pooled tokens with the satellite tokens (a diagnostic, not trained)."""
        sat_tokens = select_rows(sat_tokens, sat_index)
        steps = []
        for _ in range(self.recurrent_steps):
            q = self.step_block(q, sat_tokens)
            steps.append(torch.sigmoid(self.box_head(q.mean(1))))
        step_boxes = torch.stack(steps, dim=1)
        sat_attn = (sat_tokens @ q.mean(1)[..., None])[..., 0] / math.sqrt(self.d)
        return {"pred_logits": step_boxes.new_zeros(step_boxes.shape[0], 1),
                "pred_boxes": step_boxes[:, -1:], "step_boxes": step_boxes, "sat_attn": sat_attn}

    def single_view_loss(self, out: dict, target_boxes: torch.Tensor, aux_centre: bool = True) -> dict:
        """``l1`` (sum over cxcywh) and ``giou`` (1 - GIoU), each the mean over samples and
        steps; ``loss`` = 5 l1 + 2 giou.  ``aux_centre`` is ignored (trained as published)."""
        boxes = out["step_boxes"]
        tgt = target_boxes.to(boxes)[:, None].expand_as(boxes)
        terms = {"l1": (boxes - tgt).abs().sum(-1).mean(),
                 "giou": (1 - giou(cxcywh_to_xyxy(boxes), cxcywh_to_xyxy(tgt))).mean()}
        terms["loss"] = sum(RECOT_WEIGHTS[k] * terms[k] for k in RECOT_WEIGHTS)
        return terms

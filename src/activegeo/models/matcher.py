"""Hungarian matching of predicted queries to target boxes (DETR), one object class."""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment

from activegeo.geometry.boxes import cxcywh_to_xyxy, giou, pairwise_giou


def as_target_list(targets) -> list[torch.Tensor]:
    """(B, 4) tensor (one box per sample) or a list of (K_i, 4) -> list of (K_i, 4) cxcywh."""
    if isinstance(targets, torch.Tensor):
        return list(targets[:, None, :])
    return list(targets)


class HungarianMatcher:
    """Cost = w_class * (-p(object)) + w_l1 * L1(cxcywh) + w_giou * (-GIoU); all boxes normalized cxcywh."""

    def __init__(self, cost_class: float = 1.0, cost_l1: float = 5.0, cost_giou: float = 2.0):
        self.cost_class, self.cost_l1, self.cost_giou = cost_class, cost_l1, cost_giou

    @torch.no_grad()
    def __call__(self, pred_logits, pred_boxes, targets) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """pred_logits (B, Nq), pred_boxes (B, Nq, 4), targets (B, 4) or list of (K_i, 4) ->
        per sample (query indices (K_i,), target indices (K_i,)), long, on CPU."""
        out = []
        for logits, boxes, tgt in zip(pred_logits, pred_boxes, as_target_list(targets), strict=True):
            if tgt.shape[0] == 0:
                empty = torch.zeros(0, dtype=torch.long)
                out.append((empty, empty))
                continue
            cost = (
                -self.cost_class * torch.sigmoid(logits)[:, None]
                + self.cost_l1 * torch.cdist(boxes, tgt, p=1)
                - self.cost_giou * pairwise_giou(cxcywh_to_xyxy(boxes), cxcywh_to_xyxy(tgt))
            )
            rows, cols = linear_sum_assignment(cost.float().cpu().numpy())
            out.append((torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)))
        return out

    @torch.no_grad()
    def match_one(self, pred_logits, pred_boxes, targets) -> torch.Tensor:
        """One target per sample, batched: (B, Nq), (B, Nq, 4), targets (B, 4) -> the matched
        query (B,) long.  With one target the assignment is the cheapest query (the same
        cost as ``__call__``), so no per-sample loop."""
        tgt = targets.to(pred_boxes)[:, None, :].expand_as(pred_boxes)
        cost = (
            -self.cost_class * torch.sigmoid(pred_logits)
            + self.cost_l1 * (pred_boxes - tgt).abs().sum(-1)
            - self.cost_giou * giou(cxcywh_to_xyxy(pred_boxes), cxcywh_to_xyxy(tgt))
        )
        return cost.argmin(dim=1)

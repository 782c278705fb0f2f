"""Localizer losses (SPEC §5): DETR set loss, Preserve-Improve loss, target-centre auxiliary,
and their combinations for stage 0 (single view) and stage 1 (multi-view).

Every combined loss returns a dict of named scalar terms plus ``"loss"``, their weighted sum.
Boxes are normalized cxcywh on the satellite image.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from activegeo.geometry.boxes import cxcywh_to_xyxy, giou, iou
from activegeo.models.blocks import top_box
from activegeo.models.matcher import HungarianMatcher, as_target_list

DETR_WEIGHTS = {"ce": 1.0, "l1": 5.0, "giou": 2.0}


def detr_loss(out: dict, targets, matcher: HungarianMatcher | None = None,
              no_object_weight: float = 0.1, weights: dict | None = None,
              sample_weight: torch.Tensor | None = None) -> dict:
    """DETR set loss of one decode output.

    out: ``pred_logits`` (B, Nq), ``pred_boxes`` (B, Nq, 4); targets (B, 4) or list of (K_i, 4).
    Per sample: binary CE over queries (matched = object, others = no-object weighted by
    ``no_object_weight``, weighted mean), L1 and 1 - GIoU averaged over its matched boxes.
    Samples are averaged, weighted by ``sample_weight`` (B,) if given.
    Returns ``{"ce", "l1", "giou", "loss"}`` with loss = the ``weights``-weighted sum.
    """
    weights = {**DETR_WEIGHTS, **(weights or {})}
    matcher = matcher or HungarianMatcher(weights["ce"], weights["l1"], weights["giou"])
    logits, boxes = out["pred_logits"], out["pred_boxes"]
    b = logits.shape[0]
    if isinstance(targets, torch.Tensor):  # one box per sample: batched, no per-sample loop
        q = matcher.match_one(logits, boxes, targets)
        labels = F.one_hot(q, logits.shape[1]).to(logits)
        pb, tb = boxes.gather(1, q[:, None, None].expand(-1, 1, 4))[:, 0], targets.to(boxes)
        l1 = (pb - tb).abs().sum(-1)
        g = 1 - giou(cxcywh_to_xyxy(pb), cxcywh_to_xyxy(tb))
    else:
        tgts = as_target_list(targets)
        labels = torch.zeros_like(logits)
        l1 = logits.new_zeros(b)
        g = logits.new_zeros(b)
        for i, (qi, ti) in enumerate(matcher(logits, boxes, tgts)):
            if len(qi):
                labels[i, qi] = 1.0
                pb, tb = boxes[i, qi], tgts[i][ti].to(boxes)
                l1[i] = (pb - tb).abs().sum(-1).mean()
                g[i] = (1 - giou(cxcywh_to_xyxy(pb), cxcywh_to_xyxy(tb))).mean()
    w = labels + (1 - labels) * no_object_weight
    ce = (F.binary_cross_entropy_with_logits(logits, labels, reduction="none") * w).sum(1) / w.sum(1)
    sw = torch.ones(b, device=logits.device) if sample_weight is None else sample_weight.to(logits)
    denom = sw.sum().clamp(min=1e-12)
    terms = {"ce": (ce * sw).sum() / denom, "l1": (l1 * sw).sum() / denom, "giou": (g * sw).sum() / denom}
    terms["loss"] = sum(weights[k] * terms[k] for k in ("ce", "l1", "giou"))
    return terms


def top_iou(out: dict, target_boxes: torch.Tensor) -> torch.Tensor:
    """Plain IoU (B,) of the top-scoring query's box with target (B, 4) cxcywh; differentiable in the box."""
    boxes, _ = top_box(out)
    return iou(cxcywh_to_xyxy(boxes), cxcywh_to_xyxy(target_boxes.to(boxes)))


def preserve_improve_loss(u1: torch.Tensor, ut: torch.Tensor, tau: float = 0.5, w_s: float = 3.0,
                          w_m: float = 1.0, w_r: float = 0.5, reduction: str = "mean") -> torch.Tensor:
    """Weighted Preserve-Improve loss of IoUs u1 (step 1) and ut (final), both (B,).

    u1 is detached and picks the branch, so the loss never pushes step 1 down:
    u1 >= tau: w_s * max(0, tau - ut); u1 < tau: w_m * max(0, u1 - ut) + w_r * max(0, tau - ut).
    ``reduction``: "mean" -> scalar, "none" -> (B,).
    """
    u1 = u1.detach()
    below = torch.clamp(tau - ut, min=0)
    per = torch.where(u1 >= tau, w_s * below, w_m * torch.clamp(u1 - ut, min=0) + w_r * below)
    return per.mean() if reduction == "mean" else per


def centre_cell(target_boxes: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Index (B,) long of the satellite cell (row-major over grid (h, w)) holding each box centre."""
    h, w = grid
    col = (target_boxes[:, 0] * w).floor().clamp(0, w - 1).long()
    row = (target_boxes[:, 1] * h).floor().clamp(0, h - 1).long()
    return row * w + col


def target_centre_loss(sat_attn: torch.Tensor, target_boxes: torch.Tensor, grid: tuple[int, int],
                       sample_weight: torch.Tensor | None = None) -> torch.Tensor:
    """CE of the cell logits sat_attn (B, Ns) against the cell holding the target centre."""
    ce = F.cross_entropy(sat_attn, centre_cell(target_boxes, grid).to(sat_attn.device), reduction="none")
    if sample_weight is None:
        return ce.mean()
    sw = sample_weight.to(ce)
    return (ce * sw).sum() / sw.sum().clamp(min=1e-12)


def _with_prefix(prefix: str, terms: dict) -> dict:
    return {f"{prefix}/{k}": v for k, v in terms.items() if k != "loss"} | {prefix: terms["loss"]}


def single_view_loss(out: dict, target_boxes: torch.Tensor, grid: tuple[int, int],
                     weights: dict | None = None, **detr_kw) -> dict:
    """Stage 0: L_Det + centre-weight x target-centre CE.

    weights: ``det`` (1), ``centre`` (1; 0 switches the auxiliary off).
    Returns ``det``, ``det/ce``, ``det/l1``, ``det/giou``, ``centre``, ``loss``.
    """
    weights = {"det": 1.0, "centre": 1.0, **(weights or {})}
    terms = _with_prefix("det", detr_loss(out, target_boxes, **detr_kw))
    terms["centre"] = target_centre_loss(out["sat_attn"], target_boxes, grid)
    terms["loss"] = weights["det"] * terms["det"] + weights["centre"] * terms["centre"]
    return terms


def _gather_step(outs: list[dict], last: torch.Tensor) -> dict:
    """Per-sample step ``last`` (B,) of a list of decode outputs -> one decode-shaped dict."""
    rows = torch.arange(last.shape[0], device=last.device)
    return {k: torch.stack([o[k] for o in outs], dim=1)[rows, last]
            for k in ("pred_logits", "pred_boxes", "sat_attn")}


def multiview_loss(outs: list[dict], target_boxes: torch.Tensor, view_mask: torch.Tensor,
                   grid: tuple[int, int], weights: dict | None = None, every_step: bool = False,
                   use_pi: bool = True, tau: float = 0.5, w_s: float = 3.0, w_m: float = 1.0,
                   w_r: float = 0.5, **detr_kw) -> dict:
    """Stage 1: L_MV = L_Det(1) + L_Det(T) + L_PI (+ centre auxiliary on the same steps).

    outs: the localizer's ``forward`` list over T steps; target_boxes (B, 4) cxcywh;
    view_mask (B, T) True = real step (prefix-shaped), T_i = the sample's last real step.
    ``every_step`` replaces L_Det(T) by the mean over real steps 2..T of L_Det(t).
    weights: ``det_first``, ``det_final``, ``pi``, ``centre`` (all 1 by default; centre 0
    switches the auxiliary off).  ``use_pi`` False drops L_PI (the ablation).
    Returns ``det_first``, ``det_final`` (+ their ``/ce``, ``/l1``, ``/giou``), ``pi``,
    ``centre``, ``loss``.
    """
    weights = {"det_first": 1.0, "det_final": 1.0, "pi": 1.0, "centre": 1.0, **(weights or {})}
    last = view_mask.long().sum(1) - 1
    final = _gather_step(outs, last)
    terms = _with_prefix("det_first", detr_loss(outs[0], target_boxes, **detr_kw))
    centre = [target_centre_loss(outs[0]["sat_attn"], target_boxes, grid)]
    if every_step and bool(view_mask[:, 1:].any()):
        steps = [(detr_loss(o, target_boxes, sample_weight=view_mask[:, t].float(), **detr_kw),
                  target_centre_loss(o["sat_attn"], target_boxes, grid, view_mask[:, t].float()))
                 for t, o in enumerate(outs[1:], start=1) if view_mask[:, t].any()]
        later = {k: torch.stack([s[0][k] for s in steps]).mean() for k in steps[0][0]}
        centre.append(torch.stack([s[1] for s in steps]).mean())
    else:
        later = detr_loss(final, target_boxes, **detr_kw)
        centre.append(target_centre_loss(final["sat_attn"], target_boxes, grid))
    terms |= _with_prefix("det_final", later)
    u1, ut = top_iou(outs[0], target_boxes), top_iou(final, target_boxes)
    terms["pi"] = preserve_improve_loss(u1, ut, tau, w_s, w_m, w_r) if use_pi else u1.new_zeros(())
    terms["centre"] = torch.stack(centre).mean()
    terms["loss"] = sum(weights[k] * terms[k] for k in ("det_first", "det_final", "pi", "centre"))
    return terms


def reid_loss(view_attn: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Re-identification auxiliary (ours): view_attn (B, T, N) attention over each view's
    cells (rows sum to 1), cells (B, T) long, the target's cell or -100 (no answer) ->
    mean of -log attention at the answer over the steps that have one (0 if none)."""
    keep = cells >= 0
    if not keep.any():
        return view_attn.sum() * 0.0
    picked = view_attn[keep].gather(1, cells[keep][:, None])[:, 0]
    return -torch.log(picked.clamp(min=1e-6)).mean()

"""What the passive baselines share: click maps, YOLO-style anchors and their loss, the
click-fused encoder and the single-view protocol (:class:`SingleViewBaseline`)."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from activegeo.geometry.boxes import pairwise_iou
from activegeo.models.backbones import SmallCNN
from activegeo.models.blocks import top_box, weights_sha256
from activegeo.models.prompt_encoder import PromptBatch
from activegeo.utils.errors import UserError

W_COORD = 5.0  # DetGeo / YOLO weight of the box terms against the confidence CE
RECOT_WEIGHTS = {"l1": 5.0, "giou": 2.0}
LOG_WH_LIMIT = 4.0  # |tw|, |th| clamp before exp: boxes stay finite (e^4 ~ 55 x the anchor)


def _default_anchors() -> list[list[float]]:
    """9 anchors: sizes 0.05, 0.1, 0.18 of the side x aspect ratios 1:2, 1:1, 2:1, by area.
    The middle one matches a ~13 px box on a 128 px satellite; they span ~0.035 to ~0.25."""
    out = [[s * math.sqrt(r), s / math.sqrt(r)] for s in (0.05, 0.1, 0.18) for r in (0.5, 1.0, 2.0)]
    return [[round(w, 4), round(h, 4)] for w, h in out]


# --- click maps ---------------------------------------------------------------------------
def _click_offsets(points: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 2) normalized xy -> dx, dy (B, h, w): pixel centre minus click, in pixels."""
    xs = torch.arange(w, device=points.device, dtype=points.dtype) + 0.5
    ys = torch.arange(h, device=points.device, dtype=points.dtype) + 0.5
    dx = xs[None, None, :] - points[:, 0, None, None] * w
    dy = ys[None, :, None] - points[:, 1, None, None] * h
    return dx.expand(-1, h, -1), dy.expand(-1, -1, w)


def detgeo_click_map(points: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """DetGeo's click channel: (B, 2) normalized xy -> (B, 1, h, w) = (1 - d / sqrt(h^2 + w^2))^2,
    d in pixels; 1 at the click.  Clamped at 0 so a click outside the view stays monotone."""
    dx, dy = _click_offsets(points, h, w)
    d = torch.sqrt(dx * dx + dy * dy)
    return ((1 - d / math.hypot(h, w)).clamp(min=0) ** 2)[:, None]


def gaussian_click_map(points: torch.Tensor, h: int, w: int, sigma: float) -> torch.Tensor:
    """Gaussian click channel: (B, 2) normalized xy -> (B, 1, h, w) = exp(-d^2 / (2 sigma^2)),
    d and sigma as fractions of the image side; 1 at the click."""
    dx, dy = _click_offsets(points, h, w)
    d2 = (dx / w) ** 2 + (dy / h) ** 2
    return torch.exp(-d2 / (2 * sigma**2))[:, None]


# --- anchors ------------------------------------------------------------------------------
def _shape_iou(wh_a: torch.Tensor, wh_b: torch.Tensor) -> torch.Tensor:
    """(n, 2) x (k, 2) widths / heights -> (n, k) IoU of the two shapes centred on one point."""
    def centred(wh):
        return torch.cat([-wh / 2, wh / 2], dim=-1)
    return pairwise_iou(centred(wh_a), centred(wh_b))


def kmeans_anchors(wh: np.ndarray, k: int = 9, seed: int = 0, iters: int = 300) -> list[list[float]]:
    """YOLO-style anchors: k-means of box shapes (n, 2) normalized w, h under the 1 - IoU
    distance (k-means++ seeding, median update) -> k [w, h] pairs sorted by area.
    Deterministic for a seed."""
    wh = np.asarray(wh, dtype=np.float64)
    if wh.ndim != 2 or wh.shape[1] != 2 or len(wh) < k or not np.isfinite(wh).all() or (wh <= 0).any():
        raise ValueError(f"kmeans_anchors needs at least k={k} positive finite (w, h) rows, got shape {wh.shape}")
    rng = np.random.default_rng(seed)
    shapes = torch.from_numpy(wh)
    centres = wh[[rng.integers(len(wh))]]
    for _ in range(1, k):
        dist = (1 - _shape_iou(shapes, torch.from_numpy(centres))).amin(1).numpy() ** 2
        p = dist / dist.sum() if dist.sum() > 0 else None  # all boxes equal: any pick will do
        centres = np.concatenate([centres, wh[[rng.choice(len(wh), p=p)]]])
    assign = None
    for _ in range(iters):
        new = _shape_iou(shapes, torch.from_numpy(centres)).argmax(1).numpy()
        if assign is not None and (new == assign).all():
            break
        assign = new
        for j in range(k):
            if (assign == j).any():  # an empty cluster keeps its centre
                centres[j] = np.median(wh[assign == j], axis=0)
    order = np.argsort(centres.prod(1), kind="stable")
    return [[float(w), float(h)] for w, h in centres[order]]


def decode_anchors(raw: torch.Tensor, anchors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """raw (B, gh, gw, A, 5) = (tx, ty, tw, th, conf), anchors (A, 2) normalized w, h ->
    logits (B, gh*gw*A) = conf, boxes (B, gh*gw*A, 4) normalized cxcywh with
    cx = (col + sigmoid(tx)) / gw, cy = (row + sigmoid(ty)) / gh, w = a_w e^tw, h = a_h e^th
    (w, h at most 1: no box is wider than the satellite)."""
    b, gh, gw, a, _ = raw.shape
    rows = torch.arange(gh, device=raw.device, dtype=raw.dtype)[None, :, None, None]
    cols = torch.arange(gw, device=raw.device, dtype=raw.dtype)[None, None, :, None]
    cx = (cols + torch.sigmoid(raw[..., 0])) / gw
    cy = (rows + torch.sigmoid(raw[..., 1])) / gh
    wh = anchors * torch.exp(raw[..., 2:4].clamp(-LOG_WH_LIMIT, LOG_WH_LIMIT))
    boxes = torch.cat([cx[..., None], cy[..., None], wh.clamp(max=1.0)], dim=-1)
    return raw[..., 4].reshape(b, -1), boxes.reshape(b, -1, 4)


def anchor_targets(target_boxes: torch.Tensor, anchors: torch.Tensor, grid: tuple[int, int]):
    """YOLO assignment of targets (B, 4) normalized cxcywh -> (index (B,) long into the
    gh*gw*A predictions, t (B, 4)): the cell holding the centre, the anchor whose shape has
    the best IoU with the box's (both centred), t = (cx*gw - col, cy*gh - row,
    log(w / a_w), log(h / a_h))."""
    gh, gw = grid
    col = (target_boxes[:, 0] * gw).floor().clamp(0, gw - 1)
    row = (target_boxes[:, 1] * gh).floor().clamp(0, gh - 1)
    wh = target_boxes[:, 2:].clamp(min=1e-6)
    best = _shape_iou(wh, anchors.to(wh)).argmax(1)
    t = torch.stack([target_boxes[:, 0] * gw - col, target_boxes[:, 1] * gh - row,
                     torch.log(wh[:, 0] / anchors[best, 0]), torch.log(wh[:, 1] / anchors[best, 1])], 1)
    index = (row.long() * gw + col.long()) * anchors.shape[0] + best
    return index, t


def anchor_loss(raw: torch.Tensor, anchors: torch.Tensor, target_boxes: torch.Tensor) -> dict:
    """DetGeo / YOLO loss of raw (B, gh, gw, A, 5) against targets (B, 4) normalized cxcywh:
    ``conf`` = softmax CE over all cells x anchors (the assigned one is the class), ``xy`` =
    MSE(sigmoid(tx), tx*) + MSE(sigmoid(ty), ty*), ``wh`` = MSE(tw, tw*) + MSE(th, th*), at the
    assigned prediction; ``loss`` = conf + W_COORD * (xy + wh)."""
    b, gh, gw, a, _ = raw.shape
    target_boxes = target_boxes.to(raw)
    index, t = anchor_targets(target_boxes, anchors, (gh, gw))
    flat = raw.reshape(b, -1, 5)
    conf = F.cross_entropy(flat[..., 4], index)
    pick = flat[torch.arange(b, device=raw.device), index]  # (B, 5)
    xy = F.mse_loss(torch.sigmoid(pick[:, 0]), t[:, 0]) + F.mse_loss(torch.sigmoid(pick[:, 1]), t[:, 1])
    wh = F.mse_loss(pick[:, 2], t[:, 2]) + F.mse_loss(pick[:, 3], t[:, 3])
    return {"conf": conf, "xy": xy, "wh": wh, "loss": conf + W_COORD * (xy + wh)}


class AnchorHead(nn.Module):
    """Conv 3x3 + GroupNorm + GELU + conv 1x1 to A x (tx, ty, tw, th, conf).

    ``forward(fmap (B, c, gh, gw), pool)`` -> ``pred_logits`` (B, gh*gw*A), ``pred_boxes``
    (B, gh*gw*A, 4) cxcywh, ``anchor_raw`` (B, gh, gw, A, 5) and ``sat_attn`` = the best
    anchor's confidence per cell, max-pooled by ``pool`` (to the satellite token grid).
    """

    def __init__(self, c: int, anchors: list[list[float]]):
        super().__init__()
        self.register_buffer("anchors", torch.tensor(anchors, dtype=torch.float32), persistent=False)
        a = len(anchors)
        self.net = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(4, c),
                                 nn.GELU(), nn.Conv2d(c, a * 5, 1))

    def forward(self, fmap: torch.Tensor, pool: int = 1) -> dict:
        b, _, gh, gw = fmap.shape
        raw = self.net(fmap).permute(0, 2, 3, 1).reshape(b, gh, gw, -1, 5)
        logits, boxes = decode_anchors(raw, self.anchors)
        cell = raw[..., 4].amax(-1)[:, None]
        sat_attn = (F.max_pool2d(cell, pool) if pool > 1 else cell).flatten(1)
        return {"pred_logits": logits, "pred_boxes": boxes, "anchor_raw": raw, "sat_attn": sat_attn}


# --- encoders -----------------------------------------------------------------------------
class RawPixels(nn.Module):
    """Parameter-free view "encoder": (B, 3, H, W) -> (B, H*W, 3) row-major, channels last."""

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return images.permute(0, 2, 3, 1).reshape(images.shape[0], -1, 3)


class ClickFusedCNN(nn.Module):
    """Click map as a 4th channel, 1x1 conv 4 -> 3, SmallCNN: (B, 3, H, W) + click (B, 1, H, W)
    (None = all zeros) -> tokens (B, (H/8)*(W/8), d)."""

    def __init__(self, d: int, widths, extra_blocks: int):
        super().__init__()
        self.fuse = nn.Conv2d(4, 3, 1)
        with torch.no_grad():  # start as the plain CNN on the image; the click weights train
            self.fuse.weight.zero_()
            self.fuse.weight[:, :3, 0, 0].copy_(torch.eye(3))
            self.fuse.bias.zero_()
        self.cnn = SmallCNN(d, tuple(widths), extra_blocks)

    def forward(self, images: torch.Tensor, click: torch.Tensor | None = None) -> torch.Tensor:
        if click is None:
            click = images.new_zeros((images.shape[0], 1, *images.shape[2:]))
        return self.cnn(self.fuse(torch.cat([images, click], dim=1)))


def tokens_to_map(tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """(B, h*w, c) row-major -> (B, c, h, w)."""
    return tokens.transpose(1, 2).reshape(tokens.shape[0], tokens.shape[2], *grid)


# --- models -------------------------------------------------------------------------------
class SingleViewBaseline(nn.Module):
    """The single-view protocol the four share (see the package docstring); subclasses set
    the encoders, ``init_query``, ``decode`` and ``single_view_loss``.

    ``view_tokens = "pixels"``: what ``encode_views`` returns (the click is fused into the
    image before the CNN, so the view is encoded in ``init_query``); ``multiview = False``:
    ``update_query`` refuses a second view with one UserError line."""

    view_tokens = "pixels"
    multiview = False

    name = ""

    def __init__(self, d: int, uav_px: int):
        super().__init__()
        self.d, self.uav_px = d, uav_px
        self.uav_encoder = RawPixels()

    def encode_views(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, U, U) -> raw pixel tokens (B, U*U, 3); the CNN runs in ``init_query``."""
        return self.uav_encoder(images)

    def encode_satellite(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> satellite tokens (B, Ns, d) (+ sine positions)."""
        return self.sat_encoder(images)

    def encode_prompt(self, prompt: PromptBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """PromptBatch -> click points (B, 1, 2) normalized xy, pad (B, 1) all False."""
        if not bool(prompt.has_point.all()):
            raise UserError(f"{self.name} takes a point prompt (P); a prompt without a point was given")
        if bool(prompt.has_box.any() or prompt.has_text.any()):
            raise UserError(f"the {self.name!r} baseline takes a point prompt only: use --prompt P")
        points = prompt.point[:, None, :]
        return points, torch.zeros(points.shape[:2], dtype=torch.bool, device=points.device)

    def _view_images(self, view_tokens: torch.Tensor) -> torch.Tensor:
        """Raw pixel tokens (B, U*U, 3) -> images (B, 3, U, U)."""
        b, n, _ = view_tokens.shape
        if n != self.uav_px**2:
            raise ValueError(f"{self.name}: {n} view pixels, expected uav_px^2 = {self.uav_px**2}")
        return view_tokens.reshape(b, self.uav_px, self.uav_px, 3).permute(0, 3, 1, 2)

    def update_query(self, q, prompt_pad, view_tokens):
        raise UserError(f"{self.name} is a single-view baseline: evaluate it with --policy passive")

    def forward(self, sat_tokens, view_tokens, view_mask, prompt: PromptBatch) -> list[dict]:
        """Satellite tokens (B, Ns, d), views (B, T, U*U, 3), view_mask (B, T), prompt ->
        [decode output of the first view + ``query``, ``prompt_pad``] (later views ignored)."""
        points, pad = self.encode_prompt(prompt)
        q = self.init_query(points, pad, view_tokens[:, 0])
        return [{**self.decode(q, pad, sat_tokens), "query": q, "prompt_pad": pad}]

    @property
    def state_dim(self) -> int:
        return self.d + 5

    def state_embedding(self, q, prompt_pad, out) -> torch.Tensor:
        """(B, d + 5) detached: Q averaged over its token axis, top box cxcywh, its sigmoid score."""
        boxes, scores = top_box(out)
        return torch.cat([q.mean(1), boxes, scores[:, None]], dim=1).detach()

    def frozen_in_multiview(self) -> list[nn.Module]:
        return []

    def pretrained_backbones(self) -> dict[str, nn.Module]:
        return {}  # the baselines train their own CNN

    def frozen_modules(self) -> dict[str, nn.Module]:
        return {}

    def encoder_hash(self) -> str:
        """sha256 over every weight: the feature cache key (the query CNN runs in init_query)."""
        return weights_sha256(self.state_dict())


class AnchorBaseline(SingleViewBaseline):
    """Models ending in an :class:`AnchorHead` (``self.head``), trained with :func:`anchor_loss`."""

    def single_view_loss(self, out: dict, target_boxes: torch.Tensor, aux_centre: bool = True) -> dict:
        """``conf``, ``xy``, ``wh``, ``loss``; ``aux_centre`` is ignored (trained as published)."""
        return anchor_loss(out["anchor_raw"], self.head.anchors, target_boxes)

"""Prompts: the :class:`PromptBatch` container and the prompt encoder (SPEC §5).

A prompt is any non-empty subset of point (P), box (B) and text (L), given in the initial
UAV view.  Token layout of the encoder output, ``P = 3 + L`` tokens per sample:
``[point, box corner (x0, y0), box corner (x1, y1), text_1 .. text_L]``; tokens of absent
parts are zero and marked as padding.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields

import torch
from torch import nn

from activegeo.utils.errors import UserError

PROMPT_PARTS = ("P", "B", "L")


@dataclass
class PromptBatch:
    """A batch of prompts; coordinates normalized to the UAV image ([0, 1], x right, y down).

    point (B, 2) xy, has_point (B,) bool; box (B, 4) xyxy, has_box (B,) bool;
    text_ids (B, L) long, text_pad (B, L) bool True = padding, has_text (B,) bool.
    """

    point: torch.Tensor
    has_point: torch.Tensor
    box: torch.Tensor
    has_box: torch.Tensor
    text_ids: torch.Tensor
    text_pad: torch.Tensor
    has_text: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.point.shape[0]

    def to(self, device) -> PromptBatch:
        return PromptBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def parts(self) -> list[str]:
        """The parts each row holds, as prompt specs (``"P+B"``), in P, B, L order."""
        flags = torch.stack([self.has_point, self.has_box, self.has_text], dim=1).tolist()
        return ["+".join(p for p, on in zip(PROMPT_PARTS, row, strict=True) if on) for row in flags]

    def location(self) -> torch.Tensor:
        """(B, 2) normalized UAV xy of where each prompt puts the target: its point, else its
        box centre, else NaN (a text alone says no place in the image)."""
        centre = (self.box[:, :2] + self.box[:, 2:]) / 2
        nan = torch.full_like(centre, float("nan"))
        return torch.where(self.has_point[:, None], self.point, torch.where(self.has_box[:, None], centre, nan))

    def take(self, index: torch.Tensor) -> PromptBatch:
        """Rows ``index`` (long (K,) or bool (B,)) as a new batch; repeats allowed."""
        return PromptBatch(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


def parse_prompt_spec(spec: str | Iterable[str]) -> frozenset[str]:
    """``"P+B+L"`` or ``{"P", "L"}`` -> a non-empty frozenset of prompt parts."""
    parts = frozenset(spec.split("+")) if isinstance(spec, str) else frozenset(spec)
    if not parts or not parts <= set(PROMPT_PARTS):
        raise UserError(f"prompt must be a non-empty '+'-joined subset of P, B, L (got {spec!r})")
    return parts


def _field(item, name):
    return item.get(name) if isinstance(item, dict) else getattr(item, name, None)


def make_prompt_batch(
    items: Sequence,
    view_px: int | tuple[int, int],
    tokenizer,
    use: str | Iterable[str] | Sequence[str | Iterable[str]] = "P+B+L",
    max_text_len: int = 32,
) -> PromptBatch:
    """Episodes (or dicts with ``point`` [x, y], ``box`` [x0, y0, x1, y1] in UAV pixels and
    ``text``) -> :class:`PromptBatch`.

    ``use`` is one prompt spec for all items (a string like ``"P+B"`` or a set), or a list /
    tuple with one spec per item (a random subset per trajectory).  A part is used when it is in the spec and the item has it; an
    item left with no part raises UserError, and so does a used point or box whose normalized
    coordinates are not finite in float32 (NaN, inf, or beyond ~3e38).  Finite coordinates
    outside the view are accepted as given (checking the view is the caller's job, e.g.
    the reader's and the Agent's); unknown words map to ``<unk>``.
    """
    n = len(items)
    if isinstance(use, str | set | frozenset):
        specs = [parse_prompt_spec(use)] * n
    else:
        if len(use) != n:
            raise ValueError(f"{len(use)} prompt specs for {n} items")
        specs = [parse_prompt_spec(u) for u in use]
    w, h = (view_px, view_px) if isinstance(view_px, int) else view_px
    point = torch.zeros(n, 2)
    box = torch.zeros(n, 4)
    has_point = torch.zeros(n, dtype=torch.bool)
    has_box = torch.zeros(n, dtype=torch.bool)
    texts: list[str] = []
    for i, (item, spec) in enumerate(zip(items, specs, strict=True)):
        p, b, t = _field(item, "point"), _field(item, "box"), _field(item, "text")
        if "P" in spec and p is not None:
            point[i] = torch.tensor([p[0] / w, p[1] / h], dtype=torch.float32)
            has_point[i] = True
        if "B" in spec and b is not None:
            box[i] = torch.tensor([b[0] / w, b[1] / h, b[2] / w, b[3] / h], dtype=torch.float32)
            has_box[i] = True
        texts.append(t if ("L" in spec and t) else "")
    bad = (has_point & ~torch.isfinite(point).all(1)) | (has_box & ~torch.isfinite(box).all(1))
    if bad.any():
        i = int(bad.nonzero()[0])
        raise UserError(f"prompt item {i}: point and box must be finite numbers, got point "
                        f"{_field(items[i], 'point')!r:.60}, box {_field(items[i], 'box')!r:.80}")
    ids, pad = tokenizer.encode_batch(texts, max_text_len)
    has_text = ~pad.all(dim=1) if ids.shape[1] else torch.zeros(n, dtype=torch.bool)
    empty = ~(has_point | has_box | has_text)
    if empty.any():
        i = int(empty.nonzero()[0])
        raise UserError(f"prompt item {i} has none of the requested parts {sorted(specs[i])}")
    return PromptBatch(point, has_point, box, has_box, ids, pad, has_text)


def fourier_features(xy: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """(..., 2) normalized coordinates -> (..., 4*num_freqs) sin/cos at 2^k * pi, k < num_freqs."""
    freqs = math.pi * 2.0 ** torch.arange(num_freqs, device=xy.device, dtype=xy.dtype)
    ang = xy[..., None] * freqs  # (..., 2, F)
    return torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)


class PromptEncoder(nn.Module):
    """PromptBatch -> tokens (B, 3 + L, d) and pad mask (B, 3 + L) True = padding.

    Point: Fourier features -> linear + learned type embedding.  Box: one token per corner,
    the same Fourier projection + a learned embedding per corner.  Text: ``text_encoder``
    tokens + a learned text-type embedding.
    """

    def __init__(self, d: int, text_encoder: nn.Module, num_freqs: int = 8):
        super().__init__()
        self.num_freqs = num_freqs
        self.coord_proj = nn.Linear(4 * num_freqs, d)
        self.point_embed = nn.Parameter(torch.randn(d) * 0.02)
        self.corner_embed = nn.Parameter(torch.randn(2, d) * 0.02)
        self.text_embed = nn.Parameter(torch.randn(d) * 0.02)
        self.text_encoder = text_encoder

    def forward(self, prompt: PromptBatch) -> tuple[torch.Tensor, torch.Tensor]:
        point = self.coord_proj(fourier_features(prompt.point, self.num_freqs)) + self.point_embed
        corners = prompt.box.view(-1, 2, 2)
        corners = self.coord_proj(fourier_features(corners, self.num_freqs)) + self.corner_embed
        parts = [point[:, None], corners]
        pads = [~prompt.has_point[:, None], ~prompt.has_box[:, None].expand(-1, 2)]
        if prompt.text_ids.shape[1]:
            text = self.text_encoder(prompt.text_ids, prompt.text_pad) + self.text_embed
            parts.append(text)
            pads.append(prompt.text_pad | ~prompt.has_text[:, None])
        tokens, pad = torch.cat(parts, dim=1), torch.cat(pads, dim=1)
        return tokens.masked_fill(pad[..., None], 0.0), pad

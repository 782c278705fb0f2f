"""Image and text encoders behind a small registry.

Image encoders map ``(B, 3, H, W)`` float images in [0, 1] to tokens ``(B, N, d)`` with a
2-D sine positional encoding added; tokens are in row-major order of a ``grid(px) = (h, w)``
feature map, so token ``i`` covers cell ``(i // w, i % w)``.
Text encoders map ``ids (B, L) long`` and ``pad (B, L) bool (True = padding)`` to ``(B, L, d)``.

Registry names: image ``"cnn"`` (default, small, trained from scratch), ``"dual"`` (that
CNN plus the frozen view-robust encoder of :mod:`activegeo.models.reid`) and ``"dinov2"``
(``transformers`` weights from a local directory); text ``"words"`` (default, small
transformer over word ids) and ``"clip"`` (``CLIPTextModel`` from a local directory).
Nothing is ever downloaded: pretrained weights load with ``local_files_only=True``.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from activegeo.utils.errors import UserError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def sine_pos_2d(h: int, w: int, d: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """DETR-style 2-D sine encoding of an (h, w) grid -> (h*w, d); half the channels for y."""
    if d % 4:
        raise ValueError(f"positional encoding needs d divisible by 4, got {d}")
    n = d // 4
    freqs = 10000.0 ** (-torch.arange(n, device=device, dtype=torch.float32) / n)
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) / h * 2 * math.pi
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) / w * 2 * math.pi
    ey = ys[:, None] * freqs * (h / 2)  # (h, n): lowest frequency spans the grid once
    ex = xs[:, None] * freqs * (w / 2)
    ey = torch.cat([ey.sin(), ey.cos()], dim=1)[:, None, :].expand(h, w, 2 * n)
    ex = torch.cat([ex.sin(), ex.cos()], dim=1)[None, :, :].expand(h, w, 2 * n)
    return torch.cat([ey, ex], dim=2).reshape(h * w, d).to(dtype)


def _flatten_with_pos(fmap: torch.Tensor) -> torch.Tensor:
    """(B, d, h, w) -> (B, h*w, d) plus the sine encoding."""
    b, d, h, w = fmap.shape
    tokens = fmap.flatten(2).transpose(1, 2)
    return tokens + sine_pos_2d(h, w, d, fmap.device, fmap.dtype)


class _ConvBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        # GroupNorm, not BatchNorm: train and eval give the same features, so the cache
        # can encode in eval mode what training saw.
        self.norm = nn.GroupNorm(4, cout)
        self.act = nn.GELU()
        self.residual = cin == cout and stride == 1

    def forward(self, x):
        y = self.act(self.norm(self.conv(x)))
        return x + y if self.residual else y


def conv_stack(widths: tuple[int, int, int], extra_blocks: int) -> nn.Sequential:
    """Three stride-2 conv blocks to ``widths`` (total stride 8), then ``extra_blocks``
    residual blocks: ``(B, 3, H, W)`` -> ``(B, widths[2], H/8, W/8)``."""
    w0, w1, w2 = widths
    layers = [_ConvBlock(3, w0, 2), _ConvBlock(w0, w1, 2), _ConvBlock(w1, w2, 2)]
    layers += [_ConvBlock(w2, w2, 1) for _ in range(extra_blocks)]
    return nn.Sequential(*layers)


class SmallCNN(nn.Module):
    """Three stride-2 conv stages (total stride 8), ``extra_blocks`` residual 3x3 blocks at
    the final resolution, 1x1 to ``d``.

    ``(B, 3, H, W)`` in [0, 1] -> ``(B, (H/8)*(W/8), d)``.
    """

    stride = 8

    def __init__(self, d: int, widths: tuple[int, int, int] = (16, 32, 48), extra_blocks: int = 1):
        super().__init__()
        self.body = conv_stack(widths, extra_blocks)
        self.proj = nn.Conv2d(widths[2], d, 1)
        self.dim = d

    def grid(self, px: int) -> tuple[int, int]:
        side = math.ceil(math.ceil(math.ceil(px / 2) / 2) / 2)
        return side, side

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return _flatten_with_pos(self.proj(self.body(images * 2 - 1)))


def _check_dir(path, what: str) -> str:
    if path is None or not Path(path).is_dir():
        raise UserError(f"{what} needs a local model directory (got {path!r})", path)
    return str(path)


def _load_local(model_cls, path, what: str, name: str, freeze: bool):
    """``model_cls.from_pretrained`` from a local folder only (never a download); bad folder -> UserError."""
    path = _check_dir(path, what)
    try:
        model = model_cls.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise UserError(f"cannot load {name} weights ({exc.__class__.__name__})", path) from None
    return model.requires_grad_(not freeze)


class PretrainedEncoder(nn.Module):
    """An encoder around a ``transformers`` backbone ``self.model`` loaded from the local
    folder ``self.source``.  With ``frozen`` the backbone never trains and stays in eval mode
    (the localizer reports it in ``frozen_modules``); its projection always trains."""

    def __init__(self, model: nn.Module, source: str, frozen: bool):
        super().__init__()
        self.model, self.source, self.frozen = model, source, frozen

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.model.eval()
        return self


class Dinov2Encoder(PretrainedEncoder):
    """DINOv2 patch tokens (CLS dropped) projected to ``d``, plus the sine encoding.

    ``(B, 3, H, W)`` in [0, 1] -> ``(B, (H//p)*(W//p), d)``, p = the model's patch size.
    ``freeze`` keeps the DINOv2 weights fixed (the projection always trains); ``shared``, a
    ``Dinov2Model`` already loaded from ``path``, is reused instead of a second copy.
    """

    def __init__(self, d: int, path: str, freeze: bool = True, shared: nn.Module | None = None):
        from transformers import Dinov2Model

        model = shared if shared is not None else _load_local(Dinov2Model, path, "the dinov2 backbone", "DINOv2",
                                                              freeze)
        super().__init__(model, str(path), freeze)
        self.patch = int(self.model.config.patch_size)
        self.proj = nn.Linear(self.model.config.hidden_size, d)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.dim = d

    def grid(self, px: int) -> tuple[int, int]:
        return px // self.patch, px // self.patch

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        h, w = images.shape[-2] // self.patch, images.shape[-1] // self.patch
        x = (images[..., : h * self.patch, : w * self.patch] - self.mean) / self.std
        patches = self.model(pixel_values=x).last_hidden_state[:, 1:]
        tokens = self.proj(patches)
        return tokens + sine_pos_2d(h, w, self.dim, tokens.device, tokens.dtype)


class WordTextEncoder(nn.Module):
    """Word embeddings + learned positions + a small transformer encoder -> ``(B, L, d)``."""

    def __init__(self, d: int, vocab_size: int, layers: int = 1, heads: int = 4, max_len: int = 32):
        super().__init__()
        self.embed = nn.Embedding(vocab_size, d, padding_idx=0)
        self.pos = nn.Parameter(torch.randn(max_len, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, heads, 2 * d, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.max_len = max_len

    def forward(self, ids: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        x = self.embed(ids) + self.pos[: ids.shape[1]]
        # a row that is all padding (no text) would make attention NaN: unmask it, the
        # prompt encoder masks those tokens anyway
        empty = pad.all(dim=1, keepdim=True)
        return self.encoder(x, src_key_padding_mask=pad & ~empty)


class CLIPTextEncoder(PretrainedEncoder):
    """``CLIPTextModel`` token states projected to ``d`` -> ``(B, L, d)``; ids from its tokenizer."""

    def __init__(self, d: int, path: str, freeze: bool = True):
        from transformers import CLIPTextModel

        super().__init__(_load_local(CLIPTextModel, path, "the clip text encoder", "CLIP text", freeze),
                         str(path), freeze)
        self.proj = nn.Linear(self.model.config.hidden_size, d)
        self.max_len = int(self.model.config.max_position_embeddings)

    def forward(self, ids: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        if ids.shape[1] == 0:
            return ids.new_zeros((ids.shape[0], 0, self.proj.out_features), dtype=torch.float32)
        out = self.model(input_ids=ids, attention_mask=(~pad).long()).last_hidden_state
        return self.proj(out)


def _cnn(d, share=None, **kw):
    return SmallCNN(d, widths=tuple(kw.get("cnn_widths", (16, 32, 48))),
                    extra_blocks=kw.get("cnn_extra_blocks", 1))


def _dinov2(d, share=None, **kw):
    """``share``: the other side's Dinov2Encoder; a frozen backbone is then one instance."""
    freeze = kw.get("freeze_pretrained", True)
    shared = share.model if isinstance(share, Dinov2Encoder) and freeze and share.frozen else None
    return Dinov2Encoder(d, kw.get("dinov2_path"), freeze=freeze, shared=shared)


def _words(d, **kw):
    return WordTextEncoder(d, kw["vocab_size"], layers=kw.get("text_layers", 1),
                           heads=kw.get("heads", 4), max_len=kw.get("max_text_len", 32))


def _clip(d, **kw):
    return CLIPTextEncoder(d, kw.get("clip_path"), freeze=kw.get("freeze_pretrained", True))


def _dual(d, share=None, **kw):
    from activegeo.models.reid import DualEncoder  # reid builds on this module's blocks

    return DualEncoder(d, tuple(kw.get("cnn_widths", (16, 32, 48))), kw.get("cnn_extra_blocks", 1),
                       kw.get("reid_dim", 64), tuple(kw.get("reid_widths", (48, 96, 128))),
                       kw.get("reid_extra_blocks", 2))


IMAGE_BACKBONES = {"cnn": _cnn, "dinov2": _dinov2, "dual": _dual}
TEXT_BACKBONES = {"words": _words, "clip": _clip}


def build_image_encoder(name: str, d: int, share: nn.Module | None = None, **kw) -> nn.Module:
    """Registry lookup: ``name`` in :data:`IMAGE_BACKBONES`; ``kw`` are the builder numbers.
    ``share``: an encoder built for the other side; a frozen pretrained backbone is reused
    from it (one instance), anything that trains is built anew."""
    if name not in IMAGE_BACKBONES:
        raise UserError(f"unknown image backbone {name!r} (choose from {sorted(IMAGE_BACKBONES)})")
    return IMAGE_BACKBONES[name](d, share=share, **kw)


def build_text_encoder(name: str, d: int, **kw) -> nn.Module:
    """Registry lookup: ``name`` in :data:`TEXT_BACKBONES`; ``kw`` are the builder numbers."""
    if name not in TEXT_BACKBONES:
        raise UserError(f"unknown text backbone {name!r} (choose from {sorted(TEXT_BACKBONES)})")
    return TEXT_BACKBONES[name](d, **kw)

"""Attention building blocks of the localizer and the baselines, and small tensor helpers."""

from __future__ import annotations

import hashlib
import math

import torch
from torch import nn


def select_rows(x: torch.Tensor, index: torch.Tensor | None) -> torch.Tensor:
    """x (S, ...) of S distinct rows and index (B,) long -> (B, ...) rows ``x[index]``; ``x``
    itself when ``index`` is None (already one row per batch entry)."""
    return x if index is None else x[index]


class Attention(nn.Module):
    """Multi-head attention; ``kv`` (Bk, Lk, d) may have Bk = 1 (broadcast, projected once),
    ``key_pad`` (B, Lk) True = ignore.

    ``heat`` (B, Lk) with vectors ``k_heat``, ``v_heat`` (d,) acts as if ``heat * k_heat`` and
    ``heat * v_heat`` were added to the projected keys and values, without building those
    (B, Lk, d) tensors: the key term becomes a logit bias, the value term a weighted sum.
    ``kv_index`` (B,) long: ``kv`` holds S distinct rows and row b of ``x`` reads row
    ``kv_index[b]``; keys and values are projected once per distinct row.
    """

    def __init__(self, d: int, heads: int):
        super().__init__()
        if d % heads:
            raise ValueError(f"d={d} not divisible by heads={heads}")
        self.heads = heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def _split(self, x):
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x, kv, key_pad=None, heat=None, k_heat=None, v_heat=None, kv_index=None,
                need_weights: bool = False, bias=None):
        """-> (B, Lq, d), or with ``need_weights`` also the attention (B, Lq, Lk) averaged over heads.
        ``bias`` (B, Lk) is added to every head's and query's logits."""
        h, dh = self.heads, x.shape[-1] // self.heads
        q = self._split(self.q(x)) / math.sqrt(dh)  # (B, h, Lq, dh)
        k, v = self._split(self.k(kv)), self._split(self.v(kv))  # (Bk, h, Lk, dh)
        k, v = select_rows(k, kv_index), select_rows(v, kv_index)
        shared = k.shape[0] == 1 and q.shape[0] > 1
        # one shared kv: einsum folds the batch into the rows instead of copying kv B times
        logits = torch.einsum("bhqd,hkd->bhqk", q, k[0]) if shared else q @ k.transpose(-1, -2)
        if heat is not None:
            logits = logits + (q @ k_heat.view(h, dh, 1)) * heat[:, None, None, :]
        if bias is not None:
            logits = logits + bias[:, None, None, :].to(logits.dtype)
        if key_pad is not None:
            logits = logits.masked_fill(key_pad[:, None, None, :], float("-inf"))
        p = torch.softmax(logits, dim=-1)
        out = torch.einsum("bhqk,hkd->bhqd", p, v[0]) if shared else p @ v
        if heat is not None:
            out = out + (p @ heat[:, None, :, None]) * v_heat.view(1, h, 1, dh)
        out = self.o(out.transpose(1, 2).reshape(x.shape))
        return (out, p.mean(1)) if need_weights else out


def _ffn(d: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, d))


class CrossBlock(nn.Module):
    """x attends to kv, then FFN; residual + LayerNorm after each (post-norm). (B, L, d) -> same."""

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.attn = Attention(d, heads)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = _ffn(d, ffn)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, x, kv, key_pad=None, kv_index=None, need_weights: bool = False, bias=None):
        """With ``need_weights`` -> (x, attention (B, L, Lk) averaged over heads); ``bias``
        (B, Lk) is added to the attention logits."""
        a = self.attn(x, kv, key_pad, kv_index=kv_index, need_weights=need_weights, bias=bias)
        a, weights = a if need_weights else (a, None)
        x = self.norm1(x + a)
        x = self.norm2(x + self.ffn(x))
        return (x, weights) if need_weights else x


class DecoderLayer(nn.Module):
    """Object queries: attention over [queries; prompt query tokens], then over the satellite
    memory (tokens + heat map), then FFN; post-norm."""

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.self_attn = Attention(d, heads)
        self.cross_attn = Attention(d, heads)
        self.k_heat = nn.Parameter(torch.zeros(d))
        self.v_heat = nn.Parameter(torch.zeros(d))
        self.ffn = _ffn(d, ffn)
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(3))

    def forward(self, h, q_tokens, prompt_pad, sat, heat, sat_index=None):
        ctx = torch.cat([h, q_tokens], dim=1)
        pad = torch.cat([prompt_pad.new_zeros(h.shape[:2]), prompt_pad], dim=1)
        h = self.norms[0](h + self.self_attn(h, ctx, pad))
        h = self.norms[1](h + self.cross_attn(h, sat, None, heat, self.k_heat, self.v_heat, sat_index))
        return self.norms[2](h + self.ffn(h))


REID_TAU = 0.1  # the encoder's InfoNCE temperature: cosine / tau are its calibrated logits


def masked_mean(tokens: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """(B, P, d), pad (B, P) True = padding -> (B, d) mean over real tokens."""
    keep = (~pad).to(tokens.dtype)[..., None]
    return (tokens * keep).sum(1) / keep.sum(1).clamp(min=1.0)


def weights_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 over named tensors (names, dtypes, shapes, bytes), in name order."""
    h = hashlib.sha256()
    for name, t in sorted(tensors.items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def top_box(out: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Highest-scoring query of a decode output -> (boxes (B, 4) normalized cxcywh, scores (B,))."""
    logits = out["pred_logits"]
    idx = logits.argmax(dim=1)
    boxes = out["pred_boxes"].gather(1, idx[:, None, None].expand(-1, 1, 4))[:, 0]
    return boxes, torch.sigmoid(logits.gather(1, idx[:, None])[:, 0])

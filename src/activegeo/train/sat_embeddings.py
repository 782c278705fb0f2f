"""Stage 0's satellites through the frozen re-identification body, each computed once.

A base step draws 32 satellites from ~2,000 training scenes, each under one of 8 dihedral
transforms: over the demo's 3,500 steps the same 16k images come back ~7 times.  The frozen
:class:`~activegeo.models.reid.ReidBody` was 30% of a base step (0.058 of 0.19 s, bf16, 2
threads), so its output is kept per (scene, transform).  The body is deterministic per image
whatever else is in the batch, so a cached embedding equals a fresh one bit for bit and
training is unchanged.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import torch

from activegeo.models.reid import DualEncoder


class SatelliteEmbeddingCache:
    """``cache.get(keys, images) -> (B, N, e)`` float32: the frozen body's embeddings of
    ``images`` (B, 3, S, S); ``keys`` (B,) name each image (e.g. (scene, k, flip)).  Missing
    ones are computed together in one call; new entries stop at ``max_bytes``."""

    def __init__(self, encoder: DualEncoder, max_bytes: int = 2 << 30):
        self.encoder, self.max_bytes = encoder, max_bytes
        self._store: dict[Hashable, torch.Tensor] = {}
        self._bytes = 0
        self.computed = 0
        """Images that went through the body (the rest came from the store)."""

    def __len__(self) -> int:
        return len(self._store)

    def get(self, keys: Sequence[Hashable], images: torch.Tensor) -> torch.Tensor:
        first_row: dict[Hashable, int] = {}  # each missing key's first row: a repeated key is computed once
        for i, k in enumerate(keys):
            if k not in self._store:
                first_row.setdefault(k, i)
        fresh: dict[Hashable, torch.Tensor] = {}
        if first_row:
            # kept (e, N) as the body makes them: the (B, N, e) result must have the body's
            # strides, since a Linear over another memory layout rounds differently in bf16
            emb = self.encoder.reid_embeddings(images[list(first_row.values())]).float().transpose(1, 2)
            self.computed += len(first_row)
            for k, e in zip(first_row, emb, strict=True):
                fresh[k] = e
                if self._bytes + e.nbytes <= self.max_bytes:
                    self._store[k] = e.clone()
                    self._bytes += e.nbytes
        return torch.stack([fresh[k] if k in fresh else self._store[k] for k in keys]).transpose(1, 2)

"""Frozen-encoder feature cache (SPEC §5): every view and satellite encoded once per scene.

Works with any reader exposing the GeoDataset API (``load_satellite``, ``load_view``,
``available_views``, ``num_views``).  Entries live in memory and, with ``disk_dir``, as
``<disk_dir>/<encoder hash[:16]>/<scene>.safetensors`` (tensors ``sat``, ``views``,
``available``), so a changed encoder never reads stale features.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_path
from activegeo.utils.precision import autocast


@dataclass
class SceneFeatures:
    """sat (Ns, d); views (M, N, d), zeros for unavailable views; available (M,) bool."""

    sat: torch.Tensor
    views: torch.Tensor
    available: torch.Tensor


def images_to_tensor(images: list[np.ndarray], device) -> torch.Tensor:
    """list of uint8 (H, W, 3) -> float32 (B, 3, H, W) in [0, 1] on ``device``."""
    arr = torch.from_numpy(np.stack(images)).to(device)
    return arr.permute(0, 3, 1, 2).float().div_(255.0)


class FeatureCache:
    """``cache.get(scene) -> SceneFeatures``; ``get_many(scenes)`` encodes the missing ones
    together in batches of ``batch_size`` images.  Encoding runs under ``no_grad`` with the
    localizer's encoders in eval mode (their mode is restored afterwards).

    ``max_in_memory`` bounds the scenes held in memory (least recently used go first); with
    ``disk_dir`` an evicted scene is read back from its file, without it it is re-encoded.
    """

    def __init__(self, localizer, dataset, device, disk_dir: str | Path | None = None,
                 batch_size: int = 128, max_in_memory: int | None = None, precision: str = "fp32"):
        self.loc, self.dataset, self.device = localizer, dataset, torch.device(device)
        self.batch_size, self.precision = batch_size, precision
        self.key = localizer.encoder_hash()
        # features encoded under autocast differ from fp32 ones: they never share a file
        folder = self.key[:16] + ("" if precision == "fp32" else f"-{precision}")
        self.disk = Path(disk_dir) / folder if disk_dir is not None else None
        self.max_in_memory = max_in_memory
        self._mem: OrderedDict[str, SceneFeatures] = OrderedDict()

    def __len__(self) -> int:
        return len(self._mem)

    def get(self, scene: str) -> SceneFeatures:
        return self.get_many([scene])[0]

    def get_many(self, scenes: list[str]) -> list[SceneFeatures]:
        missing = [s for s in dict.fromkeys(scenes) if s not in self._mem and not self._load_disk(s)]
        if missing:
            self._encode(missing)
        found = [self._mem[s] for s in scenes]
        for s in scenes:
            self._mem.move_to_end(s)
        while self.max_in_memory is not None and len(self._mem) > self.max_in_memory:
            self._mem.popitem(last=False)  # the caller still holds what it asked for
        return found

    # --- encoding ------------------------------------------------------------------------
    def _run(self, encode, images: list[np.ndarray]) -> torch.Tensor:
        with autocast(self.precision, self.device):  # stored as float32 whatever the precision
            chunks = [encode(images_to_tensor(images[i:i + self.batch_size], self.device)).float()
                      for i in range(0, len(images), self.batch_size)]
        return torch.cat(chunks)

    @torch.no_grad()
    def _encode(self, scenes: list[str]) -> None:
        encoders = (self.loc.uav_encoder, self.loc.sat_encoder)
        modes = [e.training for e in encoders]
        for e in encoders:
            e.eval()
        try:
            m = self.dataset.num_views
            avail = {s: np.asarray(self.dataset.available_views(s), dtype=bool) for s in scenes}
            sat = self._run(self.loc.encode_satellite, [self.dataset.load_satellite(s) for s in scenes])
            pairs = [(s, v) for s in scenes for v in range(1, m + 1) if avail[s][v - 1]]
            flat = self._run(self.loc.encode_views, [self.dataset.load_view(s, v) for s, v in pairs]) if pairs else None
        finally:
            for e, mode in zip(encoders, modes, strict=True):
                e.train(mode)
        n = 0
        for i, s in enumerate(scenes):
            a = torch.from_numpy(avail[s])
            k = int(a.sum())
            if k == 0:
                raise UserError(f"scene {s} has no available view")
            views = flat.new_zeros((m, *flat.shape[1:]))
            views[a.to(views.device)] = flat[n:n + k]
            n += k
            feats = SceneFeatures(sat[i].clone(), views, a.to(self.device))
            self._mem[s] = feats
            self._save_disk(s, feats)

    # --- disk --------------------------------------------------------------------------
    def _path(self, scene: str) -> Path:
        return self.disk / f"{scene}.safetensors"

    def _save_disk(self, scene: str, f: SceneFeatures) -> None:
        if self.disk is None:
            return
        tensors = {"sat": f.sat.cpu().contiguous(), "views": f.views.cpu().contiguous(),
                   "available": f.available.cpu().to(torch.uint8)}
        with atomic_path(self._path(scene)) as tmp:
            save_file(tensors, str(tmp), metadata={"encoder_sha256": self.key})

    def _load_disk(self, scene: str) -> bool:
        if self.disk is None or not self._path(scene).is_file():
            return False
        path = self._path(scene)
        try:
            t = load_file(str(path), device="cpu")
        except (SafetensorError, OSError) as exc:
            raise UserError(f"unreadable feature cache file ({exc}); delete it to re-encode", path) from None
        if set(t) != {"sat", "views", "available"} or t["views"].shape[0] != self.dataset.num_views:
            raise UserError("feature cache file does not match this dataset; delete it to re-encode", path)
        self._mem[scene] = SceneFeatures(t["sat"].to(self.device), t["views"].to(self.device),
                                         t["available"].bool().to(self.device))
        return True

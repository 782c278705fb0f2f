"""A small folder in CVOGL's exact format (DetGeo's ``dataset/data_loader.py``): ``query/``,
``satellite/`` and ``<name>_{train,val,test}.pth``, lists of 8-tuples
``(_, query_name, satellite_name, _, click_xy, bbox_xyxy, _, class_name)``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

CLASSES = ("building", "bridge", "tank")


def write_cvogl(root: Path, name: str = "CVOGL_DroneAerial", per_split: int = 6, query_wh=(40, 40),
                sat_px: int = 64, seed: int = 0) -> Path:
    """-> ``root/name``; entries 2k and 2k+1 share a satellite image, as CVOGL's may."""
    rng = np.random.default_rng(seed)
    src = root / name
    (src / "query").mkdir(parents=True)
    (src / "satellite").mkdir()
    for split in ("train", "val", "test"):
        rows = []
        for i in range(per_split):
            query, sat = f"{split}_{i:03d}.jpg", f"{split}_sat_{i // 2:03d}.jpg"
            Image.fromarray(rng.integers(0, 255, (query_wh[1], query_wh[0], 3), dtype=np.uint8)).save(src / "query" / query)
            if not (src / "satellite" / sat).exists():
                Image.fromarray(rng.integers(0, 255, (sat_px, sat_px, 3), dtype=np.uint8)).save(src / "satellite" / sat)
            x0, y0 = (int(v) for v in rng.integers(0, sat_px - 16, 2))
            click = [int(rng.integers(0, query_wh[0])), int(rng.integers(0, query_wh[1]))]
            rows.append((i, query, sat, "", click, [x0, y0, x0 + 12, y0 + 10], "", CLASSES[i % 3]))
        torch.save(rows, src / f"{name}_{split}.pth")
    return src

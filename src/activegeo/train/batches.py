"""Training batches for the localizer, drawn deterministically from (seed, step, rank).

Every batch is a pure function of the seed, the step and the rank, so a resumed run sees
exactly the batches the uninterrupted run would have seen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset
from activegeo.models.prompt_encoder import PROMPT_PARTS
from activegeo.utils.seeding import derive_seed

# the 7 non-empty subsets of {P, B, L}
PROMPT_SUBSETS = [
    frozenset(p for j, p in enumerate(PROMPT_PARTS) if mask >> j & 1) for mask in range(1, 8)
]


def step_generator(seed: int, step: int, rank: int, purpose: str) -> torch.Generator:
    return torch.Generator().manual_seed(derive_seed(seed, purpose, step, rank))


def random_subsets(n: int, g: torch.Generator, has_text: list[bool], has_box: list[bool] | None = None) -> list[frozenset]:
    """A random non-empty prompt subset per sample, among those holding a part the sample
    has (every sample has a point): no L alone without text, no B alone without a box."""
    out = []
    for i in range(n):
        have = {"P"} | ({"L"} if has_text[i] else set()) | ({"B"} if has_box is None or has_box[i] else set())
        choices = [s for s in PROMPT_SUBSETS if s & have]
        out.append(choices[int(torch.randint(len(choices), (1,), generator=g))])
    return out


@dataclass
class SingleViewBatch:
    """Stage-0 batch: views (B, 3, U, U), satellites (B, 3, S, S) in [0, 1], targets
    (B, 4) normalized cxcywh on the satellite, prompt items (dicts) and their subsets, the
    samples' scene names."""

    views: torch.Tensor
    satellites: torch.Tensor
    targets: torch.Tensor
    items: list[dict]
    subsets: list[frozenset]
    scenes: list[str]


def single_view_batch(samples: TargetViewDataset, batch_size: int, seed: int, step: int,
                      rank: int = 0) -> SingleViewBatch:
    """Draw ``batch_size`` samples (``samples[i]``) with replacement."""
    g = step_generator(seed, step, rank, "single-view-batch")
    drawn = [samples[i] for i in torch.randint(len(samples), (batch_size,), generator=g).tolist()]
    items = [s["prompt"] for s in drawn]
    subsets = random_subsets(batch_size, g, [bool(it["text"]) for it in items],
                             [it["box"] is not None for it in items])
    return SingleViewBatch(*(torch.stack([s[k] for s in drawn]) for k in ("view", "satellite", "target")),
                           items, subsets, [s["scene"] for s in drawn])


@dataclass
class Trajectory:
    """One multi-view training trajectory: the initial view first, then the others."""

    scene: str
    target: int
    views: list[int]


def sample_trajectories(samples: TargetViewDataset, batch_size: int, min_obs: int, max_obs: int,
                        seed: int, step: int, rank: int = 0, hard: torch.Tensor | None = None,
                        hard_share: float = 0.0) -> tuple[list[Trajectory], torch.Generator]:
    """Initial (scene, target, view) with enough visibility + T-1 random other available views,
    T uniform in [min_obs, max_obs] (SPEC §5 stage 1: 2-4 observations).  With ``hard`` (long (H,)
    indices into ``samples``) and ``hard_share`` > 0, each initial sample comes from ``hard`` with that
    probability (else from all)."""
    g = step_generator(seed, step, rank, "multiview-batch")
    ds: GeoDataset = samples.ds
    out = []
    drawn = torch.randint(len(samples), (batch_size,), generator=g)
    if hard is not None and len(hard) and hard_share > 0:
        pick = torch.rand(batch_size, generator=g) < hard_share
        from_hard = hard[torch.randint(len(hard), (batch_size,), generator=g)]
        drawn = torch.where(pick, from_hard, drawn)
    for i in drawn.tolist():
        scene, target_id, first = samples.samples[i]
        others = np.flatnonzero(ds.available_views(scene)) + 1
        others = others[others != first]
        t = int(torch.randint(min_obs, max_obs + 1, (1,), generator=g))
        pick = torch.randperm(len(others), generator=g)[: t - 1].tolist()
        out.append(Trajectory(scene, target_id, [first, *[int(others[j]) for j in pick]]))
    return out, g

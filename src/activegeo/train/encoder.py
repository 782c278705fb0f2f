"""View-robust encoder trainer (``activegeo train encoder``; ours, SPEC §5).

Trains a :class:`~activegeo.models.reid.ReidBody` on exact correspondences that SynthGeo
knows: for a random scene and two drone views that both show a target (visibility >=
``min_visibility``), the target's cell in view a, in view b and on the satellite are
positives; every other cell of the batch (the look-alikes of the scene first) is a
negative.  Symmetric InfoNCE drone -> drone and drone <-> satellite.  The result is frozen
in the localizer (``image_backbone=dual``, ``reid_encoder=RUN``).

Batches are a pure function of (seed, step, rank), so ``--resume`` continues exactly.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset, to_tensor
from activegeo.models.checkpoint import (
    checkpoint_dir,
    load_state_strict,
    model_dir,
    read_checkpoint,
    save_checkpoint,
)
from activegeo.models.reid import ReidBody, cell_infonce, point_cell
from activegeo.train.common import (
    DistContext,
    check_run_key,
    init_distributed,
    is_finished,
    load_training_state,
    log_step,
    optimizer_step,
    publish_checkpoint,
    run_key,
    save_run,
    save_training_state,
    start_or_resume,
    training_loop,
    warmup_cosine,
)
from activegeo.utils.config import input_path, output_path
from activegeo.utils.errors import UserError
from activegeo.utils.precision import autocast, resolve_precision
from activegeo.utils.seeding import derive_seed, seed_everything

KIND = "reid-encoder"


@dataclass
class EncoderTrainConfig:
    """Settings of one view-robust encoder run (saved as ``train_config.json``)."""

    data: str = input_path()
    """Dataset root (SPEC §3 layout); trains on its ``train`` split."""
    out: str = output_path()
    """Run folder: checkpoints, logs, resolved config."""
    steps: int = 1500
    """Optimizer steps."""
    batch_size: int = 32
    """Scene / view-pair samples per step."""
    lr: float = 2e-3
    warmup: int = 50
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    tau: float = 0.1
    """InfoNCE temperature."""
    min_visibility: float = 0.5
    """Both views must show at least this share of the target."""
    dim: int = 64
    """Embedding width e."""
    widths: tuple[int, int, int] = (48, 96, 128)
    """Channel widths of the encoder's three stages."""
    extra_blocks: int = 2
    """Extra residual blocks after the last stage."""
    checkpoint_every: int = 250
    """Steps between checkpoints (the last step is always one)."""
    log_every: int = 25
    """Steps between logged scalars."""
    seed: int = 0
    """Seed of the initial weights and the batches."""
    precision: str = "auto"
    """fp32, bf16 or auto (bf16 where the hardware has fast bf16 units)."""
    resume: bool = False


_DEMO = EncoderTrainConfig()
PRESETS: dict[str, EncoderTrainConfig] = {
    "tiny": EncoderTrainConfig(steps=20, batch_size=4, warmup=2, checkpoint_every=10, log_every=5, dim=16,
                               widths=(8, 16, 16), extra_blocks=1),
    "demo": _DEMO, "paper": _DEMO, "large": _DEMO,
}


def preset(name: str) -> EncoderTrainConfig:
    """A copy of preset ``name``'s encoder settings."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r} (choose from {sorted(PRESETS)})")
    return copy.deepcopy(PRESETS[name])


@dataclass
class CorrespondenceBatch:
    """views_a, views_b (B, 3, U, U) and sats (B, 3, S, S) in [0, 1]; cells (K, 3) long: per
    positive its flat index into the batch's view-a cells, view-b cells and satellite cells
    (row b owns cells b*N .. b*N + N - 1); positives: (scene, target, view a, view b) per row
    of ``cells``."""

    views_a: torch.Tensor
    views_b: torch.Tensor
    sats: torch.Tensor
    cells: torch.Tensor
    positives: list[tuple[str, int, int, int]]


class CorrespondencePairs:
    """The scenes' (target, view) visibility index: which view pairs can serve as positives."""

    def __init__(self, samples: TargetViewDataset, min_visibility: float):
        self.samples, self.ds = samples, samples.ds
        self.good: dict[str, dict[int, np.ndarray]] = {}  # scene -> target -> 1-based view ids
        for t in self.ds.targets:
            ok = (self.ds.available_views(t.scene) & (t.visibility >= min_visibility)
                  & np.array([p is not None for p in t.points]))
            views = np.flatnonzero(ok) + 1
            if len(views) >= 2:
                self.good.setdefault(t.scene, {})[t.target] = views
        self.scenes = sorted(self.good)
        if not self.scenes:
            raise UserError(f"no target is seen by two views with visibility >= {min_visibility}",
                            self.ds.root)

    def batch(self, batch_size: int, seed: int, step: int, rank: int = 0) -> CorrespondenceBatch:
        """``batch_size`` (scene, view a, view b) samples; every target both views show is a positive."""
        g = np.random.default_rng(derive_seed(seed, "encoder-batch", step, rank))
        va, vb, sats, cells, who = [], [], [], [], []
        for i in range(batch_size):
            scene = self.scenes[int(g.integers(len(self.scenes)))]
            targets = self.good[scene]
            first = list(targets)[int(g.integers(len(targets)))]
            a, b = (int(v) for v in g.choice(targets[first], size=2, replace=False))
            img_a, img_b = self.samples.view(scene, a), self.samples.view(scene, b)
            sat = self.samples.satellite(scene)
            grid_v = (-(-img_a.shape[0] // 8), -(-img_a.shape[1] // 8))
            grid_s = (-(-sat.shape[0] // 8), -(-sat.shape[1] // 8))
            n_v, n_s = grid_v[0] * grid_v[1], grid_s[0] * grid_s[1]
            for tid, views in targets.items():  # every target both views show is a positive
                if a in views and b in views:
                    t = self.ds.target(scene, tid)
                    box = t.sat_box
                    centre = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
                    cells.append([i * n_v + point_cell(t.points[a - 1], img_a.shape[1], grid_v),
                                  i * n_v + point_cell(t.points[b - 1], img_b.shape[1], grid_v),
                                  i * n_s + point_cell(centre, sat.shape[1], grid_s)])
                    who.append((scene, tid, a, b))
            va.append(to_tensor(img_a))
            vb.append(to_tensor(img_b))
            sats.append(to_tensor(sat))
        return CorrespondenceBatch(torch.stack(va), torch.stack(vb), torch.stack(sats),
                                   torch.tensor(cells, dtype=torch.long), who)


def correspondence_loss(body: torch.nn.Module, batch: CorrespondenceBatch, tau: float) -> dict:
    """Symmetric InfoNCE: drone a <-> drone b and each drone view <-> satellite."""
    fa = body(batch.views_a).flatten(0, 1)  # (B*N, e)
    fb = body(batch.views_b).flatten(0, 1)
    fs = body(batch.sats).flatten(0, 1)  # (B*Ns, e)
    ca, cb, cs = batch.cells.unbind(1)
    drone = (cell_infonce(fa[ca], fb, cb, tau) + cell_infonce(fb[cb], fa, ca, tau)) / 2
    sat = (cell_infonce(fa[ca], fs, cs, tau) + cell_infonce(fb[cb], fs, cs, tau)
           + cell_infonce(fs[cs], fa, ca, tau) + cell_infonce(fs[cs], fb, cb, tau)) / 4
    return {"loss": drone + sat, "drone": drone.detach(), "satellite": sat.detach()}


def train_encoder(cfg: EncoderTrainConfig, ctx: DistContext | None = None, progress: bool = True) -> Path:
    """Train (or resume) one encoder run; returns the run folder. Rank 0 saves."""
    ctx = ctx or init_distributed()
    run = Path(cfg.out)
    key = run_key(cfg)
    check_run_key(run, key)
    found = start_or_resume(run, cfg.resume)
    if is_finished(found):
        return run
    precision = resolve_precision(cfg.precision, ctx.device)
    seed_everything(cfg.seed + ctx.rank)
    pairs = CorrespondencePairs(TargetViewDataset(GeoDataset(cfg.data, "train")), cfg.min_visibility)
    body = ReidBody(cfg.dim, tuple(cfg.widths), cfg.extra_blocks)
    if found is not None:
        load_reid_body(found[0], into=body)
    body = body.to(ctx.device).train()
    params = list(body.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = warmup_cosine(opt, cfg.warmup, cfg.steps)
    start = load_training_state(found[0], opt, sched)[0] if found is not None else 0
    if ctx.is_main:
        run.mkdir(parents=True, exist_ok=True)
        save_run(run, cfg, key, world_size=ctx.world_size, precision_resolved=precision)
    t0 = time.time()
    with training_loop(run, ctx, start, cfg.steps, "train encoder", progress) as (bar, logger):
        for step in bar:
            b = pairs.batch(cfg.batch_size, cfg.seed, step, ctx.rank)
            b = dataclasses.replace(b, views_a=b.views_a.to(ctx.device), views_b=b.views_b.to(ctx.device),
                                    sats=b.sats.to(ctx.device), cells=b.cells.to(ctx.device))
            with autocast(precision, ctx.device):
                terms = correspondence_loss(body, b, cfg.tau)
            grad_norm = optimizer_step(terms["loss"], params, opt, sched, cfg.grad_clip, ctx, step, run)
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
                log_step(logger, bar, ctx, sched, terms, grad_norm, step, start, t0)
            if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
                if ctx.is_main:
                    folder = checkpoint_dir(run, step + 1)
                    save_reid_body(folder, body, extra={"step": step + 1})
                    save_training_state(folder, step + 1, opt, sched)
                    publish_checkpoint(run, step + 1, done=step + 1 == cfg.steps)
                ctx.barrier()
    if start >= cfg.steps and ctx.is_main:
        publish_checkpoint(run, start, done=True)
    ctx.barrier()
    return run


def save_reid_body(folder: Path, body: ReidBody, extra: dict | None = None) -> None:
    widths = [body.body[i].conv.out_channels for i in range(3)]
    save_checkpoint(folder, body, KIND, {"dim": body.dim, "widths": widths,
                                         "extra_blocks": len(body.body) - 3}, extra=extra)


def load_reid_body(folder: str | Path, into: ReidBody | None = None) -> tuple[ReidBody, dict]:
    """(the encoder saved in checkpoint ``folder``, or copied ``into`` a body of that shape;
    its config numbers ``dim``, ``widths``, ``extra_blocks``)."""
    meta, state, _ = read_checkpoint(folder, KIND)
    c = meta["config"]
    body = into or ReidBody(int(c["dim"]), tuple(c["widths"]), int(c["extra_blocks"]))
    load_state_strict(body, state, Path(folder))
    return body, c


def load_trained_encoder(run: str | Path) -> tuple[ReidBody, dict]:
    """(frozen encoder in eval mode, its config numbers) of an encoder run folder."""
    body, c = load_reid_body(model_dir(Path(run)))
    return body.eval().requires_grad_(False), c

"""Localizer trainer: stage ``single`` (MoPT base) and stage ``multiview`` (ActiveMoPT).

Stage single trains the whole model on one view with a random non-empty prompt subset
(and, switchable, the target-centre auxiliary and dihedral satellite augmentation).
Stage multiview starts from a single-view run, freezes the encoders and Attn_init, and
trains on 2-4 observations per trajectory from the feature cache with
L_MV = L_Det(1) + L_Det(T) + L_PI.

Batches are a pure function of (seed, step, rank) (see :mod:`activegeo.train.batches`),
so ``--resume`` continues exactly where a killed run stopped.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.data.samples import TargetViewDataset, prompt_item, satellite_target
from activegeo.eval.ambiguity import ambiguous_samples
from activegeo.geometry.pose_prior import pose_prior_for
from activegeo.models.augment import augment_batch
from activegeo.models.baselines import kmeans_anchors, needs_anchors
from activegeo.models.checkpoint import (
    checkpoint_dir,
    load_localizer,
    model_dir,
    save_localizer,
)
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.losses import multiview_loss, reid_loss, single_view_loss
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.models.registry import architecture_of, build_model, is_multiview
from activegeo.models.reid import DualEncoder, point_cell
from activegeo.models.tokenizer import HFTokenizer, WordTokenizer
from activegeo.train.batches import random_subsets, sample_trajectories, single_view_batch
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
from activegeo.train.sat_embeddings import SatelliteEmbeddingCache
from activegeo.utils.config import input_path, output_path
from activegeo.utils.errors import UserError
from activegeo.utils.precision import autocast, resolve_precision, to_fp32
from activegeo.utils.seeding import seed_everything


@dataclass
class LocalizerTrainConfig:
    """Settings of one localizer training run (saved as ``train_config.json``)."""

    data: str = input_path()
    """Dataset root (SPEC §3 layout)."""
    out: str = output_path()
    """Run folder: checkpoints, logs, resolved config."""
    stage: str = "single"
    """``single`` (MoPT base, whole model) or ``multiview`` (Attn_mv + decoder)."""
    init: str | None = input_path(None)
    """Single-view run folder to start stage multiview from (required there)."""
    steps: int = 2000
    """Optimizer steps."""
    batch_size: int = 32
    """Samples (trajectories in stage multiview) per step and process."""
    lr: float = 5e-4
    warmup: int = 100
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    checkpoint_every: int = 250
    """Steps between checkpoints (the last step is always one)."""
    log_every: int = 25
    """Steps between logged scalars."""
    seed: int = 0
    """Seed of the initial weights, batches and augmentation."""
    aux_centre: bool = True
    """Target-centre CE on the satellite cell logits (ours, SPEC §5)."""
    dihedral: bool = True
    """Dihedral satellite augmentation with world-frame words rotated (stage single only)."""
    min_obs: int = 2
    """Stage multiview: fewest observations of a training trajectory."""
    max_obs: int = 4
    """Stage multiview: most observations of a training trajectory."""
    use_pi: bool = True
    """Stage multiview: the Preserve-Improve loss (off: ablation)."""
    tau: float = 0.5
    """Success IoU threshold τ of the Preserve-Improve loss."""
    pi_weights: tuple[float, float, float] = (3.0, 1.0, 0.5)
    """Preserve-Improve weights (w_s, w_m, w_r)."""
    every_step: bool = False
    """Supervise every step instead of first + final (ablation)."""
    reuse_init: bool = False
    """Reuse Attn_init for later views instead of Attn_mv (ablation; trains no Attn_mv)."""
    mv_from_init: bool = True
    """Stage multiview starts Attn_mv as a copy of the trained Attn_init (it already knows how
    to read a view) instead of the base's untrained Attn_mv."""
    mv_gate: bool = False
    """Stage multiview: gate each later view's update, closed at the start (ours; see
    ``Localizer.enable_mv_gate``): before training, more views answer exactly as one."""
    pose_prior: bool = False
    """Stage multiview: every decode adds the prompt's pose prior, as the demo's evaluation does
    (ours, ``geometry.pose_prior``; needs camera poses in the manifest)."""
    epipolar: bool = False
    """Stage multiview, with the pose prior: Attn_mv's re-id match in every later view adds the
    prompt's epipolar band there, as ``eval --epipolar`` does (ours)."""
    ambiguous_share: float = 0.0
    """Stage multiview: share of trajectories that start from an initial view where a look-alike
    fits the prompt's ground track (``eval.ambiguity``; ours): the cases a later view can
    resolve, about one in seven of the demo's (target, view) pairs (0 = draw uniformly)."""
    max_scenes: int | None = None
    """Stage multiview: train on at most this many training scenes (bounds the feature cache)."""
    aux_ground: float = 1.0
    """Stage single with re-id (``image_backbone=dual``): weight of the grounding head's
    cross-entropy against the target's cell in the prompt's own view (ours)."""
    aux_reid: float = 0.0
    """Multiview: weight of the re-identification auxiliary (ours): Attn_mv's attention over
    each later view is trained by cross-entropy to point at the target's cell there."""
    precision: str = "auto"
    """fp32, bf16 or auto (bf16 autocast where the hardware has fast bf16 units)."""
    model: dict = field(default_factory=dict)
    """Stage single: an architecture NAME (mopt; or a passive baseline: detgeo, ocgnet, recot,
    trogeo) or a builder setting KEY=VALUE (models.localizer.DEFAULTS), e.g. d=96,
    image_backbone=dinov2, dinov2_path=/models/dinov2."""
    pretrained_lr_mult: float = 0.1
    """lr multiplier of pretrained backbones fine-tuned with ``--model freeze_pretrained=false``."""
    resume: bool = False


# the re-identification auxiliary's answer: the target's cell in a view that shows this much of it
REID_MIN_VISIBILITY = 0.15

# presets: the demo ones are the demo's schedule (19-37 min in all on 2 CPU cores, docs/experiments.md, "Time";
# stage 1 at 3,000 steps: at 1,500 it had not converged); "baseline" is stage single of a passive
# baseline (Table 1(a)), shorter than MoPT's for CPU time
_TINY_MODEL = {"d": 32, "ffn": 64, "num_queries": 4, "decoder_layers": 1, "cnn_widths": [8, 16, 32]}
_DEMO = {
    "single": LocalizerTrainConfig(steps=3500, batch_size=32, lr=1e-3, warmup=150, checkpoint_every=250),
    "multiview": LocalizerTrainConfig(stage="multiview", steps=3000, batch_size=32, lr=2e-4, warmup=50,
                                      checkpoint_every=250, max_scenes=600),
    "baseline": LocalizerTrainConfig(steps=1500, batch_size=32, lr=5e-4, warmup=150, checkpoint_every=250),
}
PRESETS: dict[str, dict[str, LocalizerTrainConfig]] = {
    "tiny": {
        "single": LocalizerTrainConfig(steps=40, batch_size=8, lr=1e-3, warmup=5, checkpoint_every=20,
                                       log_every=10, model=_TINY_MODEL),
        "multiview": LocalizerTrainConfig(stage="multiview", steps=20, batch_size=8, lr=5e-4, warmup=2,
                                          checkpoint_every=10, log_every=5),
        "baseline": LocalizerTrainConfig(steps=20, batch_size=8, lr=1e-3, warmup=5, checkpoint_every=10,
                                         log_every=5, model={"d": 32, "cnn_widths": [8, 16, 32]}),
    },
    "demo": _DEMO, "paper": _DEMO, "large": _DEMO,
}


def preset(name: str, stage: str = "single") -> LocalizerTrainConfig:
    """A copy of preset ``name``'s settings for ``stage`` (single, multiview, or baseline)."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r} (choose from {sorted(PRESETS)})")
    return copy.deepcopy(PRESETS[name][stage])


def _build_or_resume(cfg: LocalizerTrainConfig, train: GeoDataset, found: tuple[Path, dict] | None):
    """-> (localizer, tokenizer, resumed checkpoint folder or None)."""
    if found is not None:
        loc, tok, _ = load_localizer(found[0], reuse_init_for_mv=cfg.reuse_init)
        return loc, tok, found[0]
    if cfg.stage == "single":
        tok = _tokenizer(cfg.model, train)
        # image sizes come from the data: prompts are normalized by them
        settings = {**cfg.model, **_image_sizes(train), "vocab_size": tok.vocab_size}
        body = None
        if settings.get("image_backbone") == "dual":
            body, settings = _reid_settings(settings)
        if needs_anchors(settings) and "anchors" not in settings:
            settings["anchors"] = kmeans_anchors(_sat_box_sizes(train, settings["sat_px"]), seed=cfg.seed)
        try:
            loc = build_model(**settings)
        except TypeError as exc:  # an unknown --model setting
            raise UserError(str(exc)) from None
        if body is not None:  # both sides start from the same frozen view-robust encoder
            for side in (loc.uav_encoder, loc.sat_encoder):
                side.reid.load_state_dict(body.state_dict())
        return loc, tok, None
    if not cfg.init:
        raise UserError("stage multiview needs --init: the single-view run to start from")
    loc, tok, _ = load_localizer(model_dir(Path(cfg.init)), reuse_init_for_mv=cfg.reuse_init)
    if not is_multiview(loc):
        raise UserError(f"--init holds a single-view {architecture_of(loc)!r} baseline; stage multiview "
                        "needs a MoPT run", cfg.init)
    if cfg.mv_from_init:
        loc.attn_mv.load_state_dict(loc.attn_init.state_dict())
    if cfg.mv_gate:
        loc.enable_mv_gate()
    return loc, tok, None


def _reid_settings(settings: dict):
    """The trained encoder named by ``reid_encoder`` and the settings with its shape numbers."""
    from activegeo.train.encoder import load_trained_encoder

    if not settings.get("reid_encoder"):
        raise UserError("image_backbone=dual needs --model reid_encoder=RUN (an `activegeo train "
                        "encoder` run folder)")
    body, numbers = load_trained_encoder(settings["reid_encoder"])
    return body, {**settings, "reid_dim": numbers["dim"], "reid_widths": list(numbers["widths"]),
                  "reid_extra_blocks": numbers["extra_blocks"]}


def _tokenizer(model: dict, train: GeoDataset):
    """CLIP's own tokenizer (from its folder) for the CLIP text encoder, else a word
    vocabulary built from the training texts."""
    if model.get("text_backbone") == "clip":
        return HFTokenizer(model.get("clip_path"))
    return WordTokenizer.build(t.text for t in train.targets if t.text)


def _sat_box_sizes(ds: GeoDataset, sat_px: int) -> np.ndarray:
    """(n, 2) normalized (w, h) of the training targets' satellite boxes (for anchor fitting)."""
    boxes = np.array([t.sat_box for t in ds.targets], dtype=np.float64)
    return (boxes[:, 2:] - boxes[:, :2]) / float(sat_px)


def _image_sizes(ds: GeoDataset) -> dict:
    scene = ds.scenes[0]
    return {"uav_px": int(ds.load_view(scene, int(ds.available_views(scene).argmax()) + 1).shape[1]),
            "sat_px": int(ds.load_satellite(scene).shape[1])}


def _trainable(loc, stage: str, reuse_init: bool) -> list[torch.nn.Parameter]:
    """Switch requires_grad for ``stage`` and return the parameters that train.  What the
    model reports in ``frozen_modules`` (frozen pretrained backbones, the view-robust
    encoder) never trains."""
    frozen = list(loc.frozen_modules().values())
    if stage == "multiview":
        frozen += loc.frozen_in_multiview()
        if reuse_init:  # the ablation never uses Attn_mv
            frozen.append(loc.attn_mv)
    loc.requires_grad_(True)
    for module in frozen:
        module.requires_grad_(False)
    return [p for p in loc.parameters() if p.requires_grad]


def _param_groups(loc, params: list[torch.nn.Parameter], lr: float, pretrained_lr_mult: float) -> list[dict]:
    """Optimizer groups: fine-tuned pretrained backbones (``freeze_pretrained=false``) at
    ``lr * pretrained_lr_mult``, everything else at ``lr``."""
    tuned = {id(p) for m in loc.pretrained_backbones().values() for p in m.model.parameters()}
    groups = [{"params": [p for p in params if id(p) not in tuned], "lr": lr},
              {"params": [p for p in params if id(p) in tuned], "lr": lr * pretrained_lr_mult}]
    return [g for g in groups if g["params"]]


def _single_step(cfg, loc, samples, tok, step, ctx, g_aug, precision, sat_cache=None):
    """One base step's loss terms; ``sat_cache``: a :class:`SatelliteEmbeddingCache` for a dual encoder."""
    batch = single_view_batch(samples, cfg.batch_size, cfg.seed, step, ctx.rank)
    sats, targets = batch.satellites, batch.targets
    items = batch.items
    keys = [(s, 0, False) for s in batch.scenes]  # (scene, quarter turns, mirrored)
    if cfg.dihedral:
        sats, targets, texts, ks, flips = augment_batch(sats, targets, g_aug, [it["text"] for it in items])
        items = [{**it, "text": t} for it, t in zip(items, texts, strict=True)]
        keys = list(zip(batch.scenes, ks.tolist(), flips.tolist(), strict=True))
    dev = ctx.device
    # the baselines are point-prompt methods (Table 1(a)); MoPT trains on random prompt subsets
    subsets = batch.subsets if is_multiview(loc) else [frozenset("P")] * len(items)
    prompt = make_prompt_batch(items, batch.views.shape[-1], tok, subsets).to(dev)
    with autocast(precision, dev):
        sats = sats.to(dev)
        if sat_cache is None:
            sat_tokens = loc.encode_satellite(sats)
        else:
            sat_tokens = loc.encode_satellite(sats, reid_emb=sat_cache.get(keys, sats))
        view_tokens = loc.encode_views(batch.views.to(dev))[:, None]
        mask = torch.ones(view_tokens.shape[:2], dtype=torch.bool, device=dev)
        out = to_fp32(loc(sat_tokens, view_tokens, mask, prompt)[0])
    if not is_multiview(loc):  # a baseline trains with its own published loss
        return loc.single_view_loss(out, targets.to(dev), aux_centre=cfg.aux_centre)
    terms = single_view_loss(out, targets.to(dev), loc.sat_grid, weights={"centre": 1.0 if cfg.aux_centre else 0.0})
    if "grounding" in out and cfg.aux_ground > 0:
        px, grid = batch.views.shape[-1], loc.uav_encoder.grid(batch.views.shape[-1])
        cells = torch.tensor([point_cell(it["point"], px, grid) for it in items], device=dev)
        terms["ground"] = torch.nn.functional.cross_entropy(out["grounding"], cells)
        terms["loss"] = terms["loss"] + cfg.aux_ground * terms["ground"]
    return terms


def _trajectory_priors(prior, trajs, prompt, loc, epipolar: bool, device) -> dict:
    """``Localizer.forward``'s prior arguments for a stage-multiview batch: the prompts' pose
    prior (B, Ns) and, with ``epipolar``, each trajectory's bands in its views (B, T, N),
    zeros on padded steps; {} without a prior."""
    if prior is None:
        return {}
    first = torch.tensor([t.views[0] for t in trajs])
    where = prompt.location().cpu()
    out = {"sat_log_prior": prior.log_prior(first, where).to(device)}
    if epipolar:
        bands = prior.view_log_prior(first, where, loc.view_grid)  # (B, M, N)
        T = max(len(t.views) for t in trajs)
        steps = torch.zeros(len(trajs), T, bands.shape[2])
        for i, t in enumerate(trajs):
            steps[i, : len(t.views)] = bands[i, torch.tensor(t.views) - 1]
        out["view_log_prior"] = steps.to(device)
    return out


def _multiview_step(cfg, loc, samples, tok, cache, step, ctx, precision, prior=None, hard=None):
    trajs, g = sample_trajectories(samples, cfg.batch_size, cfg.min_obs, cfg.max_obs, cfg.seed,
                                   step, ctx.rank, hard, cfg.ambiguous_share)
    ds, dev = samples.ds, ctx.device
    feats = cache.get_many([t.scene for t in trajs])
    T = max(len(t.views) for t in trajs)
    n, d = feats[0].views.shape[1:]
    views = torch.zeros(len(trajs), T, n, d, device=dev)
    mask = torch.zeros(len(trajs), T, dtype=torch.bool, device=dev)
    items, targets = [], []
    reid_cells = torch.full((len(trajs), T), -100, dtype=torch.long)  # -100: no answer (ignored)
    for i, (traj, f) in enumerate(zip(trajs, feats, strict=True)):
        ids = torch.tensor(traj.views) - 1
        views[i, : len(ids)] = f.views[ids].to(dev)
        mask[i, : len(ids)] = True
        t = ds.target(traj.scene, traj.target)
        items.append(prompt_item(t, traj.views[0], loc.config["uav_px"]))
        for j, v in enumerate(traj.views[1:], start=1):
            if t.points[v - 1] is not None and t.visibility[v - 1] >= REID_MIN_VISIBILITY:
                reid_cells[i, j] = point_cell(t.points[v - 1], loc.config["uav_px"],
                                              loc.uav_encoder.grid(loc.config["uav_px"]))
        targets.append(satellite_target(t, loc.config["sat_px"], loc.config["sat_px"]))
    subsets = random_subsets(len(trajs), g, [bool(it["text"]) for it in items])
    prompt = make_prompt_batch(items, loc.config["uav_px"], tok, subsets).to(dev)
    sat = torch.stack([f.sat for f in feats]).to(dev)
    with autocast(precision, dev):
        outs = to_fp32(loc(sat, views, mask, prompt, first_and_last_only=not cfg.every_step,
                             view_attn=cfg.aux_reid > 0,
                             **_trajectory_priors(prior, trajs, prompt, loc, cfg.epipolar, dev)))
    if not cfg.every_step:  # outs = [step 1, each sample's last step]
        mask = torch.ones(len(trajs), 2, dtype=torch.bool, device=dev)
    w_s, w_m, w_r = cfg.pi_weights
    terms = multiview_loss(outs, torch.stack(targets).to(dev), mask, loc.sat_grid,
                           weights={"centre": 1.0 if cfg.aux_centre else 0.0},
                           every_step=cfg.every_step, use_pi=cfg.use_pi, tau=cfg.tau,
                           w_s=w_s, w_m=w_m, w_r=w_r)
    if cfg.aux_reid > 0:
        terms["reid"] = reid_loss(outs[-1]["view_attn"], reid_cells.to(dev))
        terms["loss"] = terms["loss"] + cfg.aux_reid * terms["reid"]
    return terms


def train_localizer(cfg: LocalizerTrainConfig, ctx: DistContext | None = None, progress: bool = True) -> Path:
    """Train (or resume) one localizer run; returns the run folder. Rank 0 saves."""
    if cfg.stage not in ("single", "multiview"):
        raise UserError(f"--stage must be single or multiview (got {cfg.stage!r})")
    if (cfg.pose_prior or cfg.epipolar or cfg.ambiguous_share) and cfg.stage != "multiview":
        raise UserError("--pose-prior, --epipolar and --ambiguous-share train in stage multiview only")
    if not 0 <= cfg.ambiguous_share <= 1:
        raise UserError(f"--ambiguous-share must be in [0, 1] (got {cfg.ambiguous_share})")
    if cfg.epipolar and not cfg.pose_prior:
        raise UserError("the epipolar band needs the pose prior (--pose-prior)")
    ctx = ctx or init_distributed()
    run = Path(cfg.out)
    key = run_key(cfg)
    check_run_key(run, key)
    found = start_or_resume(run, cfg.resume)
    if is_finished(found):
        return run  # finished earlier: nothing to do
    precision = resolve_precision(cfg.precision, ctx.device)
    seed_everything(cfg.seed + ctx.rank)
    train = GeoDataset(cfg.data, "train")
    samples = TargetViewDataset(train)
    if len(samples) == 0:
        raise UserError("no training samples (no target visible enough in any view)", cfg.data)
    loc, tok, resumed_from = _build_or_resume(cfg, train, found)
    loc = loc.to(ctx.device)
    params = _trainable(loc, cfg.stage, cfg.reuse_init)
    loc.train()
    opt = torch.optim.AdamW(_param_groups(loc, params, cfg.lr, cfg.pretrained_lr_mult), lr=cfg.lr,
                            weight_decay=cfg.weight_decay)
    sched = warmup_cosine(opt, cfg.warmup, cfg.steps)
    start = 0
    if resumed_from is not None:
        start, _ = load_training_state(resumed_from, opt, sched)
    if ctx.is_main:
        run.mkdir(parents=True, exist_ok=True)
        save_run(run, cfg, key, world_size=ctx.world_size, model_resolved=loc.config,
                 precision_resolved=precision)
    cache = sat_cache = prior = hard = None
    if cfg.stage == "single" and isinstance(loc.sat_encoder, DualEncoder):
        sat_cache = SatelliteEmbeddingCache(loc.sat_encoder)
    if cfg.stage == "multiview":
        scenes = train.scenes[: cfg.max_scenes] if cfg.max_scenes else train.scenes
        keep = set(scenes)
        samples.samples = [s for s in samples.samples if s[0] in keep]
        cache = FeatureCache(loc, train, ctx.device, precision=precision)
        if cfg.pose_prior:
            prior = pose_prior_for(train, loc.sat_grid)
        if cfg.ambiguous_share > 0:
            found = ambiguous_samples(train, samples.samples, prior or pose_prior_for(train, loc.sat_grid))
            if not found:
                raise UserError("--ambiguous-share: no training sample has a look-alike on its prompt's track",
                                cfg.data)
            hard = torch.tensor(found)  # built once: the sampler indexes it every step
    g_aug = torch.Generator().manual_seed(cfg.seed * 1000 + ctx.rank)
    t0 = time.time()
    with training_loop(run, ctx, start, cfg.steps, f"train localizer ({cfg.stage})", progress) as (bar, logger):
        for step in bar:
            g_aug.manual_seed(cfg.seed * 1_000_003 + step * 7919 + ctx.rank)
            if cfg.stage == "single":
                terms = _single_step(cfg, loc, samples, tok, step, ctx, g_aug, precision, sat_cache)
            else:
                terms = _multiview_step(cfg, loc, samples, tok, cache, step, ctx, precision, prior, hard)
            grad_norm = optimizer_step(terms["loss"], params, opt, sched, cfg.grad_clip, ctx, step, run)
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
                log_step(logger, bar, ctx, sched, terms, grad_norm, step, start, t0, _gate_charts(loc))
            if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
                _save(run, step + 1, loc, tok, opt, sched, ctx, done=step + 1 == cfg.steps)
    if start >= cfg.steps and ctx.is_main:  # resumed a run whose last checkpoint was the final step
        publish_checkpoint(run, start, done=True)
    ctx.barrier()
    return run


def _gate_charts(loc) -> dict:
    """How far a gated localizer lets later views move the query and the target slot (0..1)."""
    if getattr(loc, "mv_gate", None) is None:
        return {}
    return {"mv_gate_query": loc.gate_opening(0).item(), "mv_gate_slot": loc.gate_opening(1).item()}


def _save(run: Path, step: int, loc, tok, opt, sched, ctx: DistContext, done: bool) -> None:
    if ctx.is_main:
        folder = checkpoint_dir(run, step)
        save_localizer(folder, loc, tok, extra={"step": step})
        save_training_state(folder, step, opt, sched)
        publish_checkpoint(run, step, done=done)
    ctx.barrier()


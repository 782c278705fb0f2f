"""Supervised fine-tuning of the action policy on oracle decisions (SPEC §8):
``activegeo train sft``.

L_SFT = BCE(stop) + masked CE(view) (:func:`activegeo.policy.policy.sft_loss`) over every
decision of an oracle run; AdamW with warm-up + cosine over the epochs.  After each epoch
the greedy policy runs closed-loop on the ``val`` split (never test or zero-shot) and the
checkpoint with the best val mIoU (ties -> fewer views) is kept in ``<run>/best``.

Run folder: ``ckpt-XXXXXXX/`` (policy weights + optimizer/scheduler/RNG, the last epoch,
behind ``latest.json``; ``--resume`` continues from it), ``best/`` (the selected policy),
``train_config.json``, ``log.jsonl`` (``losses/stop_bce``, ``losses/view_ce``,
``val/miou``, ``val/avg_views``), ``metrics.json`` (val metrics of the selected epoch).
Batches are a pure function of (seed, epoch, rank), so a resumed run matches the
uninterrupted one.  Under torchrun each rank takes its share of every epoch's permutation
and gradients are averaged over ranks; rank 0 saves.
"""

from __future__ import annotations

import copy
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from activegeo.data.dataset import Episode, GeoDataset
from activegeo.eval.run import evaluate
from activegeo.models.checkpoint import checkpoint_dir, load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.policy.checkpoint import BEST_DIR
from activegeo.policy.policy import VIEW_FRAMES, ActionPolicy, PolicyConfig, sft_loss
from activegeo.rollout.policies import LearnedPolicy
from activegeo.train.common import (
    DistContext,
    check_run_key,
    init_distributed,
    is_finished,
    load_training_state,
    optimizer_step,
    publish_checkpoint,
    run_key,
    save_run,
    save_training_state,
    start_or_resume,
    training_loop,
    warmup_cosine,
)
from activegeo.train.oracle import (
    join_trajectories,
    load_trajectories,
    localizer_identity,
    select_episodes,
)
from activegeo.utils.config import input_path, output_path
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json
from activegeo.utils.precision import resolve_precision
from activegeo.utils.seeding import derive_seed, seed_everything

METRICS_FILE = "metrics.json"


@dataclass
class SFTConfig:
    """Settings of one SFT run (saved as ``train_config.json``)."""

    oracle: str = input_path()
    """Oracle trajectories folder (``activegeo train oracle``)."""
    localizer: str = input_path()
    """The localizer run the oracle used (checked by weight hash)."""
    data: str = input_path()
    """Dataset root; its ``val`` split selects the checkpoint."""
    out: str = output_path()
    """Run folder: checkpoints, ``best/``, logs, metrics."""
    epochs: int = 24
    """Passes over the oracle decisions."""
    batch_size: int = 256
    """Decisions per optimizer step and process."""
    lr: float = 1e-4
    warmup: int = 50
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    hidden: int = 256
    """Width of the policy's hidden layers."""
    history_dim: int = 64
    """Width of the observation-history embedding."""
    layers: int = 2
    """Hidden layers of each policy head."""
    use_history: bool = True
    """False = the "without observation-history embedding" ablation."""
    view_frame: str = "absolute"
    """The policy's view frame: ``absolute`` = viewpoint ids (SPEC §6); ``initial`` = ours, the
    history and view head in the initial view's azimuth frame (``policy.PolicyConfig``)."""
    stop_balance: bool = False
    """Weight the oracle's Continue decisions in the stop BCE by (#Stop / #Continue), so both
    classes weigh the same (ours; off = SPEC §8).  When the oracle rarely continues, the
    plain BCE's stop head is above 0.5 in every state and SFT never takes a second view."""
    view_target: str = "oracle"
    """What the view head learns: ``oracle`` = the CE on the oracle's pick (SPEC §8); ``gain`` =
    ours: regress the view logits onto every scored view's look-ahead gain / ``view_tau``
    (``policy.sft_loss``), the expected gain instead of the argmax's winner."""
    view_tau: float = 0.01
    """With ``view_target=gain``: gain per unit of view logit."""
    stop_target: str = "oracle"
    """What the stop head learns: ``oracle`` = BCE on the oracle's Stop (SPEC §8); ``gain`` = ours
    (needs ``view_target=gain``): Stop where the view head's expected gain of its best view is at
    most ``stop_cost`` (``policy.sft_loss``)."""
    stop_cost: float | None = None
    """With ``stop_target=gain``: the gain a view must be expected to bring; None = the oracle
    run's ``min_gain``, its own rule (continue while the best view gains more) in expectation."""
    val_prompt: str = "P+B+L"
    val_max_episodes: int | None = None
    eval_batch: int = 256
    seed: int = 0
    """Seed of the initial weights and the epoch order."""
    precision: str = "auto"
    """The localizer's forward precision: fp32, bf16 or auto (bf16 where the hardware has fast bf16)."""
    pose_prior: bool = False
    """Add each prompt's pose prior to the satellite map in every episode (ours; the evaluation
    must use the same: ``activegeo eval --pose-prior``)."""
    epipolar: bool = False
    """With the pose prior, also search each later view along the prompt's epipolar band
    (ours: the prompt's ray seen from that view, ``PosePrior.view_log_prior``)."""
    view_tracks: float = 0.0
    visited: str | None = input_path(None)
    """Trajectories of the states a policy visits, labelled by the oracle's look-ahead (``activegeo
    train oracle --policy``, DAgger, ours): their decisions join the oracle's (needs
    ``stop_target=gain``: both heads learn from the gains, neither from the actions taken).
    The oracle's states alone teach the gains after the oracle's picks, which the ground truth
    chose; a policy that cannot see it lands elsewhere, and there its gain head had no labels.
    None = the oracle's decisions only."""
    resume: bool = False


PRESETS: dict[str, SFTConfig] = {
    # tiny and demo (ours, docs/experiments.md, "The policy's heads"): the view head learns every view's expected
    # gain in the initial view's frame and the stop head stops where the best one is below the
    # oracle's min gain; paper: SPEC §8, BCE on the oracle's Stop and CE on its pick, per viewpoint id
    "tiny": SFTConfig(epochs=3, batch_size=32, lr=3e-3, warmup=2, hidden=32, history_dim=8, val_max_episodes=16,
                      view_frame="initial", view_target="gain", stop_target="gain"),
    "demo": SFTConfig(epochs=8, batch_size=128, lr=1e-3, warmup=20, val_max_episodes=300,
                      view_frame="initial", view_target="gain", stop_target="gain"),
    "paper": SFTConfig(epochs=24, batch_size=256, lr=1e-4, warmup=50),
}
PRESETS["large"] = PRESETS["paper"]


def preset(name: str) -> SFTConfig:
    """A copy of preset ``name``'s SFT settings."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r} (choose from {sorted(PRESETS)})")
    return copy.deepcopy(PRESETS[name])


# --- shared with GRPO --------------------------------------------------------------------
def closed_loop(loc, tok, ds: GeoDataset, episodes: list[Episode], policy: ActionPolicy, prompt: str,
                cache: FeatureCache, ctx: DistContext, batch_size: int = 256, precision: str = "fp32",
                pose_prior: bool = False, epipolar: bool = False, view_tracks: float = 0.0) -> dict:
    """Greedy ``policy`` through :func:`activegeo.eval.run.evaluate` on ``episodes`` ->
    ``{episodes, miou, acc25, acc50, avg_views}`` and ``avg_flown_deg`` when the dataset knows
    its viewpoint grid (what GRPO's ``lam_move`` charges); under torchrun each rank runs every
    world_size-th episode and the sums are all-reduced."""
    mine = episodes[ctx.rank::ctx.world_size]
    keys = ("miou", "acc25", "acc50", "avg_views") + (("avg_flown_deg",) if ds.grid is not None else ())
    sums = torch.zeros(len(keys) + 1, dtype=torch.float64)
    if mine:
        was_training = policy.training
        policy.eval()
        metrics, _ = evaluate(loc, tok, ds, LearnedPolicy(policy, greedy=True), prompt, cache, batch_size,
                              episodes=mine, precision=precision, pose_prior=pose_prior,
                              epipolar=epipolar, view_tracks=view_tracks)
        policy.train(was_training)
        n = metrics["episodes"]
        sums = torch.tensor([metrics[k] * n for k in keys] + [n], dtype=torch.float64)
    if ctx.distributed:
        dist.all_reduce(sums)
    n = float(sums[-1])
    return {"episodes": int(n), **{k: float(v / n) for k, v in zip(keys, sums[:-1].tolist(), strict=True)}}


def best_entry(history: list[dict], score: Callable[[dict], float] = lambda h: h["miou"]) -> dict:
    """SFT's rule: the highest val ``score`` (mIoU; GRPO's charges its views); ties (to 1e-9)
    go to fewer views, then the earlier."""
    return max(history, key=lambda h: (round(score(h), 9), -h["avg_views"], -h["step"]))


def record_selection(run: Path, policy: ActionPolicy, history: list[dict], best: dict, name: str,
                     prompt: str, extra: dict | None = None) -> None:
    """Save ``policy`` to ``<run>/best`` when the newest entry is the selected one, and write
    ``metrics.json`` (the selected entry's val metrics and the whole history)."""
    if best is history[-1]:
        _replace_best(run, policy, {"selected": best})
    metrics = {k: v for k, v in best.items() if k != "step"}
    atomic_write_json(run / METRICS_FILE, {"split": "val", "prompt": prompt, "policy": name, **metrics,
                                           "selected_step": best["step"], "history": history,
                                           **(extra or {})})


def _replace_best(run: Path, policy: ActionPolicy, extra: dict) -> None:
    """Write ``<run>/best`` whole in a temp folder, then swap it in by two renames: a kill
    leaves the old or the new folder, never new weights beside the old config (between the
    two renames there is none for an instant; the resumed run writes it again)."""
    tmp, old = run / f".{BEST_DIR}.tmp", run / f".{BEST_DIR}.old"
    for leftover in (tmp, old):
        shutil.rmtree(leftover, ignore_errors=True)
    policy.save(tmp, extra=extra)
    if (run / BEST_DIR).exists():
        os.replace(run / BEST_DIR, old)
    os.replace(tmp, run / BEST_DIR)
    shutil.rmtree(old, ignore_errors=True)


# --- the SFT trainer ---------------------------------------------------------------------
def stop_balance_weight(actions: torch.Tensor) -> float:
    """#Stop / #Continue of oracle labels (B,) long, 0 = Stop; 1 when nothing continues."""
    n_continue = int((actions > 0).sum())
    return (len(actions) - n_continue) / n_continue if n_continue else 1.0


def _epoch_rows(n_total: int, seed: int, epoch: int, ctx: DistContext) -> torch.Tensor:
    """This rank's decision rows of ``epoch``; every rank gets the same count."""
    perm = torch.randperm(n_total, generator=torch.Generator().manual_seed(derive_seed(seed, "sft-epoch", epoch)))
    per_rank = n_total // ctx.world_size
    if per_rank == 0:
        raise UserError(f"{n_total} oracle decisions cannot be shared by {ctx.world_size} processes")
    return perm[ctx.rank::ctx.world_size][:per_rank]


VIEW_TARGETS = ("oracle", "gain")
STOP_TARGETS = ("oracle", "gain")


def policy_config(cfg: SFTConfig, state_dim: int, num_views: int, data: GeoDataset) -> PolicyConfig:
    """The policy of an SFT run; the initial frame turns by the dataset's viewpoint grid."""
    frame = {}
    if cfg.view_frame == "initial":
        if data.grid is None or data.grid.num_views != num_views:
            raise UserError("--view-frame initial needs the ring/azimuth viewpoint grid of the dataset's "
                            "manifest", Path(cfg.data))
        frame = {"view_frame": "initial", "azimuths": data.grid.azimuths_per_ring}
    return PolicyConfig(state_dim=state_dim, num_views=num_views, hidden=cfg.hidden, history_dim=cfg.history_dim,
                        layers=cfg.layers, use_history=cfg.use_history, **frame)


def train_sft(cfg: SFTConfig, ctx: DistContext | None = None, progress: bool = True) -> Path:
    """Train (or resume) one SFT run; returns the run folder."""
    if cfg.view_target not in VIEW_TARGETS:
        raise UserError(f"--view-target must be {' or '.join(VIEW_TARGETS)}, not {cfg.view_target!r}")
    if not cfg.view_tau > 0:
        raise UserError(f"--view-tau must be > 0, not {cfg.view_tau}")
    if cfg.view_frame not in VIEW_FRAMES:
        raise UserError(f"--view-frame must be {' or '.join(VIEW_FRAMES)}, not {cfg.view_frame!r}")
    if cfg.stop_target not in STOP_TARGETS:
        raise UserError(f"--stop-target must be {' or '.join(STOP_TARGETS)}, not {cfg.stop_target!r}")
    if cfg.stop_target == "gain" and cfg.view_target != "gain":
        raise UserError("--stop-target gain needs --view-target gain (it stops on the view head's expected gain)")
    if cfg.stop_target == "gain" and cfg.stop_balance:
        raise UserError("--stop-balance weighs the oracle's Stop labels; --stop-target gain does not use them")
    if cfg.visited and cfg.stop_target != "gain":
        raise UserError("--visited needs --stop-target gain (and --view-target gain): its states carry the "
                        "oracle's gains, not its decisions")
    ctx = ctx or init_distributed()
    run = Path(cfg.out)
    key = run_key(cfg)
    check_run_key(run, key)
    found = start_or_resume(run, cfg.resume)
    if is_finished(found):
        return run  # finished earlier: nothing to do
    sources = [(load_trajectories(folder), Path(folder)) for folder in (cfg.oracle, cfg.visited) if folder]
    for trajectories, folder in sources:
        if trajectories.meta.get("localizer_sha256") != localizer_identity(cfg.localizer):
            raise UserError("the oracle trajectories were made with another localizer", folder)
    data = sources[0][0]
    if cfg.visited:  # DAgger's states join the oracle's
        data = join_trajectories(data, *sources[1])
    loc, tok, _ = load_trained_localizer(cfg.localizer, device=ctx.device)
    t = {k: v.to(ctx.device) for k, v in data.tensors.items()}
    val = GeoDataset(cfg.data, "val")
    seed_everything(cfg.seed)  # the same initial weights on every rank
    policy = ActionPolicy(policy_config(cfg, loc.state_dim, t["observed"].shape[1], val)).to(ctx.device)
    initial = t["views"][t["decision_episode"], 0]
    if t["state"].shape[1] != loc.state_dim:
        raise UserError(f"oracle states have {t['state'].shape[1]} features, the localizer gives "
                        f"{loc.state_dim}", Path(cfg.oracle))
    continue_weight = stop_balance_weight(t["action"]) if cfg.stop_balance else 1.0
    if cfg.view_target == "gain" and "view_gain" not in t:
        raise UserError("these oracle trajectories hold no view gains (made before they were recorded); "
                        "run `activegeo train oracle` again into a new folder", Path(cfg.oracle))
    gains = t.get("view_gain") if cfg.view_target == "gain" else None
    stop_cost = None
    if cfg.stop_target == "gain":
        stop_cost = data.meta["config"]["min_gain"] if cfg.stop_cost is None else cfg.stop_cost
    params = list(policy.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    rows_per_rank = data.num_decisions // ctx.world_size
    steps_per_epoch = -(-rows_per_rank // cfg.batch_size)
    sched = warmup_cosine(opt, cfg.warmup, cfg.epochs * steps_per_epoch)
    start, history = 0, []
    if found is not None:
        policy.load_state_dict(ActionPolicy.load(found[0]).state_dict())
        start, extra = load_training_state(found[0], opt, sched)
        history = extra["history"]
    precision = resolve_precision(cfg.precision, ctx.device)
    if ctx.is_main:
        run.mkdir(parents=True, exist_ok=True)
        save_run(run, cfg, key, world_size=ctx.world_size, policy=policy.cfg, continue_weight=continue_weight,
                 precision_resolved=precision, stop_cost_resolved=stop_cost)
    val_eps = select_episodes(val, cfg.val_max_episodes, cfg.seed)
    cache = FeatureCache(loc, val, ctx.device, precision=precision)
    policy.train()
    with training_loop(run, ctx, start, cfg.epochs, "train sft", progress) as (bar, logger):
        for epoch in bar:
            rows = _epoch_rows(data.num_decisions, cfg.seed, epoch, ctx)
            sums = torch.zeros(3, dtype=torch.float64)
            for b, lo in enumerate(range(0, len(rows), cfg.batch_size)):
                idx = rows[lo:lo + cfg.batch_size]
                loss, terms = sft_loss(policy, t["state"][idx], t["observed"][idx], t["available"][idx],
                                       t["action"][idx], continue_weight,
                                       None if gains is None else gains[idx], cfg.view_tau, initial[idx],
                                       stop_cost)
                optimizer_step(loss, params, opt, sched, cfg.grad_clip, ctx, epoch * steps_per_epoch + b, run)
                sums += torch.tensor([float(loss.detach()), terms["bce"], terms["ce"]], dtype=torch.float64)
            sums = ctx.all_reduce_mean(sums / steps_per_epoch)
            metrics = closed_loop(loc, tok, val, val_eps, policy, cfg.val_prompt, cache, ctx, cfg.eval_batch,
                                  precision, cfg.pose_prior, cfg.epipolar, cfg.view_tracks)
            history.append({"step": epoch + 1, **metrics})
            logger.log(epoch + 1, {"losses/loss": sums[0], "losses/stop_bce": sums[1], "losses/view_ce": sums[2],
                                   "val/miou": metrics["miou"], "val/avg_views": metrics["avg_views"],
                                   "val/acc50": metrics["acc50"], "charts/lr": sched.get_last_lr()[0]})
            bar.set_postfix(loss=f"{float(sums[0]):.3f}", val_miou=f"{metrics['miou']:.3f}")
            if ctx.is_main:
                record_selection(run, policy, history, best_entry(history), "sft", cfg.val_prompt)
                folder = checkpoint_dir(run, epoch + 1)
                policy.save(folder, extra={"epoch": epoch + 1, "val": metrics})
                save_training_state(folder, epoch + 1, opt, sched, extra={"history": history})
                publish_checkpoint(run, epoch + 1, done=epoch + 1 == cfg.epochs)
            ctx.barrier()
    return run

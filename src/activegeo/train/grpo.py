"""Cost-aware GRPO refinement of the SFT policy (SPEC §9): ``activegeo train grpo``.

Localizer frozen; only the policy trains.  One iteration:

1. take ``episodes_per_batch`` initial (train) episodes per rank and replicate each ``group``
   (G = 32) times in one engine batch; every group samples from its own generator seeded by
   (seed, iteration, episode id), so rollouts do not depend on batch layout or world size;
2. per decision the gain-cost step reward (:mod:`activegeo.rollout.rewards`: flat λ, the
   movement cost λ_move × degrees flown, the Δρ fallback switchable), returns-to-go, and
   advantages: centred on the group's mean over all its decisions and divided by the group's
   std (SPEC §9, ``--advantage-scale group``) or by one scale for the whole rollout batch
   (ours, ``batch``: :func:`~activegeo.train.grpo_math.batch_scaled` says why);
3. ``update_passes`` gradient steps on the whole rollout batch with the clipped surrogate +
   β·k3 KL to the frozen SFT policy; every log-probability (old, reference and current) is
   re-scored by the same :meth:`ActionPolicy.evaluate` that sampled the actions.

Logs ``charts/reward_mean`` (mean trajectory return), ``charts/zero_var_groups``,
``losses/approx_kl`` (k3 on the last pass), ``charts/clipfrac`` (mean over the passes after
the first, whose ratio is exactly 1), ``charts/avg_views``.

Every ``val_every`` iterations (and at the end) a checkpoint is published (``--resume``
continues from it) and the greedy policy runs closed-loop on ``val``.  Selection rule
(``<run>/best``, ours): among the evaluated GRPO checkpoints whose val avg views is at most the
SFT policy's (measured on the same val episodes before training), the best val return the
run's costs define, mIoU - lam * (avg views - 1) - lam_move * avg degrees flown (ties -> fewer
views; at lam = 0 the best mIoU); when none qualifies, the one with the fewest views (ties ->
higher mIoU).  With ``--keep-sft`` (ours, off by default) the SFT policy itself competes as
step 0 with its val metrics, so ``best`` is the SFT policy unless a GRPO checkpoint's val
return beats it: on a benchmark where GRPO's updates cost mIoU, the run gives back its start
instead of its least bad checkpoint.  It protects as far as val measures: select on every val
episode (``--val-max-episodes``) for that.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import checkpoint_dir, load_trained_localizer
from activegeo.models.feature_cache import FeatureCache
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.policy.policy import ActionPolicy
from activegeo.rollout.engine import Decision, EpisodeRecord, StepContext, run_episodes
from activegeo.rollout.policies import initial_views
from activegeo.rollout.rewards import GAIN_OVER, RewardConfig, episode_rewards, returns_to_go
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
from activegeo.train.grpo_math import ADVANTAGE_SCALES, advantages, grpo_loss, zero_variance_share
from activegeo.train.oracle import EpisodeSet, episode_set, select_episodes
from activegeo.train.sft import (
    best_entry,
    closed_loop,
    record_selection,
)
from activegeo.utils.config import input_path, output_path
from activegeo.utils.errors import UserError
from activegeo.utils.precision import resolve_precision
from activegeo.utils.seeding import derive_seed, seed_everything


@dataclass
class GRPOConfig:
    """Settings of one GRPO run (saved as ``train_config.json``)."""

    sft: str = input_path()
    """SFT run folder: the initial and the frozen reference policy (its ``best``)."""
    localizer: str = input_path()
    """Multi-view localizer run (frozen)."""
    data: str = input_path()
    """Dataset root: train episodes for rollouts, val for the selection."""
    out: str = output_path()
    """Run folder: checkpoints, ``best/``, logs, metrics."""
    lam: float = 0.01
    """Flat cost per extra view (paper: 0.01)."""
    lam_move: float = 0.0
    """Extra cost per degree flown between consecutive viewpoints."""
    delta_rho: bool = True
    """Centre-distance fallback when both u_t^max and u_{t+1} are 0."""
    advantage_scale: str = "group"
    """What divides the group-centred returns: each ``group``'s std (SPEC §9) or one scale for the
    ``batch`` (ours: the group std is blind to λ in groups whose views change nothing)."""
    gain_over: str = "best"
    """What a view's gain is measured against: ``best`` IoU so far (SPEC §9) or the ``last``
    answer's (ours: the return then telescopes to final IoU - first IoU - costs, the
    evaluation's own score; ``rollout.rewards``)."""
    group: int = 32
    """Trajectories sampled per initial episode (G)."""
    epochs: int = 2
    """Passes over the initial train episodes."""
    lr: float = 1e-5
    beta: float = 0.02
    """Weight of the k3 KL to the SFT policy."""
    clip: float = 0.2
    """Ratio clip epsilon of the surrogate."""
    update_passes: int = 4
    """Gradient steps on each rollout batch (so the ratio moves and clipping acts)."""
    episodes_per_batch: int = 8
    """Initial episodes per rank in one rollout batch."""
    max_episodes: int | None = None
    """Bound the initial train episodes (whole scenes in a seeded order)."""
    prompt: str = "random"
    """Rollout prompt: ``random`` subset per episode (as the oracle) or one spec."""
    warmup: int = 0
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    val_every: int = 10
    """Iterations between checkpoints + closed-loop val evaluations."""
    val_prompt: str = "P+B+L"
    val_max_episodes: int | None = None
    eval_batch: int = 256
    seed: int = 0
    """Seed of the episode order and every rollout generator."""
    precision: str = "auto"
    """The localizer's forward precision: fp32, bf16 or auto (bf16 where the hardware has fast bf16)."""
    pose_prior: bool = False
    """Add each prompt's pose prior to the satellite map in every episode (ours; the evaluation
    must use the same: ``activegeo eval --pose-prior``)."""
    epipolar: bool = False
    """With the pose prior, also search each later view along the prompt's epipolar band
    (ours: the prompt's ray seen from that view, ``PosePrior.view_log_prior``)."""
    view_tracks: float = 0.0
    keep_sft: bool = False
    """Let the SFT policy compete in the selection as step 0 (ours; module docstring)."""
    resume: bool = False


# demo (ours): one scale per rollout batch and lr 1e-4, chosen on val over the three seeds by the
# mean over lam = 0 / 0.01 / 0.1 of the selected checkpoint's val return minus SFT's (docs/experiments.md,
# "GRPO's advantage scale").  With each group's std (SPEC, the paper's lr 1e-5) 60 iterations
# barely move the SFT policy (1.67-1.88 val views left at lam = 0.1); at lr 1e-4 they shed every second
# view at lam = 0.01 as at 0.1 (1.04 / 1.32 / 1.11 val views), the group std being blind to the price
PRESETS: dict[str, GRPOConfig] = {
    "tiny": GRPOConfig(epochs=1, group=4, episodes_per_batch=2, max_episodes=8, lr=3e-3, val_every=2,
                       val_max_episodes=8, advantage_scale="batch"),
    "demo": GRPOConfig(epochs=2, group=32, episodes_per_batch=8, max_episodes=240, val_every=10,
                       val_max_episodes=300, advantage_scale="batch", lr=1e-4),
    "paper": GRPOConfig(epochs=2, group=32, episodes_per_batch=8, lr=1e-5, val_every=50),
}
PRESETS["large"] = PRESETS["paper"]


def preset(name: str) -> GRPOConfig:
    """A copy of preset ``name``'s GRPO settings."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r} (choose from {sorted(PRESETS)})")
    return copy.deepcopy(PRESETS[name])


class GroupSampler:
    """Engine policy for rollouts: samples :meth:`ActionPolicy.evaluate` row-group by
    row-group, each episode id with its own generator (``generators[episode id]``)."""

    def __init__(self, policy: ActionPolicy, generators: dict[int, torch.Generator]):
        self.policy, self.generators = policy, generators

    def decide(self, ctx: StepContext) -> Decision:
        keys = np.array([e.episode for e in ctx.episodes])
        initial = initial_views(ctx)
        actions = torch.zeros(len(keys), dtype=torch.long, device=ctx.state.device)
        log_prob = torch.zeros(len(keys), device=ctx.state.device)
        for key in np.unique(keys):
            rows = torch.as_tensor(np.flatnonzero(keys == key), device=ctx.state.device)
            out = self.policy.evaluate(ctx.state[rows], ctx.observed[rows], ctx.available[rows],
                                       initial[rows], generator=self.generators[int(key)])
            actions[rows], log_prob[rows] = out.actions, out.log_prob
        return Decision(actions, log_prob)


def rollout(loc, cache, eset: EpisodeSet, rows: list[int], policy: ActionPolicy, group: int, seed: int,
            iteration: int, precision: str = "fp32") -> list[EpisodeRecord]:
    """``group`` sampled trajectories of each episode ``eset.specs[rows]``, in one engine batch
    (records ordered episode by episode)."""
    rep = [i for i in rows for _ in range(group)]
    gens = {eset.specs[i].episode: torch.Generator(device=eset.prompt.point.device).manual_seed(
        derive_seed(seed, "grpo-rollout", iteration, eset.specs[i].episode)) for i in rows}
    policy.eval()
    records = run_episodes(loc, cache, [eset.specs[i] for i in rep], eset.prompt.take(torch.tensor(rep)),
                           GroupSampler(policy, gens), eset.sat_px, batch_size=len(rep), precision=precision,
                           **eset.prior_rows(rep))
    policy.train()
    return records


def decision_batch(records: list[EpisodeRecord], group: int, rewards: RewardConfig,
                   angles: np.ndarray | None, device) -> dict[str, torch.Tensor]:
    """Flat decision tensors of a rollout: ``state`` (N, D_state), ``observed`` / ``available``
    (N, M), ``action`` and ``initial`` (N,) (the episode's initial view id), ``returns`` (N,)
    return-to-go, ``group`` (N,) (record index // ``group``), and per trajectory
    ``traj_return`` / ``traj_views`` (B,)."""
    cols: dict[str, list] = {k: [] for k in ("state", "observed", "available", "action", "initial", "returns",
                                             "group")}
    traj_return, traj_views = [], []
    for i, rec in enumerate(records):
        r = episode_rewards(rec, rewards, angles)
        traj_return.append(float(r.sum()))
        traj_views.append(rec.num_views)
        cols["returns"].append(torch.from_numpy(returns_to_go(r)))
        cols["group"].append(torch.full((len(r),), i // group, dtype=torch.long))
        for d in rec.decisions:
            cols["state"].append(d.state)
            cols["observed"].append(d.observed)
            cols["available"].append(d.available)
            cols["action"].append(d.action)
            cols["initial"].append(rec.views[0])
    out = {k: torch.stack(cols[k]) for k in ("state", "observed", "available")}
    out["action"] = torch.tensor(cols["action"], dtype=torch.long)
    out["initial"] = torch.tensor(cols["initial"], dtype=torch.long)
    out["returns"] = torch.cat(cols["returns"])
    out["group"] = torch.cat(cols["group"])
    out = {k: v.to(device) for k, v in out.items()}
    out["traj_return"] = torch.tensor(traj_return, dtype=torch.float64)
    out["traj_views"] = torch.tensor(traj_views, dtype=torch.float64)
    return out


def update(policy: ActionPolicy, ref: ActionPolicy, batch: dict, cfg: GRPOConfig, opt, sched, params,
           ctx: DistContext, run: Path, step: int) -> dict[str, float]:
    """``cfg.update_passes`` clipped-surrogate + β·KL steps on one rollout batch."""
    s, o, a, act, v0 = batch["state"], batch["observed"], batch["available"], batch["action"], batch["initial"]
    with torch.no_grad():
        logp_old = policy.evaluate(s, o, a, v0, actions=act).log_prob
        logp_ref = ref.evaluate(s, o, a, v0, actions=act).log_prob
    adv = advantages(batch["returns"], batch["group"], cfg.advantage_scale).to(logp_old.dtype)
    passes = []
    for p in range(cfg.update_passes):
        loss, logs = grpo_loss(policy.evaluate(s, o, a, v0, actions=act).log_prob, logp_old, logp_ref, adv,
                               cfg.clip, cfg.beta)
        optimizer_step(loss, params, opt, sched, cfg.grad_clip, ctx, step + p, run)
        passes.append(logs | {"loss": float(loss.detach())})
    later = passes[1:] or passes
    return {"losses/loss": float(np.mean([p["loss"] for p in passes])),
            "losses/surrogate": float(np.mean([p["surrogate"] for p in passes])),
            "losses/approx_kl": passes[-1]["approx_kl"],
            "charts/clipfrac": float(np.mean([p["clip_frac"] for p in later]))}


def select_entry(history: list[dict], sft_views: float, lam: float = 0.0, lam_move: float = 0.0) -> dict:
    """GRPO's rule (module docstring): the best val return mIoU - lam * (views - 1) - lam_move *
    degrees flown among checkpoints with avg views <= the SFT policy's; when none qualifies, the
    fewest views.  Selecting on the cost the run trades, not on mIoU alone: a checkpoint that
    keeps a view worth less than lam would otherwise win on 300 val episodes' noise."""
    eligible = [h for h in history if h["avg_views"] <= sft_views + 1e-9]
    if eligible:
        return best_entry(eligible, lambda h: h["miou"] - lam * (h["avg_views"] - 1)
                          - lam_move * h.get("avg_flown_deg", 0.0))
    return min(history, key=lambda h: (h["avg_views"], -h["miou"], h["step"]))


def _iteration_rows(n_eps: int, per_iter: int, seed: int, it: int, iters_per_epoch: int,
                    ctx: DistContext) -> list[int]:
    epoch, b = divmod(it, iters_per_epoch)
    perm = torch.randperm(n_eps, generator=torch.Generator().manual_seed(derive_seed(seed, "grpo-epoch", epoch)))
    chunk = perm[b * per_iter * ctx.world_size:(b + 1) * per_iter * ctx.world_size]
    return chunk[ctx.rank::ctx.world_size].tolist()


def train_grpo(cfg: GRPOConfig, ctx: DistContext | None = None, progress: bool = True) -> Path:
    """Train (or resume) one GRPO run; returns the run folder."""
    if cfg.gain_over not in GAIN_OVER:
        raise UserError(f"--gain-over must be one of {', '.join(GAIN_OVER)} (got {cfg.gain_over!r})")
    if cfg.advantage_scale not in ADVANTAGE_SCALES:
        raise UserError(f"--advantage-scale must be one of {', '.join(ADVANTAGE_SCALES)} "
                        f"(got {cfg.advantage_scale!r})")
    ctx = ctx or init_distributed()
    run = Path(cfg.out)
    key = run_key(cfg)
    check_run_key(run, key)
    found = start_or_resume(run, cfg.resume)
    if is_finished(found):
        return run
    loc, tok, _ = load_trained_localizer(cfg.localizer, device=ctx.device)
    ref, _ = load_trained_policy(cfg.sft, device=ctx.device)
    for p in ref.parameters():
        p.requires_grad_(False)
    if ref.cfg.state_dim != loc.state_dim:
        raise UserError(f"the SFT policy expects {ref.cfg.state_dim} state features, the localizer gives "
                        f"{loc.state_dim}", Path(cfg.sft))
    seed_everything(cfg.seed)
    policy = ActionPolicy(ref.cfg).to(ctx.device)
    policy.load_state_dict(ref.state_dict())
    train = GeoDataset(cfg.data, "train")
    eset = episode_set(train, tok, select_episodes(train, cfg.max_episodes, cfg.seed), cfg.prompt, cfg.seed)
    eset = eset.with_priors(train, loc, cfg.pose_prior, cfg.epipolar, cfg.view_tracks)
    iters_per_epoch = len(eset.specs) // (cfg.episodes_per_batch * ctx.world_size)
    if iters_per_epoch == 0:
        raise UserError(f"{len(eset.specs)} train episodes give no rollout batch of "
                        f"{cfg.episodes_per_batch} x {ctx.world_size} processes", Path(cfg.data))
    total = cfg.epochs * iters_per_epoch
    angles = None
    if cfg.lam_move:
        if train.grid is None:
            raise UserError("--lam-move needs the viewpoint grid of manifest.json", Path(cfg.data))
        angles = train.grid.angle_between_deg()
    rewards = RewardConfig(cfg.lam, cfg.lam_move, cfg.delta_rho, cfg.gain_over)
    params = list(policy.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = warmup_cosine(opt, cfg.warmup, total * cfg.update_passes)
    val = GeoDataset(cfg.data, "val")
    val_eps = select_episodes(val, cfg.val_max_episodes, cfg.seed)
    precision = resolve_precision(cfg.precision, ctx.device)
    val_cache = FeatureCache(loc, val, ctx.device, precision=precision)
    start, history = 0, []
    if found is not None:
        policy.load_state_dict(ActionPolicy.load(found[0]).state_dict())
        start, extra = load_training_state(found[0], opt, sched)
        history, sft_val = extra["history"], extra["sft_val"]
    else:
        sft_val = closed_loop(loc, tok, val, val_eps, ref, cfg.val_prompt, val_cache, ctx, cfg.eval_batch,
                              precision, cfg.pose_prior, cfg.epipolar, cfg.view_tracks)
        if cfg.keep_sft:
            history.append({"step": 0, **sft_val})
    if ctx.is_main:
        run.mkdir(parents=True, exist_ok=True)
        save_run(run, cfg, key, world_size=ctx.world_size, sft_val=sft_val, policy=policy.cfg,
                 precision_resolved=precision)
        if found is None and cfg.keep_sft:  # best = the SFT policy until a checkpoint beats it
            _record_best(run, policy, history, sft_val, cfg)
    cache = FeatureCache(loc, train, ctx.device, precision=precision)
    with training_loop(run, ctx, start, total, "train grpo", progress) as (bar, logger):
        for it in bar:
            rows = _iteration_rows(len(eset.specs), cfg.episodes_per_batch, cfg.seed, it, iters_per_epoch, ctx)
            records = rollout(loc, cache, eset, rows, policy, cfg.group, cfg.seed, it, precision)
            batch = decision_batch(records, cfg.group, rewards, angles, ctx.device)
            scalars = update(policy, ref, batch, cfg, opt, sched, params, ctx, run, it * cfg.update_passes)
            scalars |= {"charts/reward_mean": float(batch["traj_return"].mean()),
                        "charts/zero_var_groups": zero_variance_share(batch["returns"], batch["group"]),
                        "charts/avg_views": float(batch["traj_views"].mean()),
                        "charts/lr": sched.get_last_lr()[0]}
            scalars = {k: float(ctx.all_reduce_mean(torch.tensor(v, dtype=torch.float64)))
                       for k, v in scalars.items()}
            bar.set_postfix(reward=f"{scalars['charts/reward_mean']:.3f}",
                            views=f"{scalars['charts/avg_views']:.2f}")
            if (it + 1) % cfg.val_every == 0 or it + 1 == total:
                metrics = closed_loop(loc, tok, val, val_eps, policy, cfg.val_prompt, val_cache, ctx,
                                      cfg.eval_batch, precision, cfg.pose_prior, cfg.epipolar, cfg.view_tracks)
                history.append({"step": it + 1, **metrics})
                scalars |= {"val/miou": metrics["miou"], "val/avg_views": metrics["avg_views"],
                            "val/acc50": metrics["acc50"]}
                _save(run, policy, opt, sched, history, sft_val, cfg, it + 1, total, ctx)
            logger.log(it + 1, scalars)
    return run


def _record_best(run: Path, policy, history: list[dict], sft_val: dict, cfg: GRPOConfig) -> None:
    """Apply :func:`select_entry` to ``history``; ``policy`` becomes ``best`` if its entry (the newest) wins."""
    best = select_entry(history, sft_val["avg_views"], cfg.lam, cfg.lam_move)
    record_selection(run, policy, history, best, "sft+grpo", cfg.val_prompt, extra={"sft_val": sft_val})


def _save(run: Path, policy, opt, sched, history, sft_val, cfg: GRPOConfig, step: int, total: int,
          ctx: DistContext) -> None:
    if ctx.is_main:
        _record_best(run, policy, history, sft_val, cfg)
        folder = checkpoint_dir(run, step)
        policy.save(folder, extra={"iteration": step, "val": history[-1]})
        save_training_state(folder, step, opt, sched, extra={"history": history, "sft_val": sft_val})
        publish_checkpoint(run, step, done=step == total)
    ctx.barrier()

"""Greedy-oracle trajectories (SPEC §7), the SFT data: ``activegeo train oracle``.

The frozen localizer runs every selected episode through the episode engine with
:class:`~activegeo.rollout.policies.OraclePolicy` (batched lookahead over the cached
features of every unseen view).  Each episode keeps one prompt, a random non-empty subset
of {P, B, L} drawn from ``(seed, episode id)`` as in localizer stage 1, or one fixed spec.
With ``--policy RUN`` (ours, DAgger) a trained policy flies the same episodes greedily and
the oracle only labels its states: every decision carries each unseen view's look-ahead gain
(:class:`~activegeo.rollout.policies.OracleLabelledPolicy`), and ``action`` is the policy's.

Output folder::

    train_config.json          the resolved OracleConfig (+ localizer identity)
    chunks/chunk-00000.safetensors ...   finished chunks while the run is in progress
    trajectories.safetensors   every decision and every episode (tensors below)
    trajectories.json          meta: counts, prompt per episode, localizer identity, summary
    metrics.json               the summary (SPEC §12 keys + improved share)

Decision tensors (D rows): ``state`` (D, D_state) float32, ``observed`` / ``available``
(D, M) bool, ``action`` (D,) long (0 = Stop, v = viewpoint id), ``step`` (D,) long
(observations before the decision), ``decision_episode`` (D,) long (row in the episode
tensors), ``view_gain`` (D, M) float32 the look-ahead gain of every view the oracle scored
(NaN elsewhere; trajectories of earlier releases lack it).  Episode tensors (E rows):
``episode_id``, ``num_views`` (E,) long, ``views`` (E, max_obs) long padded with 0, ``ious``
(E, max_obs) float64 padded with NaN, ``stop_reason`` (E,) long (index into :data:`STOP_REASONS`).

Episodes are processed in chunks; a chunk file is written whole (atomically), so a killed
run resumes at the first missing chunk, and a rerun of a finished folder is a no-op.  Under
torchrun, chunk c belongs to rank ``c % world_size``; rank 0 merges.
"""

from __future__ import annotations

import copy
import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from activegeo.data.dataset import Episode, GeoDataset
from activegeo.eval.metrics import summarize
from activegeo.geometry.pose_prior import ViewTracks
from activegeo.models.checkpoint import load_trained_localizer, model_dir
from activegeo.models.feature_cache import FeatureCache
from activegeo.models.prompt_encoder import PromptBatch, make_prompt_batch, parse_prompt_spec
from activegeo.policy.checkpoint import load_trained_policy
from activegeo.rollout.engine import (
    MAX_OBSERVATIONS,
    EpisodeRecord,
    EpisodeSpec,
    prior_rows,
    run_episodes,
)
from activegeo.rollout.policies import LearnedPolicy, OracleLabelledPolicy, OraclePolicy
from activegeo.train.batches import random_subsets
from activegeo.train.common import DistContext, check_run_key, init_distributed, run_key, save_run
from activegeo.utils.config import input_path, output_path
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_path, atomic_write_json, read_json
from activegeo.utils.precision import resolve_precision
from activegeo.utils.seeding import derive_seed

TRAJ_FILE, META_FILE, METRICS_FILE = "trajectories.safetensors", "trajectories.json", "metrics.json"
STOP_REASONS = ("policy", "limit", "no_views_left")


@dataclass
class OracleConfig:
    """Settings of one oracle run (saved as ``train_config.json``)."""

    localizer: str = input_path()
    """Multi-view localizer run folder (frozen)."""
    data: str = input_path()
    """Dataset root (SPEC §3 layout)."""
    out: str = output_path()
    """Output folder of the trajectories."""
    split: str = "train"
    """Split whose episodes the oracle runs."""
    stop_iou: float = 0.70
    """Stop when the current IoU is above this (strict)."""
    min_gain: float = 0.015
    """Continue only when the best next view gains more than this (strict)."""
    max_obs: int = MAX_OBSERVATIONS
    """Observations per episode, the initial one included."""
    max_episodes: int | None = None
    """Bound the episodes (whole scenes in a seeded order; bounds the feature cache)."""
    prompt: str = "random"
    """``random`` (a non-empty subset of P, B, L per episode) or one spec such as ``P+B+L``."""
    seed: int = 0
    """Seed of the episode subset and of the random prompts."""
    chunk: int = 256
    """Episodes per resumable chunk (and per engine batch)."""
    precision: str = "auto"
    """The localizer's forward precision: fp32, bf16 or auto (bf16 where the hardware has fast bf16)."""
    pose_prior: bool = False
    """Add each prompt's pose prior to the satellite map in every episode (ours; the evaluation
    must use the same: ``activegeo eval --pose-prior``)."""
    epipolar: bool = False
    """With the pose prior, also search each later view along the prompt's epipolar band
    (ours: the prompt's ray seen from that view, ``PosePrior.view_log_prior``)."""
    view_tracks: float = 0.0
    policy: str | None = input_path(None)
    """A trained policy run (SFT or GRPO) whose greedy actions drive the episodes instead of the
    oracle's; every decision then carries each unseen view's look-ahead gain, whatever the IoU
    (DAgger's labels of the states that policy visits, ours; SFT's ``--visited``).  None = the
    oracle's own trajectories (SPEC §7)."""


# the demo's episode bound keeps the policy stages within the demo's ~8 minutes for them
PRESETS: dict[str, OracleConfig] = {"tiny": OracleConfig(chunk=32), "demo": OracleConfig(max_episodes=1500),
                                    "paper": OracleConfig(), "large": OracleConfig()}


def preset(name: str) -> OracleConfig:
    """A copy of preset ``name``'s oracle settings."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r} (choose from {sorted(PRESETS)})")
    return copy.deepcopy(PRESETS[name])


# --- episodes shared by the oracle, SFT validation and GRPO ------------------------------
@dataclass
class EpisodeSet:
    """Episodes ready for the engine: specs with ground truth, one PromptBatch row each."""

    episodes: list[Episode]
    specs: list[EpisodeSpec]
    prompt: PromptBatch
    subsets: list[str]
    """The prompt spec of each episode, e.g. ``"B+L"``."""
    sat_px: int
    sat_log_prior: torch.Tensor | None = None
    """(len(specs), Ns) each prompt's pose prior (``with_priors``), or None."""
    view_log_prior: torch.Tensor | None = None
    """(len(specs), M, N) each prompt's epipolar bands (``with_priors``), or None."""
    view_tracks: ViewTracks | None = None
    """Every view's cell tracks and their weight (``with_priors``), or None."""

    def with_priors(self, ds: GeoDataset, loc, pose_prior: bool, epipolar: bool = False,
                    view_tracks: float = 0.0) -> EpisodeSet:
        """The same episodes with each prompt's pose prior over ``loc``'s satellite cells (and,
        with ``epipolar``, its bands over the views' cells; with ``view_tracks``, the views'
        tracks), as ``eval.run.prompt_priors``."""
        from activegeo.eval.run import prompt_priors

        return dataclasses.replace(self, **prompt_priors(ds, loc, self.episodes, self.prompt, pose_prior, epipolar,
                                                         view_tracks))

    def prior_rows(self, rows) -> dict:
        """The engine's prior arguments for episodes ``rows`` (a list or tensor of indices)."""
        return {**prior_rows(rows, self.sat_log_prior, self.view_log_prior), "view_tracks": self.view_tracks}


def select_episodes(ds: GeoDataset, max_episodes: int | None, seed: int) -> list[Episode]:
    """At most ``max_episodes`` episodes of ``ds``: whole scenes in a seeded random order, so
    a bound on episodes is also a bound on the scenes to encode.  Kept in file order."""
    if max_episodes is None or len(ds.episodes) <= max_episodes:
        return list(ds.episodes)
    by_scene: dict[str, list[int]] = {}
    for i, e in enumerate(ds.episodes):
        by_scene.setdefault(e.scene, []).append(i)
    order = np.random.default_rng(derive_seed(seed, "episode-scenes")).permutation(sorted(by_scene))
    keep: list[int] = []
    for scene in order:
        keep += by_scene[scene][: max_episodes - len(keep)]
        if len(keep) >= max_episodes:
            break
    return [ds.episodes[i] for i in sorted(keep)]


def episode_prompt_specs(episodes: list[Episode], prompt: str, seed: int) -> list[str]:
    """One prompt spec per episode: ``prompt`` itself, or with ``"random"`` a non-empty subset
    of {P, B, L} drawn from ``(seed, episode id)`` (never L alone without text)."""
    if prompt != "random":
        spec = "+".join(p for p in ("P", "B", "L") if p in parse_prompt_spec(prompt))
        return [spec] * len(episodes)
    out = []
    for e in episodes:
        g = torch.Generator().manual_seed(derive_seed(seed, "episode-prompt", e.episode))
        (subset,) = random_subsets(1, g, [bool(e.text)])
        out.append("+".join(p for p in ("P", "B", "L") if p in subset))
    return out


def episode_set(ds: GeoDataset, tokenizer, episodes: list[Episode], prompt: str, seed: int) -> EpisodeSet:
    """Engine specs (ground-truth satellite box, xyxy px) and prompts of ``episodes``."""
    if not episodes:
        raise UserError(f"split {ds.split!r} has no episodes", ds.root)
    subsets = episode_prompt_specs(episodes, prompt, seed)
    specs = [EpisodeSpec(e.episode, e.scene, e.initial_view,
                         tuple(float(v) for v in ds.target(e.scene, e.target).sat_box)) for e in episodes]
    batch = make_prompt_batch(episodes, ds.uav_size(episodes[0].scene), tokenizer, subsets)
    sat_px = int(ds.load_satellite(episodes[0].scene).shape[1])
    return EpisodeSet(list(episodes), specs, batch, subsets, sat_px)


def localizer_identity(run: str | Path) -> str:
    """sha256 of the weights a localizer run serves: states are only valid for that model."""
    return str(read_json(model_dir(Path(run)) / "config.json")["weights_sha256"])


# --- trajectories on disk ----------------------------------------------------------------
@dataclass
class Trajectories:
    """What :func:`load_trajectories` returns: the tensors of the module docstring + meta."""

    tensors: dict[str, torch.Tensor]
    meta: dict

    @property
    def num_decisions(self) -> int:
        return int(self.tensors["action"].shape[0])


def records_to_tensors(records: list[EpisodeRecord], first_row: int, max_obs: int) -> dict[str, torch.Tensor]:
    """Engine records -> the decision and episode tensors (``decision_episode`` counts from
    ``first_row``)."""
    decisions = [(i, d) for i, r in enumerate(records) for d in r.decisions]
    E = len(records)
    views = torch.zeros(E, max_obs, dtype=torch.long)
    ious = torch.full((E, max_obs), float("nan"), dtype=torch.float64)
    for i, r in enumerate(records):
        views[i, : r.num_views] = torch.tensor(r.views)
        ious[i, : r.num_views] = torch.tensor(r.ious, dtype=torch.float64)
    out = {
        "episode_id": torch.tensor([r.episode for r in records], dtype=torch.long),
        "num_views": torch.tensor([r.num_views for r in records], dtype=torch.long),
        "views": views,
        "ious": ious,
        "stop_reason": torch.tensor([STOP_REASONS.index(r.stop_reason) for r in records], dtype=torch.long),
        "decision_episode": torch.tensor([first_row + i for i, _ in decisions], dtype=torch.long),
        "step": torch.tensor([d.step for _, d in decisions], dtype=torch.long),
        "action": torch.tensor([d.action for _, d in decisions], dtype=torch.long),
    }
    if decisions:
        out["state"] = torch.stack([d.state.float() for _, d in decisions])
        out["observed"] = torch.stack([d.observed for _, d in decisions])
        out["available"] = torch.stack([d.available for _, d in decisions])
        if all(d.view_gain is not None for _, d in decisions):
            out["view_gain"] = torch.stack([d.view_gain.float() for _, d in decisions])
    return out


def summarize_trajectories(t: dict[str, torch.Tensor]) -> dict:
    """Share of trajectories whose final IoU beats the initial one, avg views, mean initial and
    final IoU, plus ``summarize``'s mIoU / Acc@tau of the final boxes."""
    n = t["num_views"]
    final = t["ious"].gather(1, (n - 1)[:, None]).squeeze(1)
    initial = t["ious"][:, 0]
    out = summarize(final.tolist(), n.tolist())
    out |= {"improved_share": float((final > initial).double().mean()),
            "initial_miou": float(initial.mean()), "final_miou": float(final.mean()),
            "decisions": int(t["action"].shape[0]),
            "stop_share": float((t["action"] == 0).double().mean()) if len(t["action"]) else 0.0}
    return out


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError) as exc:
        raise UserError(f"unreadable trajectories ({exc})", path) from None


def load_trajectories(folder: str | Path) -> Trajectories:
    """The trajectories of a finished oracle run; a missing or foreign folder raises UserError."""
    folder = Path(folder)
    if not (folder / META_FILE).is_file():
        raise UserError("not a finished oracle run (no trajectories.json)", folder)
    meta = read_json(folder / META_FILE)
    tensors = _load_tensors(folder / TRAJ_FILE)
    if "state" not in tensors:
        raise UserError("the oracle trajectories hold no decision", folder / TRAJ_FILE)
    return Trajectories(tensors, meta)


def _merge(chunks: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    keys = {k for c in chunks for k in c}
    return {k: torch.cat([c[k] for c in chunks if k in c]) for k in sorted(keys)}


def join_trajectories(first: Trajectories, second: Trajectories, where: Path) -> Trajectories:
    """The decisions of both (episode rows of ``second`` after those of ``first``); ``first``'s
    meta.  Both must carry view gains."""
    a, b = first.tensors, second.tensors
    if "view_gain" not in b or "view_gain" not in a:
        raise UserError("trajectories without view gains cannot be joined", where)
    if a["observed"].shape[1] != b["observed"].shape[1] or a["views"].shape[1] != b["views"].shape[1]:
        raise UserError(f"these trajectories have {b['observed'].shape[1]} viewpoints and {b['views'].shape[1]} "
                        f"observations at most, the oracle's {a['observed'].shape[1]} and {a['views'].shape[1]}", where)
    shifted = {**b, "decision_episode": b["decision_episode"] + a["episode_id"].shape[0]}
    return Trajectories(_merge([a, shifted]), first.meta)


# --- the run -----------------------------------------------------------------------------
def run_oracle(cfg: OracleConfig, ctx: DistContext | None = None, progress: bool = True) -> dict:
    """Write (or finish) the oracle trajectories of ``cfg``; returns the summary dict."""
    ctx = ctx or init_distributed()
    out = Path(cfg.out)
    key = run_key(cfg)
    check_run_key(out, key)
    resolved = dataclasses.asdict(cfg) | {"localizer_sha256": localizer_identity(cfg.localizer),
                                          "precision_resolved": resolve_precision(cfg.precision, ctx.device)}
    if (out / META_FILE).is_file():
        return read_json(out / META_FILE)["summary"]  # finished earlier: nothing to do
    loc, tok, _ = load_trained_localizer(cfg.localizer, device=ctx.device)
    ds = GeoDataset(cfg.data, cfg.split)
    eset = episode_set(ds, tok, select_episodes(ds, cfg.max_episodes, cfg.seed), cfg.prompt, cfg.seed)
    eset = eset.with_priors(ds, loc, cfg.pose_prior, cfg.epipolar, cfg.view_tracks)
    precision = resolved["precision_resolved"]
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_run(out, cfg, key, world_size=ctx.world_size, localizer_sha256=resolved["localizer_sha256"],
                 precision_resolved=precision)
    ctx.barrier()
    cache = FeatureCache(loc, ds, ctx.device, precision=precision)
    oracle = _driver(cfg, loc.state_dim, ds.num_views, ctx.device)
    n_chunks = -(-len(eset.specs) // cfg.chunk)
    chunk_dir = out / "chunks"
    mine = range(ctx.rank, n_chunks, ctx.world_size)
    bar = tqdm(mine, disable=not (progress and ctx.is_main), desc="oracle trajectories", unit="chunk",
               dynamic_ncols=True)
    for c in bar:
        path = chunk_dir / f"chunk-{c:05d}.safetensors"
        if path.is_file():
            continue
        lo, hi = c * cfg.chunk, min((c + 1) * cfg.chunk, len(eset.specs))
        records = run_episodes(loc, cache, eset.specs[lo:hi], eset.prompt.take(torch.arange(lo, hi)),
                               oracle, eset.sat_px, cfg.max_obs, batch_size=cfg.chunk, precision=precision,
                               **eset.prior_rows(range(lo, hi)))
        save_tensors(path, records_to_tensors(records, lo, cfg.max_obs))
    ctx.barrier()
    if ctx.is_main:
        _finish(out, cfg, eset, n_chunks, resolved, ds.num_views)
    ctx.barrier()
    return read_json(out / META_FILE)["summary"]


def _driver(cfg: OracleConfig, state_dim: int, num_views: int, device):
    """The oracle (SPEC §7), or with ``cfg.policy`` that policy labelled by the oracle's look-ahead."""
    if not cfg.policy:
        return OraclePolicy(cfg.stop_iou, cfg.min_gain)
    policy, _ = load_trained_policy(cfg.policy, device=device)
    if (policy.cfg.state_dim, policy.cfg.num_views) != (state_dim, num_views):
        raise UserError(f"the policy reads {policy.cfg.state_dim} state features over {policy.cfg.num_views} views; "
                        f"this localizer and dataset give {state_dim} over {num_views}", Path(cfg.policy))
    return OracleLabelledPolicy(LearnedPolicy(policy, greedy=True))


def _finish(out: Path, cfg: OracleConfig, eset: EpisodeSet, n_chunks: int, resolved: dict,
            num_views: int) -> None:
    chunk_dir = out / "chunks"
    tensors = _merge([_load_tensors(chunk_dir / f"chunk-{c:05d}.safetensors") for c in range(n_chunks)])
    summary = summarize_trajectories(tensors)
    save_tensors(out / TRAJ_FILE, tensors)
    metrics = {"split": cfg.split, "prompt": cfg.prompt, "policy": cfg.policy or "oracle", **summary}
    atomic_write_json(out / METRICS_FILE, metrics)
    # the meta file last: its presence marks the run finished
    atomic_write_json(out / META_FILE, {
        "format": "activegeo-oracle-trajectories", "format_version": 1,
        "episodes": len(eset.specs), "decisions": summary["decisions"],
        "num_views": num_views,
        "prompts": eset.subsets, "localizer": cfg.localizer,
        "localizer_sha256": resolved["localizer_sha256"], "stop_reasons": list(STOP_REASONS),
        "config": resolved, "summary": summary})
    shutil.rmtree(chunk_dir, ignore_errors=True)

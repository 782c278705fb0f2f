"""``activegeo train localizer|oracle|sft|grpo``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from activegeo.train.common import shutdown_distributed
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_json


def _add_localizer(sub) -> None:
    p = sub.add_parser(
        "localizer",
        help="train the single-view MoPT base or the multi-view ActiveMoPT localizer",
        description="Train a localizer. Runs as plain python or under torchrun (DDP). "
        "The demo schedules take about 16 (single) and 4 (multiview) minutes on 2 CPU cores.",
    )
    p.add_argument("--data", required=True, help="dataset root (SPEC §3 layout)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--stage", choices=["single", "multiview"], default="single")
    p.add_argument("--init", help="single-view run to start stage multiview from")
    p.add_argument("--preset", default="demo", help="schedule preset: tiny, demo, paper, large")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int)
    p.add_argument("--max-scenes", type=int, help="multiview: bound the training scenes")
    p.add_argument("--no-aux", action="store_true", help="switch the target-centre auxiliary off")
    p.add_argument("--no-dihedral", action="store_true", help="switch dihedral augmentation off")
    p.add_argument("--reuse-init", action="store_true", help="ablation: reuse Attn_init for later views")
    p.add_argument("--no-pi", action="store_true", help="ablation: drop the Preserve-Improve loss")
    p.add_argument("--mv-random-init", action="store_true",
                   help="multiview: start Attn_mv untrained instead of as a copy of Attn_init")
    p.add_argument("--pi-weights", type=float, nargs=3, metavar=("W_S", "W_M", "W_R"))
    p.add_argument("--tau", type=float)
    p.add_argument("--every-step", action="store_true", help="ablation: supervise every step")
    p.add_argument("--aux-reid", type=float,
                   help="multiview: weight of the re-identification auxiliary on Attn_mv (ours)")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"],
                   help="forward precision (auto: bf16 autocast where the hardware has fast bf16)")
    p.add_argument("--model", action="append", default=[], metavar="NAME|KEY=VALUE",
                   help="stage single: an architecture NAME (mopt, the default; or a passive baseline: "
                        "detgeo, ocgnet, recot, trogeo) or a builder setting KEY=VALUE, e.g. d=96, "
                        "image_backbone=dinov2, dinov2_path=/models/dinov2; repeatable")
    p.add_argument("--pretrained-lr-mult", type=float,
                   help="lr multiplier of DINOv2 / CLIP fine-tuned with --model freeze_pretrained=false "
                        "(default 0.1)")
    p.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_localizer)


def parse_model_settings(pairs: list[str]) -> dict:
    """``["detgeo", "d=96", "dinov2_path=/m"]`` -> ``{"architecture": "detgeo", "d": 96,
    "dinov2_path": "/m"}`` (a bare word names the architecture; JSON values where they parse)."""
    from activegeo.models.registry import architectures

    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep and key in architectures():
            out["architecture"] = key
            continue
        if not sep or not key:
            raise UserError(f"--model expects an architecture ({', '.join(architectures())}) or KEY=VALUE, "
                            f"got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _run_localizer(args: argparse.Namespace) -> int:
    from activegeo.models.registry import merge_settings
    from activegeo.train.localizer import LocalizerTrainConfig, schedule, train_localizer

    settings = schedule(args.preset, args.stage)
    overrides = {"steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
                 "checkpoint_every": args.checkpoint_every, "max_scenes": args.max_scenes,
                 "tau": args.tau, "pi_weights": tuple(args.pi_weights) if args.pi_weights else None,
                 "aux_reid": args.aux_reid, "precision": args.precision,
                 "pretrained_lr_mult": args.pretrained_lr_mult}
    settings |= {k: v for k, v in overrides.items() if v is not None}
    try:
        settings["model"] = merge_settings(settings.get("model", {}), parse_model_settings(args.model))
    except TypeError as exc:
        raise UserError(str(exc)) from None
    cfg = LocalizerTrainConfig(
        data=args.data, out=args.out, stage=args.stage, init=args.init, seed=args.seed,
        aux_centre=not args.no_aux, dihedral=not args.no_dihedral, reuse_init=args.reuse_init,
        use_pi=not args.no_pi, mv_from_init=not args.mv_random_init, every_step=args.every_step,
        resume=args.resume, **settings)
    try:
        run = train_localizer(cfg, progress=not args.no_progress)
    finally:
        shutdown_distributed()
    print(f"localizer run: {run}")
    return 0


def _add_encoder(sub) -> None:
    p = sub.add_parser(
        "encoder", help="train the view-robust image encoder (ours; frozen in the localizer)",
        description="Symmetric cell InfoNCE on SynthGeo's exact correspondences: the target's cell in "
        "two drone views and on the satellite are positives, every other cell of the batch a negative. "
        "Use the run with: train localizer --model image_backbone=dual --model reid_encoder=RUN.")
    p.add_argument("--data", required=True, help="dataset root (SPEC §3 layout)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--preset", default="demo", help="schedule preset: tiny, demo, paper, large")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--tau", type=float, help="InfoNCE temperature")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"])
    p.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_encoder)


def _run_encoder(args: argparse.Namespace) -> int:
    from activegeo.train.encoder import EncoderTrainConfig, schedule, train_encoder

    settings = schedule(args.preset) | _overrides(args, ["steps", "batch_size", "lr", "tau", "precision"])
    cfg = EncoderTrainConfig(data=args.data, out=args.out, seed=args.seed, resume=args.resume, **settings)
    try:
        run = train_encoder(cfg, progress=not args.no_progress)
    finally:
        shutdown_distributed()
    print(f"encoder run: {run}")
    return 0


def _overrides(args: argparse.Namespace, names: list[str]) -> dict:
    """The options the user gave (not None), by config field name."""
    return {n: getattr(args, n) for n in names if getattr(args, n) is not None}


def _add_common_policy_args(p) -> None:
    p.add_argument("--localizer", required=True, help="multi-view localizer run (frozen)")
    p.add_argument("--data", required=True, help="dataset root (SPEC §3 layout)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", default="demo", help="schedule preset: tiny, demo, paper, large")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"],
                   help="the frozen localizer's forward precision (auto: bf16 where the hardware has fast bf16)")
    p.add_argument("--no-progress", action="store_true")


def _add_oracle(sub) -> None:
    p = sub.add_parser(
        "oracle", help="greedy-oracle trajectories (SFT data) with a frozen localizer",
        description="Run the greedy oracle (SPEC §7) over the episodes of a split and save its "
        "decisions. Resumable: a rerun continues at the first unfinished chunk; a finished folder is a no-op.")
    _add_common_policy_args(p)
    p.add_argument("--split", default="train")
    p.add_argument("--stop-iou", type=float, help="stop when the IoU is above this (default 0.70)")
    p.add_argument("--min-gain", type=float, help="continue only for a gain above this (default 0.015)")
    p.add_argument("--max-obs", type=int, help="observations per episode, the initial one included (default 7)")
    p.add_argument("--max-episodes", type=int, help="bound the episodes (whole scenes, seeded)")
    p.add_argument("--prompt", help="'random' (a subset of P, B, L per episode; default) or e.g. P+B+L")
    p.add_argument("--chunk", type=int, help="episodes per resumable chunk")
    p.set_defaults(func=_run_oracle)


def _run_oracle(args: argparse.Namespace) -> int:
    from activegeo.train.oracle import OracleConfig, run_oracle, schedule

    settings = schedule(args.preset) | _overrides(
        args, ["stop_iou", "min_gain", "max_obs", "max_episodes", "prompt", "chunk", "precision"])
    cfg = OracleConfig(localizer=args.localizer, data=args.data, out=args.out, split=args.split,
                       seed=args.seed, **settings)
    try:
        s = run_oracle(cfg, progress=not args.no_progress)
    finally:
        shutdown_distributed()
    print(f"oracle: {s['episodes']} episodes, {s['decisions']} decisions; improved share "
          f"{s['improved_share']:.4f}; avg views {s['avg_views']:.3f}; mIoU {s['initial_miou']:.4f} -> "
          f"{s['final_miou']:.4f}; trajectories in {args.out}")
    return 0


def _add_sft(sub) -> None:
    p = sub.add_parser(
        "sft", help="supervised policy training on oracle decisions",
        description="L_SFT = BCE(stop) + masked CE(view); keeps the epoch with the best closed-loop "
        "val mIoU (ties: fewer views) in OUT/best.")
    _add_common_policy_args(p)
    p.add_argument("--oracle", required=True, help="oracle trajectories folder")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--hidden", type=int)
    p.add_argument("--no-history", action="store_true", help="ablation: no observation-history embedding")
    p.add_argument("--stop-balance", action="store_true",
                   help="weight the oracle's Continue decisions in the stop BCE by #Stop / #Continue")
    p.add_argument("--val-prompt", help="prompt of the val selection (default P+B+L)")
    p.add_argument("--val-max-episodes", type=int)
    p.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    p.set_defaults(func=_run_sft)


def _run_sft(args: argparse.Namespace) -> int:
    from activegeo.train.sft import SFTConfig, schedule, train_sft

    settings = schedule(args.preset) | _overrides(
        args, ["epochs", "batch_size", "lr", "hidden", "val_prompt", "val_max_episodes", "precision"])
    cfg = SFTConfig(oracle=args.oracle, localizer=args.localizer, data=args.data, out=args.out,
                    seed=args.seed, use_history=not args.no_history, stop_balance=args.stop_balance,
                    resume=args.resume, **settings)
    try:
        run = train_sft(cfg, progress=not args.no_progress)
    finally:
        shutdown_distributed()
    _print_selection("sft", run)
    return 0


def _add_grpo(sub) -> None:
    p = sub.add_parser(
        "grpo", help="cost-aware GRPO refinement of an SFT policy",
        description="Groups of sampled trajectories per initial episode, gain-cost rewards, pooled group "
        "standardization, clipped surrogate + k3 KL to the SFT policy (SPEC §9). OUT/best holds the best "
        "val mIoU among checkpoints with no more val views than the SFT policy.")
    _add_common_policy_args(p)
    p.add_argument("--sft", required=True, help="SFT run folder")
    p.add_argument("--lam", type=float, help="flat cost per extra view (default 0.01)")
    p.add_argument("--lam-move", type=float, help="extra cost per degree flown (default 0)")
    p.add_argument("--no-delta-rho", action="store_true", help="ablation: no centre-distance fallback")
    p.add_argument("--group", type=int, help="trajectories per initial episode (default 32)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--beta", type=float, help="k3 KL weight (default 0.02)")
    p.add_argument("--clip", type=float, help="ratio clip epsilon (default 0.2)")
    p.add_argument("--update-passes", type=int, help="gradient steps per rollout batch (default 4)")
    p.add_argument("--episodes-per-batch", type=int, help="initial episodes per process and rollout batch")
    p.add_argument("--max-episodes", type=int, help="bound the initial train episodes")
    p.add_argument("--prompt", help="rollout prompt: 'random' (default) or e.g. P+B+L")
    p.add_argument("--val-every", type=int, help="iterations between checkpoints and val evaluations")
    p.add_argument("--val-prompt")
    p.add_argument("--val-max-episodes", type=int)
    p.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    p.set_defaults(func=_run_grpo)


def _run_grpo(args: argparse.Namespace) -> int:
    from activegeo.train.grpo import GRPOConfig, schedule, train_grpo

    settings = schedule(args.preset) | _overrides(
        args, ["lam", "lam_move", "group", "epochs", "lr", "beta", "clip", "update_passes",
               "episodes_per_batch", "max_episodes", "prompt", "val_every", "val_prompt", "val_max_episodes",
               "precision"])
    cfg = GRPOConfig(sft=args.sft, localizer=args.localizer, data=args.data, out=args.out, seed=args.seed,
                     delta_rho=not args.no_delta_rho, resume=args.resume, **settings)
    try:
        run = train_grpo(cfg, progress=not args.no_progress)
    finally:
        shutdown_distributed()
    _print_selection("grpo", run)
    return 0


def _print_selection(name: str, run) -> None:
    m = read_json(Path(run) / "metrics.json")
    print(f"{name} run: {run}; selected step {m['selected_step']}: val mIoU {m['miou']:.4f}, "
          f"avg views {m['avg_views']:.3f} (policy in {Path(run) / 'best'})")


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a localizer or the action policy")
    sub = p.add_subparsers(dest="train_command", required=True)
    _add_encoder(sub)
    _add_localizer(sub)
    _add_oracle(sub)
    _add_sft(sub)
    _add_grpo(sub)
